//! `coinbench bench chunk` (and the chunk section of `bench perf`): peak memory and step
//! time of finetuning against the exact chunked backward's chunk size ([`crate::chunked`]),
//! each size in a fresh child process so that one run's peak cannot hide another's. The
//! peak is the process's resident set (VmHWM) on the CPU and the CUDA caching
//! allocator's `max_memory_allocated` on a GPU; the per-frame activation bytes are the
//! slope of the peak against the chunk.

use std::process::Command;
use std::time::Instant;

use anyhow::{Context, Result};
use coinbench_core::TaskSpec;
use coinbench_sim::bench::median;
use serde::{Deserialize, Serialize};
use tch::Device;

use crate::bench::{write_synthetic_store, BenchModel};
use crate::optim::{GroupedOptimizer, OptimConfig};
use crate::trainer::{batch_gradients, EncoderBatchNorm, Learner, Strategy, TrainConfig, TrainRecipe};

const GB: f64 = 1e9;

/// One child's measurement: `steps` training steps at one chunk setting.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ChunkPoint {
    /// The `encoder_chunk` asked for (None: automatic).
    pub chunk_asked: Option<usize>,
    /// The chunk the steps ran with (None: the whole batch's frames at once).
    pub chunk: Option<usize>,
    /// Distinct frames the encoder saw in the first step.
    pub frames_per_step: usize,
    pub peak_rss_gb: f64,
    /// CUDA: `torch.cuda.max_memory_allocated` over the steps.
    pub cuda_peak_gb: Option<f64>,
    pub step_s: Vec<f64>,
    /// Median over the steps after the first (the first warms the allocator up), or the
    /// only step.
    pub median_step_s: f64,
}

/// The child side: `steps` steps of `strategy` on `model` at `chunk` (None: automatic),
/// batches of `batch` samples of the store at `store_dir`, on `device`.
pub fn chunk_step_run(
    store_dir: &std::path::Path,
    model: &str,
    strategy: Strategy,
    batch: usize,
    chunk: Option<usize>,
    steps: usize,
    device: Device,
) -> Result<ChunkPoint> {
    let store = coinbench_demos::store::DemoStore::open(store_dir)?;
    let m = BenchModel::on(model, store.proprio_dim(), store.action_dim(), device)?;
    if strategy == Strategy::Peft {
        for (name, t) in m.encoder_vs.variables() {
            if !m.encoder.is_added(&name) {
                let _ = t.set_requires_grad(false);
            }
        }
    }
    // Running BatchNorm statistics make every encoder chunkable; memory and time are a
    // batch-statistics run's.
    let recipe = TrainRecipe {
        batch_size: batch,
        encoder_chunk: chunk,
        encoder_batch_norm: Some(EncoderBatchNorm::Running),
        ..TrainRecipe::paper()
    };
    let cfg = TrainConfig { show_progress: true, ..TrainConfig::with_recipe(recipe, strategy, device, 0, model) };
    cfg.numerics().apply()?;
    let used = crate::trainer::encoder_chunk(&cfg, m.encoder.as_ref(), &m.encoder_vs, &store)?;
    let mut optimizer = GroupedOptimizer::for_encoder_and_policy(
        Some((m.encoder.as_ref(), &m.encoder_vs)),
        &m.policy_vs,
        &OptimConfig::paper(),
    )?;
    let learner =
        Learner { encoder: m.encoder.as_ref(), encoder_vs: &m.encoder_vs, policy: &m.policy, policy_vs: &m.policy_vs };
    if let Device::Cuda(i) = device {
        coinbench_sim::torch_state::reset_cuda_peak(i)?;
    }
    // Samples spread over the store, as a shuffled epoch's batches are.
    let stride = (store.num_frames() / batch).max(1);
    let mut times = Vec::with_capacity(steps);
    let mut frames_per_step = 0;
    for step in 0..steps {
        let samples: Vec<usize> = (0..batch).map(|i| (i * stride + step) % store.num_frames()).collect();
        if step == 0 {
            let mut rows: Vec<usize> =
                samples.iter().flat_map(|&t| crate::policy::history_indices(store.episode_start_of(t), t)).collect();
            rows.sort_unstable();
            rows.dedup();
            frames_per_step = rows.len();
        }
        let started = Instant::now();
        let lower = "lower `--chunks` or `--batch`";
        crate::guard::libtorch("a training step of the chunk benchmark", lower, || {
            let (_, grads) = batch_gradients(&cfg, learner, &store, &optimizer, &samples, used);
            optimizer.step_with(&grads);
            if let Device::Cuda(i) = device {
                tch::Cuda::synchronize(i as i64);
            }
        })?;
        times.push(started.elapsed().as_secs_f64());
    }
    let cuda_peak_gb = match device {
        Device::Cuda(i) => Some(coinbench_sim::torch_state::cuda_allocated(i)?.1 as f64 / GB),
        _ => None,
    };
    let peak = coinbench_core::files::peak_rss_bytes().context("reading VmHWM from /proc/self/status")?;
    let timed = if times.len() > 1 { times[1..].to_vec() } else { times.clone() };
    Ok(ChunkPoint {
        chunk_asked: chunk,
        chunk: used,
        frames_per_step,
        peak_rss_gb: peak as f64 / GB,
        cuda_peak_gb,
        median_step_s: median(timed),
        step_s: times,
    })
}

