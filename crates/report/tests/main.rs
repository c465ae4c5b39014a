//! The integration tests of `report`, one binary so that libtorch and the
//! crate graph are linked once (each module was a binary of its own).

mod common;
mod nightly;
mod plots;
mod regress;
mod tables;
