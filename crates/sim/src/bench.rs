//! `coinbench bench sim`: what the bridge costs over calling the adapter from
//! Python, and what a vector of workers buys, per task.

use std::time::Instant;

use anyhow::Result;
use pyo3::prelude::*;
use serde::{Deserialize, Serialize};

use crate::python::with_python;
use crate::vector::{Placement, VecEnv};
use crate::TaskEnv;
use coinbench_core::render::RenderSettings;
use coinbench_core::spec::TaskSpec;

/// The fixed action sequence both sides step with (`coinbench_envs.bench.wave`).
pub fn wave(action_dim: usize, t: usize) -> Vec<f32> {
    (0..action_dim).map(|j| ((t as f64) * 0.3 + j as f64).sin() as f32 * 0.8).collect()
}

/// The median of `v` (NaN when empty): benchmarks report medians of repeats.
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        return f64::NAN;
    }
    let m = v.len() / 2;
    if v.len() % 2 == 1 {
        v[m]
    } else {
        0.5 * (v[m - 1] + v[m])
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct SimBench {
    pub task: String,
    /// Median ms per full step (physics + render) through the Rust bridge.
    pub bridge_step_ms: f64,
    /// The same with the adapter called directly from Python.
    pub python_step_ms: f64,
    pub python_physics_ms: f64,
    pub python_render_ms: f64,
    /// bridge / python − 1.
    pub bridge_overhead: f64,
    /// env-steps per second of a vector of 1 and of 2 worker processes.
    pub vector1_steps_per_s: f64,
    pub vector2_steps_per_s: f64,
    pub vector2_vs_vector1: f64,
    /// One worker rasterising with one llvmpipe thread, as each of 2 workers does on
    /// 2 cores: the baseline at equal resources per worker.
    pub vector1_one_render_thread_steps_per_s: f64,
    pub vector2_vs_vector1_one_render_thread: f64,
}

/// Benchmarks one task over `steps` steps per measurement, each repeated `repeats`
/// times (medians).
pub fn bench_task(spec: &TaskSpec, render: &RenderSettings, steps: usize, repeats: usize) -> Result<SimBench> {
    // Direct Python and the bridge take turns, `repeats` times: a single run of each
    // gave per-task overheads from −36% to +17% on this noisy machine.
    let time_direct = || {
        with_python(|py| {
            let json = py.import("json")?;
            let s = json.call_method1("loads", (spec.to_json(),))?;
            let r = json.call_method1("loads", (render.to_json(),))?;
            let out = py.import("coinbench_envs.bench")?.call_method1("time_adapter", (s, r, steps))?;
            let get = |k: &str| -> PyResult<f64> { out.get_item(k)?.extract() };
            Ok((get("step_s")?, get("physics_s")?, get("render_s")?))
        })
    };
    let mut env = TaskEnv::new(spec, render)?;
    let (mut direct_runs, mut bridge_runs) = (Vec::new(), Vec::new());
    for _ in 0..repeats.max(1) {
        direct_runs.push(time_direct()?);
        bridge_runs.push(bridge_step_s(&mut env, spec, steps)?);
    }
    drop(env);
    let direct = (
        median(direct_runs.iter().map(|d| d.0).collect()),
        median(direct_runs.iter().map(|d| d.1).collect()),
        median(direct_runs.iter().map(|d| d.2).collect()),
    );
    let bridge = median(bridge_runs);

    let vector_rate = |n: usize| vector_steps_per_s(spec, render, n, steps, repeats);
    let v1 = vector_rate(1)?;
    let v2 = vector_rate(2)?;
    // A lone worker gets every core's llvmpipe thread (vector.py), so part of what 2
    // workers could add is already used by one. The same worker with one thread
    // separates that from what the vector itself costs. The user's setting wins in
    // the workers, so it is set here around the measurement and restored after.
    let v1_one_thread = with_lp_threads("1", || vector_rate(1))?;
    Ok(SimBench {
        task: spec.id.clone(),
        bridge_step_ms: bridge * 1e3,
        python_step_ms: direct.0 * 1e3,
        python_physics_ms: direct.1 * 1e3,
        python_render_ms: direct.2 * 1e3,
        bridge_overhead: bridge / direct.0 - 1.0,
        vector1_steps_per_s: v1,
        vector2_steps_per_s: v2,
        vector2_vs_vector1: v2 / v1,
        vector1_one_render_thread_steps_per_s: v1_one_thread,
        vector2_vs_vector1_one_render_thread: v2 / v1_one_thread,
    })
}

/// The median seconds of a full step (physics + render) through the bridge, over
/// `steps` steps of [`wave`] from a reset at seed 1.
fn bridge_step_s(env: &mut TaskEnv, spec: &TaskSpec, steps: usize) -> Result<f64> {
    env.reset(1)?;
    let mut times = Vec::with_capacity(steps);
    for t in 0..steps {
        let action = wave(spec.action_dim, t);
        let start = Instant::now();
        let r = env.step(&action)?;
        times.push(start.elapsed().as_secs_f64());
        if r.done {
            env.reset(1)?;
        }
    }
    Ok(median(times))
}

/// How a `crop_viewport` frame differs from the centre crop of the whole frame
/// (`coinbench_envs.bench.compare_viewport`): per RGB channel, in grey levels.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FrameDifferences {
    pub frames: usize,
    pub frame_shape: [usize; 3],
    pub max_abs_diff: [u32; 3],
    pub mean_abs_diff: [f64; 3],
    /// The share of pixel values that differ at all.
    pub share_differing: f64,
    /// The control: against the crop one pixel down and right of the centre.
    pub mean_abs_diff_one_pixel_off: [f64; 3],
}

