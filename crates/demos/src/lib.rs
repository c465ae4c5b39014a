//! Expert demonstrations: the demo store (what is on disk and how it is checked
//! against a run's settings), generating one with a task's expert, and importing
//! CortexBench's pickles, one at a time or a whole suite's set (its zip). Training reads stores; it never writes them.

pub mod demo_set;
pub mod generate;
pub mod import;
pub mod store;

pub use store::{DemoMeta, DemoSource, DemoStore};
