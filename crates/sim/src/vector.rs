//! N envs of one task stepping in lockstep, each in its own spawned worker process
//! (`python/coinbench_envs/vector.py`), or all in this process for N=1 and for the
//! sequential baseline.
//!
//! Frames arrive in one shared-memory block that the workers render into; `frames()`
//! borrows it, so a frame is copied once per step at most (worker → shared memory).

use anyhow::Result;
use pyo3::prelude::*;
use pyo3::types::PyList;

use crate::env::{check_action, StepResult};
use crate::frames::FrameBuffer;
use crate::python::with_python;
use coinbench_core::paths;
use coinbench_core::render::RenderSettings;
use coinbench_core::spec::TaskSpec;

/// A worker's default answer limit ([`VecEnv::set_worker_timeout`]): a step of any task
/// takes well under a second, a reset a few; `COINBENCH_WORKER_TIMEOUT_S` overrides it.
pub const WORKER_TIMEOUT_S: f64 = 600.0;

/// What [`VecEnv::inject_fault`] breaks in a worker (tests).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WorkerFault {
    /// Dies at once without a word, as a segfaulting simulator.
    Crash,
    /// Its next step raises.
    RaiseOnStep,
    /// Its next step never answers.
    HangOnStep,
}

/// Where the envs of a vector run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Placement {
    /// All envs in this process, stepped one after the other.
    InProcess,
    /// One spawned worker process per env.
    Workers,
}

pub struct VecEnv {
    spec: TaskSpec,
    render: RenderSettings,
    num_envs: usize,
    placement: Placement,
    vector: Py<PyAny>,
    frames: FrameBuffer,
    proprio: Vec<f32>,
    rewards: Vec<f64>,
    dones: Vec<bool>,
    successes: Vec<bool>,
    pending: Option<Vec<usize>>,
    /// Whether the envs render ([`VecEnv::set_rendering`]).
    rendering: bool,
}

impl VecEnv {
    pub fn new(spec: &TaskSpec, render: &RenderSettings, num_envs: usize, placement: Placement) -> Result<Self> {
        anyhow::ensure!(num_envs > 0, "a vector needs at least one env");
        let workers = match placement {
            Placement::InProcess => 0,
            Placement::Workers => num_envs,
        };
        let python = paths::venv_python().display().to_string();
        let (vector, frames) = with_python(|py| {
            let json = py.import("json")?;
            let spec_obj = json.call_method1("loads", (spec.to_json(),))?;
            let render_obj = json.call_method1("loads", (render.to_json(),))?;
            let module = py.import("coinbench_envs.vector")?;
            let vector = module.getattr("VectorEnv")?.call1((spec_obj, render_obj, num_envs, workers, python))?;
            let frames = FrameBuffer::new(&vector.getattr("frames")?)?;
            Ok((vector.unbind(), frames))
        })?;
        let timeout = std::env::var("COINBENCH_WORKER_TIMEOUT_S").ok().and_then(|v| v.parse::<f64>().ok());
        let vec_env = VecEnv {
            spec: spec.clone(),
            render: render.clone(),
            num_envs,
            placement,
            vector,
            frames,
            proprio: vec![0.0; num_envs * spec.proprio.dim],
            rewards: vec![0.0; num_envs],
            dones: vec![false; num_envs],
            successes: vec![false; num_envs],
            pending: None,
            rendering: true,
        };
        vec_env.set_worker_timeout(timeout.unwrap_or(WORKER_TIMEOUT_S))?;
        Ok(vec_env)
    }

    pub fn spec(&self) -> &TaskSpec {
        &self.spec
    }

    pub fn render_settings(&self) -> &RenderSettings {
        &self.render
    }

    pub fn num_envs(&self) -> usize {
        self.num_envs
    }

    pub fn placement(&self) -> Placement {
        self.placement
    }

    fn pull(&mut self) -> Result<()> {
        let (proprio, rewards, dones, successes) = with_python(|py| {
            let v = self.vector.bind(py);
            let proprio: Vec<Vec<f32>> = v.getattr("proprio")?.call_method0("tolist")?.extract()?;
            let rewards: Vec<f64> = v.getattr("rewards")?.call_method0("tolist")?.extract()?;
            let dones: Vec<bool> = v.getattr("dones")?.call_method0("tolist")?.extract()?;
            let successes: Vec<bool> = v.getattr("successes")?.call_method0("tolist")?.extract()?;
            Ok((proprio, rewards, dones, successes))
        })?;
        self.proprio = proprio.concat();
        self.rewards = rewards;
        self.dones = dones;
        self.successes = successes;
        Ok(())
    }

    /// Resets env i with `seeds[i]`; `None` leaves env i as it is.
    pub fn reset(&mut self, seeds: &[Option<u64>]) -> Result<()> {
        anyhow::ensure!(seeds.len() == self.num_envs, "reset needs {} seeds, got {}", self.num_envs, seeds.len());
        anyhow::ensure!(self.pending.is_none(), "reset while a step is in flight");
        with_python(|py| {
            let seeds = PyList::new(py, seeds.iter().copied())?;
            self.vector.bind(py).call_method1("reset", (seeds,)).map(|_| ())
        })?;
        self.pull()
    }

