//! coinbench-sweep: a grid of runs (tasks × models with weights × strategies ×
//! seeds under a preset) from a sweep file, each run known by the hash of its full
//! config, its state on disk beside the results, and two launchers: a local pool
//! of child processes and Slurm job arrays. Every run is a `coinbench train`
//! child process, so this crate links no training code; the command line gives it
//! the harness's presets, models and tasks through [`Catalogue`].

pub mod device;
pub mod launch;
pub mod local;
pub mod registry;
pub mod run_one;
pub mod slurm;
pub mod spec;
pub mod status;

pub use device::SweepDevice;
pub use launch::{run_submission_index, LaunchOptions, Sweep};
pub use registry::{LauncherKind, Registry};
pub use spec::{Catalogue, GridRun, Run, SweepSpec, SWEEP_SCHEMA};
pub use status::{RunState, SweepStatus};
