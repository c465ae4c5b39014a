//! Presets and whole runs. A preset sizes the protocol for a machine; a job is one
//! seed of one task under a preset: its demo store (made if missing), training,
//! the evaluations, the best checkpoint and the result file, resumable.

pub mod checkpoint;
pub mod job;
pub mod metrics;
pub mod preset;
pub mod protocol_table;
pub mod provenance;

pub use job::{ensure_demos, run_seed, RunRequest};
pub use preset::Preset;
