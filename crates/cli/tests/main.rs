//! The integration tests of `cli`, one binary so that libtorch and the
//! crate graph are linked once (each module was a binary of its own).

mod analyze;
mod cli;
mod commands;
mod common;
mod demo_sets;
mod metrics;
mod nightly;
mod resume;
#[path = "../../fetch/tests/support/server.rs"]
mod server;
mod sweep;
mod train_memory;
mod video;
mod weights;
