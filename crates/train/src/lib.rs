//! Training and evaluation: the demo store, the BC policy and its optimiser, the
//! training loop, evaluation in the simulator, presets, and whole runs.
//! Depends on the models and the simulator bridge; nothing depends on it but the CLI.

pub mod bench;
pub mod checkpoint;

pub mod evaluate;

pub mod optim;
pub mod policy;
pub mod preset;
pub mod protocol_table;

pub mod run;
pub mod trainer;