/// Every chunk setting's measurement, and what they show.
#[derive(Debug, Clone, Serialize)]
pub struct ChunkBench {
    pub model: String,
    pub strategy: String,
    pub batch: usize,
    pub device: String,
    pub points: Vec<ChunkPoint>,
    /// Slope of the peak against the chunk over the chunked points, in MB per frame
    /// (least squares; None with fewer than two chunk sizes).
    pub activation_mb_per_frame: Option<f64>,
    /// Each chunked point's median step time over the unchunked one's (the recompute's cost).
    pub step_time_vs_whole: Vec<Option<f64>>,
}

/// The peak a point reports: the CUDA allocator's on a GPU, the resident set's otherwise.
fn peak_gb(p: &ChunkPoint) -> f64 {
    p.cuda_peak_gb.unwrap_or(p.peak_rss_gb)
}

/// What `bench chunk` trains: `steps` steps of `strategy` on `model` in batches of `batch`,
/// on `device` (its `--device` text).
#[derive(Clone, Copy)]
pub struct ChunkSetup<'a> {
    pub model: &'a str,
    pub strategy: Strategy,
    pub batch: usize,
    pub steps: usize,
    pub device: &'a str,
}

/// Runs one child per entry of `chunks` (`None`: no chunking asked, i.e. automatic: whole
/// batches on the CPU, the fitting chunk on CUDA) on a synthetic store of `spec`'s shapes
/// under `scratch`, through this binary's hidden `bench chunk-step`.
pub fn bench_chunks(
    spec: &TaskSpec,
    setup: &ChunkSetup,
    chunks: &[Option<usize>],
    scratch: &std::path::Path,
) -> Result<ChunkBench> {
    let ChunkSetup { model, strategy, batch, steps, device: device_arg } = *setup;
    std::fs::create_dir_all(scratch)?;
    let tmp = tempfile::Builder::new().prefix("bench-chunk-").tempdir_in(scratch)?;
    let store_dir = tmp.path().join("store");
    // Enough frames that a batch's histories are mostly distinct, as in a 100-demo store.
    write_synthetic_store(&store_dir, spec, (8 * batch).max(500), 500)?;
    let exe = std::env::current_exe().context("locating this binary to run the chunk children")?;
    let bar = coinbench_core::progress::bar(true, chunks.len(), "chunk sizes");
    let mut points = Vec::new();
    for chunk in chunks {
        let mut cmd = Command::new(&exe);
        cmd.args(["--device", device_arg, "bench", "chunk-step", "--store"]).arg(&store_dir);
        cmd.args(["--model", model, "--strategy", strategy.name(), "--batch", &batch.to_string()]);
        cmd.args(["--steps", &steps.to_string()]);
        if let Some(c) = chunk {
            cmd.args(["--chunk", &c.to_string()]);
        }
        let out = cmd.output().context("running a child of the chunk benchmark")?;
        anyhow::ensure!(out.status.success(), "the chunk child failed:\n{}", String::from_utf8_lossy(&out.stderr));
        let line = out.stdout.split(|&b| b == b'\n').rfind(|l| !l.is_empty()).unwrap_or(&[]);
        points.push(serde_json::from_slice(line).context("the chunk child's JSON line")?);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let chunked: Vec<(f64, f64)> =
        points.iter().filter_map(|p: &ChunkPoint| p.chunk.map(|c| (c as f64, peak_gb(p) * 1e3))).collect();
    let whole = points.iter().find(|p| p.chunk.is_none()).map(|p| p.median_step_s);
    Ok(ChunkBench {
        model: model.into(),
        strategy: strategy.name().into(),
        batch,
        device: device_arg.into(),
        activation_mb_per_frame: slope(&chunked),
        step_time_vs_whole: points.iter().map(|p| p.chunk.and_then(|_| whole.map(|w| p.median_step_s / w))).collect(),
        points,
    })
}

/// Least-squares slope of y against x; None with fewer than two distinct x.
fn slope(points: &[(f64, f64)]) -> Option<f64> {
    let n = points.len() as f64;
    let (mx, my) = points.iter().fold((0.0, 0.0), |(a, b), (x, y)| (a + x / n, b + y / n));
    let sxx: f64 = points.iter().map(|(x, _)| (x - mx).powi(2)).sum();
    (points.len() >= 2 && sxx > 0.0).then(|| points.iter().map(|(x, y)| (x - mx) * (y - my)).sum::<f64>() / sxx)
}
