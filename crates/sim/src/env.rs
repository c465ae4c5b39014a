//! One task env in this process: the adapter of `python/coinbench_envs`, with its
//! frames borrowed straight from the adapter's numpy buffer.

use anyhow::Result;
use pyo3::prelude::*;

use crate::frames::FrameBuffer;
use crate::python::with_python;
use coinbench_core::render::RenderSettings;
use coinbench_core::spec::TaskSpec;

/// What one step returns besides the observation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepResult {
    pub reward: f64,
    pub done: bool,
    pub success: bool,
}

/// Refuses an action of the wrong length or with NaN/inf in it, naming the problem.
pub fn check_action(spec: &TaskSpec, action: &[f32]) -> Result<()> {
    if action.len() != spec.action_dim {
        anyhow::bail!(
            "{}: action has {} values but the task takes {} (check the policy's output size against `coinbench tasks`)",
            spec.id,
            action.len(),
            spec.action_dim
        );
    }
    if let Some(i) = action.iter().position(|a| !a.is_finite()) {
        anyhow::bail!("{}: action value {i} is {} (NaN or infinite); the policy diverged", spec.id, action[i]);
    }
    Ok(())
}

fn read_obs(obs: &Bound<'_, PyAny>) -> PyResult<(Vec<f32>, Vec<f64>)> {
    Ok((obs.get_item("proprio")?.extract()?, obs.get_item("state")?.extract()?))
}

pub struct TaskEnv {
    spec: TaskSpec,
    render: RenderSettings,
    adapter: Py<PyAny>,
    pixels: FrameBuffer,
    proprio: Vec<f32>,
    state: Vec<f64>,
}

impl TaskEnv {
    pub fn new(spec: &TaskSpec, render: &RenderSettings) -> Result<Self> {
        let (adapter, pixels) = with_python(|py| {
            let json = py.import("json")?;
            let spec_obj = json.call_method1("loads", (spec.to_json(),))?;
            let render_obj = json.call_method1("loads", (render.to_json(),))?;
            let adapter = py.import("coinbench_envs")?.call_method1("make", (spec_obj, render_obj))?;
            let pixels = FrameBuffer::new(&adapter.getattr("frames")?.getattr("pixels")?)?;
            Ok((adapter.unbind(), pixels))
        })?;
        Ok(TaskEnv {
            spec: spec.clone(),
            render: render.clone(),
            adapter,
            pixels,
            proprio: Vec::new(),
            state: Vec::new(),
        })
    }

    pub fn spec(&self) -> &TaskSpec {
        &self.spec
    }

    pub fn render_settings(&self) -> &RenderSettings {
        &self.render
    }

    /// Resets with `seed`; the first frame is then in `pixels()`.
    pub fn reset(&mut self, seed: u64) -> Result<()> {
        let (proprio, state) = with_python(|py| {
            let obs = self.adapter.bind(py).call_method1("reset", (seed,))?;
            read_obs(&obs)
        })?;
        self.proprio = proprio;
        self.state = state;
        Ok(())
    }

    pub fn step(&mut self, action: &[f32]) -> Result<StepResult> {
        check_action(&self.spec, action)?;
        let (proprio, state, result) = with_python(|py| {
            let out = self.adapter.bind(py).call_method1("step", (action.to_vec(),))?;
            let (proprio, state) = read_obs(&out.get_item(0)?)?;
            let reward: f64 = out.get_item(1)?.extract()?;
            let done: bool = out.get_item(2)?.extract()?;
            let success: bool = out.get_item(3)?.get_item("success")?.extract()?;
            Ok((proprio, state, StepResult { reward, done, success }))
        })?;
        self.proprio = proprio;
        self.state = state;
        Ok(result)
    }

    /// The current frame, H×W×3 uint8, borrowed from the adapter's buffer.
    pub fn pixels(&self) -> &[u8] {
        self.pixels.as_slice()
    }

    pub fn frame_shape(&self) -> [usize; 3] {
        let s = self.pixels.shape();
        [s[0], s[1], s[2]]
    }

    pub fn proprio(&self) -> &[f32] {
        &self.proprio
    }

    /// The task's full state observation (what scripted and trained experts act on).
    pub fn state(&self) -> &[f64] {
        &self.state
    }

    /// The physical state (qpos, qvel, ...) that episode records store.
    pub fn physics_state(&self) -> Result<Vec<f64>> {
        Ok(with_python(|py| self.adapter.bind(py).call_method0("physics_state")?.extract())?)
    }

    /// The Python adapter object, for callers that drive it directly (experts).
    pub fn adapter(&self) -> &Py<PyAny> {
        &self.adapter
    }
}

impl Drop for TaskEnv {
    fn drop(&mut self) {
        let _ = with_python(|py| self.adapter.bind(py).call_method0("close").map(|_| ()));
    }
}