    /// Sends `actions` (N × action_dim, row-major) to the envs in `active` (all if
    /// None) and returns at once: the workers simulate and render while the caller
    /// does other work. `step_wait` collects the results.
    pub fn step_async(&mut self, actions: &[f32], active: Option<&[usize]>) -> Result<()> {
        anyhow::ensure!(self.pending.is_none(), "step_async called twice without step_wait");
        let dim = self.spec.action_dim;
        anyhow::ensure!(
            actions.len() == self.num_envs * dim,
            "{}: {} action values for {} envs; each env takes {dim} (check the policy's output size)",
            self.spec.id,
            actions.len(),
            self.num_envs
        );
        let active: Vec<usize> = match active {
            Some(a) => a.to_vec(),
            None => (0..self.num_envs).collect(),
        };
        for &i in &active {
            anyhow::ensure!(i < self.num_envs, "env index {i} out of range (vector of {})", self.num_envs);
            check_action(&self.spec, &actions[i * dim..(i + 1) * dim])?;
        }
        with_python(|py| {
            let np = py.import("numpy")?;
            let actions = np.call_method1("asarray", (actions.to_vec(),))?;
            self.vector.bind(py).call_method1("step_async", (actions, active.clone())).map(|_| ())
        })?;
        self.pending = Some(active);
        Ok(())
    }

    /// Waits for the step sent by `step_async`; returns the envs that were stepped.
    pub fn step_wait(&mut self) -> Result<Vec<usize>> {
        let active = self.pending.take().ok_or_else(|| anyhow::anyhow!("step_wait without step_async"))?;
        with_python(|py| self.vector.bind(py).call_method0("step_wait").map(|_| ()))?;
        self.pull()?;
        Ok(active)
    }

    pub fn step(&mut self, actions: &[f32], active: Option<&[usize]>) -> Result<()> {
        self.step_async(actions, active)?;
        self.step_wait().map(|_| ())
    }

    /// Frames on (the default) or off for every env. Off, a step costs only the physics
    /// (the renderer reads the simulation and never changes it) and [`VecEnv::frames`]
    /// keeps what was rendered last: for an actor that never looks at frames.
    pub fn set_rendering(&mut self, on: bool) -> Result<()> {
        anyhow::ensure!(self.pending.is_none(), "set_rendering while a step is in flight");
        if on != self.rendering {
            with_python(|py| self.vector.bind(py).call_method1("set_rendering", (on,)).map(|_| ()))?;
            self.rendering = on;
        }
        Ok(())
    }

    pub fn rendering(&self) -> bool {
        self.rendering
    }

    /// All frames, N×H×W×3 uint8, borrowed from the shared buffer.
    pub fn frames(&self) -> &[u8] {
        self.frames.as_slice()
    }

    /// Env i's frame, H×W×3.
    pub fn frame(&self, i: usize) -> &[u8] {
        let size = self.frame_len();
        &self.frames()[i * size..(i + 1) * size]
    }

    pub fn frame_len(&self) -> usize {
        self.render.frame_bytes()
    }

    pub fn proprio(&self, i: usize) -> &[f32] {
        let d = self.spec.proprio.dim;
        &self.proprio[i * d..(i + 1) * d]
    }

    pub fn proprio_all(&self) -> &[f32] {
        &self.proprio
    }

    pub fn result(&self, i: usize) -> StepResult {
        StepResult { reward: self.rewards[i], done: self.dones[i], success: self.successes[i] }
    }

    /// Env i's full state observation.
    pub fn state(&self, i: usize) -> Result<Vec<f64>> {
        Ok(with_python(|py| self.vector.bind(py).getattr("state")?.get_item(i)?.extract())?)
    }

    /// Env i's physical state (qpos, qvel, ...).
    pub fn physics_state(&self, i: usize) -> Result<Vec<f64>> {
        Ok(with_python(|py| self.vector.bind(py).call_method1("physics_state", (i,))?.extract())?)
    }

    /// The worker processes' ids (empty in process).
    pub fn worker_pids(&self) -> Result<Vec<u32>> {
        Ok(with_python(|py| self.vector.bind(py).call_method0("worker_pids")?.extract())?)
    }

    /// Test hook: a broken simulator in worker `i` (not in process).
    pub fn inject_fault(&self, i: usize, fault: WorkerFault) -> Result<()> {
        let name = match fault {
            WorkerFault::Crash => "crash",
            WorkerFault::RaiseOnStep => "raise_on_step",
            WorkerFault::HangOnStep => "hang_on_step",
        };
        Ok(with_python(|py| self.vector.bind(py).call_method1("inject_fault", (i, name)).map(|_| ()))?)
    }

    /// How long a worker may take to answer a reset or a step before the vector calls it
    /// hung, names it and its last command, and shuts the workers down.
    pub fn set_worker_timeout(&self, seconds: f64) -> Result<()> {
        Ok(with_python(|py| self.vector.bind(py).setattr("step_timeout", seconds))?)
    }

    /// Shuts the workers down (also done on drop).
    pub fn close(&mut self) -> Result<()> {
        Ok(with_python(|py| self.vector.bind(py).call_method0("close").map(|_| ()))?)
    }
}

impl Drop for VecEnv {
    fn drop(&mut self) {
        let _ = self.close();
    }
}
