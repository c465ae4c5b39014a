//! A task without its renderer: the full state vector in, actions out. Experts are
//! trained and scored on it (no GL context, no frames), and it steps exactly the
//! same adapter code as the rendering `TaskEnv`, so rewards and success agree.

use anyhow::Result;
use numpy::PyReadonlyArray1;
use pyo3::prelude::*;

use crate::env::check_action;
use crate::python::with_python;
use coinbench_core::spec::TaskSpec;

/// One step of a state-only env.
#[derive(Debug, Clone)]
pub struct StateStep {
    pub state: Vec<f64>,
    pub reward: f64,
    /// The episode is over (a true end of the task or the horizon).
    pub done: bool,
    /// A true end of the task: the value after it is zero. Reaching the horizon is not one.
    pub terminated: bool,
    pub success: bool,
}

pub struct StateEnv {
    spec: TaskSpec,
    adapter: Py<PyAny>,
    state_dim: usize,
}

fn state_of(obs: &Bound<'_, PyAny>) -> PyResult<Vec<f64>> {
    let state: PyReadonlyArray1<f64> = obs.get_item("state")?.extract()?;
    Ok(state.as_slice()?.to_vec())
}

impl StateEnv {
    pub fn new(spec: &TaskSpec) -> Result<Self> {
        let adapter = with_python(|py| {
            let spec_obj = py.import("json")?.call_method1("loads", (spec.to_json(),))?;
            Ok(py.import("coinbench_envs")?.call_method1("make", (spec_obj, py.None()))?.unbind())
        })?;
        let mut env = StateEnv { spec: spec.clone(), adapter, state_dim: 0 };
        env.state_dim = env.reset(0)?.len();
        Ok(env)
    }

    pub fn spec(&self) -> &TaskSpec {
        &self.spec
    }

    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    pub fn reset(&mut self, seed: u64) -> Result<Vec<f64>> {
        Ok(with_python(|py| state_of(&self.adapter.bind(py).call_method1("reset", (seed,))?))?)
    }

    pub fn step(&mut self, action: &[f32]) -> Result<StateStep> {
        check_action(&self.spec, action)?;
        Ok(with_python(|py| {
            let out = self.adapter.bind(py).call_method1("step", (action.to_vec(),))?;
            let info = out.get_item(3)?;
            Ok(StateStep {
                state: state_of(&out.get_item(0)?)?,
                reward: out.get_item(1)?.extract()?,
                done: out.get_item(2)?.extract()?,
                terminated: info.get_item("terminated")?.extract()?,
                success: info.get_item("success")?.extract()?,
            })
        })?)
    }
}

impl Drop for StateEnv {
    fn drop(&mut self) {
        let _ = with_python(|py| self.adapter.bind(py).call_method0("close").map(|_| ()));
    }
}
