//! The shared core every other crate builds on: what a task is (its spec), the
//! protocol's constants, where files live, and the words the project uses.
//! Nothing here knows tch or Python.

pub mod files;
pub mod overrides;
pub mod paths;
pub mod progress;
pub mod protocol;
pub mod render;
pub mod settings_diff;
pub mod spec;
pub mod stats;
pub mod vocab;
pub mod weights;
pub mod weights_registry;

pub use files::{f32s_from_le, format_utc, sha256_of_file, slugify, utc_timestamp, write_atomic, write_atomic_with};
pub use render::RenderSettings;
pub use spec::{all_tasks, DemoKeep, EvalInitialStates, SuccessRule, TaskSpec};
pub use vocab::{DemoSet, Domain, Metric, Strategy};
pub use weights::Weights;
