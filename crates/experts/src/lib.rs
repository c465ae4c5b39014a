//! Experts that make the demonstrations where no public demo set can be had: the
//! scripted controllers of `python/coinbench_envs/experts.py` and state-based SAC
//! policies trained here. All act on the task's full state vector, never on pixels.
//! Depends on the simulator bridge (and the models crate's layer initialisations); demo
//! generation (train) uses it.

pub mod checkpoint;
pub mod expert;
pub mod learn;
pub mod quality;
pub mod replay;
pub mod sac;

pub use expert::{Expert, ExpertCard, ExpertFiles, LearnedExpert};
pub use learn::{learn, LearnConfig, CHECKPOINT_EVERY};
pub use quality::{measure, record, ExpertQuality};