/// Drawing only the centre crop against rendering the whole frame and cropping it,
/// for one task: the frames' differences and the step time each way.
#[derive(Debug, Clone, Serialize)]
pub struct ViewportComparison {
    pub task: String,
    #[serde(flatten)]
    pub differences: FrameDifferences,
    /// Median ms per full step through the bridge, rendering the whole frame.
    pub render_then_crop_step_ms: f64,
    /// The same drawing only the `crop_viewport` centre.
    pub crop_viewport_step_ms: f64,
    /// render_then_crop / crop_viewport.
    pub speedup: f64,
}

/// Compares `render` (whole frames, cropped after) with the same settings drawing only
/// the centre `crop`: the differences over `frames` frames of the same states, and the
/// step times over `steps` steps, the two ways taking turns `repeats` times (medians).
pub fn compare_viewport(
    spec: &TaskSpec,
    render: &RenderSettings,
    crop: usize,
    frames: usize,
    steps: usize,
    repeats: usize,
) -> Result<ViewportComparison> {
    let viewport = render.clone().with_crop_viewport(crop);
    let differences: String = with_python(|py| {
        let json = py.import("json")?;
        let s = json.call_method1("loads", (spec.to_json(),))?;
        let r = json.call_method1("loads", (viewport.to_json(),))?;
        let out = py.import("coinbench_envs.bench")?.call_method1("compare_viewport", (s, r, frames))?;
        json.call_method1("dumps", (out,))?.extract()
    })?;
    let differences: FrameDifferences = serde_json::from_str(&differences)?;
    let (mut whole_env, mut viewport_env) = (TaskEnv::new(spec, render)?, TaskEnv::new(spec, &viewport)?);
    let (mut whole_runs, mut viewport_runs) = (Vec::new(), Vec::new());
    for _ in 0..repeats.max(1) {
        whole_runs.push(bridge_step_s(&mut whole_env, spec, steps)?);
        viewport_runs.push(bridge_step_s(&mut viewport_env, spec, steps)?);
    }
    let (whole, narrow) = (median(whole_runs), median(viewport_runs));
    Ok(ViewportComparison {
        task: spec.id.clone(),
        differences,
        render_then_crop_step_ms: whole * 1e3,
        crop_viewport_step_ms: narrow * 1e3,
        speedup: whole / narrow,
    })
}

/// Env steps per second of a vector of `n` workers: the median of `repeats` runs of
/// `steps` lockstep steps (after 3 warm-up steps), in one vector.
fn vector_steps_per_s(spec: &TaskSpec, render: &RenderSettings, n: usize, steps: usize, repeats: usize) -> Result<f64> {
    let mut v = VecEnv::new(spec, render, n, Placement::Workers)?;
    let seeds: Vec<Option<u64>> = (0..n).map(|i| Some(i as u64 + 1)).collect();
    v.reset(&seeds)?;
    let mut rates = Vec::with_capacity(repeats);
    for _ in 0..repeats.max(1) {
        let warm = 3;
        let mut start = Instant::now();
        for t in 0..steps + warm {
            if t == warm {
                start = Instant::now();
            }
            let actions: Vec<f32> = (0..n).flat_map(|_| wave(spec.action_dim, t)).collect();
            v.step(&actions, None)?;
            if v.result(0).done {
                v.reset(&seeds)?;
            }
        }
        rates.push((steps * n) as f64 / start.elapsed().as_secs_f64());
    }
    Ok(median(rates))
}

/// Runs `f` with `LP_NUM_THREADS` set in the embedded interpreter's environment (which
/// spawned workers inherit), then restores what was there.
fn with_lp_threads<T>(threads: &str, f: impl FnOnce() -> Result<T>) -> Result<T> {
    let previous: Option<String> = with_python(|py| {
        let environ = py.import("os")?.getattr("environ")?;
        let previous = environ.call_method1("get", ("LP_NUM_THREADS",))?.extract()?;
        environ.set_item("LP_NUM_THREADS", threads)?;
        Ok(previous)
    })?;
    let out = f();
    with_python(|py| {
        let environ = py.import("os")?.getattr("environ")?;
        match &previous {
            Some(v) => environ.set_item("LP_NUM_THREADS", v),
            None => environ.call_method1("pop", ("LP_NUM_THREADS", py.None())).map(|_| ()),
        }
    })?;
    out
}
