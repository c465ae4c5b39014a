//! The simulator bridge: the embedded interpreter, single envs and vectors of
//! worker processes. Nothing here knows about models or training; specs come from core.

pub mod bench;
pub mod env;
pub mod frames;
pub mod python;
pub mod reference;
pub mod renderer;
pub mod state_env;
pub mod torch_state;
pub mod vector;

pub use env::{check_action, StepResult, TaskEnv};
pub use state_env::{StateEnv, StateStep};
pub use vector::{Placement, VecEnv, WorkerFault, WORKER_TIMEOUT_S};
