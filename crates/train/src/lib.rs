//! Training and evaluation: the demo store, the BC policy and its optimiser, the
//! training loop, evaluation in the simulator, presets, and whole runs.
//! Depends on the models and the simulator bridge; nothing depends on it but the CLI.

pub mod bench;
pub mod checkpoint;
pub mod demos;
pub mod evaluate;
pub mod generate;
pub mod import;
pub mod optim;
pub mod policy;
pub mod preset;
pub mod protocol_table;
pub use coinbench_core::progress;
pub mod run;
pub mod trainer;
