//! Training and evaluation: the BC policy and its optimiser, the training loop
//! (frozen features cached, finetuning, PEFT), and evaluation in the simulator.
//! Reads demo stores and builds models; presets and whole runs sit above it (`run`).

pub mod bench;
pub mod bench_chunk;
pub mod chunked;
pub mod evaluate;
pub mod guard;
pub mod numerics;
pub mod optim;
pub mod policy;
pub mod recording;
pub mod timing;
pub mod trainer;
