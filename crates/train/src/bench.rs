//! `coinbench bench eval` and `bench train`: evaluation throughput of the pipelined
//! vector against the sequential batch-1 loop (in this binary) and against a plain
//! Python loop, the ideal bound measured from the parts, and training throughput
//! against PyTorch eager on the same model.

use std::process::Command;
use std::time::Instant;

use anyhow::{Context, Result};
use coinbench_core::{paths, RenderSettings, TaskSpec};
use coinbench_models::{build_encoder, preprocess, ModelId};
use coinbench_sim::bench::{median, wave};
use coinbench_sim::reference::ReferenceProcess;
use coinbench_sim::{Placement, VecEnv};
use serde::Serialize;
use tch::{nn::VarStore, Device, Kind, Tensor};

use crate::evaluate::{EvalSetup, Evaluator, PolicyActor};
use crate::optim::{GroupedOptimizer, OptimConfig};
use crate::policy::{flare_fuse, Policy, PolicyConfig};
use crate::trainer::encode_frames;

/// The timm name of a ViT preset, for the PyTorch references.
fn timm_name(model: &str) -> Result<&'static str> {
    Ok(match model {
        "vit-ti16" => "vit_tiny_patch16_224",
        "vit-s16" => "vit_small_patch16_224",
        "vit-b16" => "vit_base_patch16_224",
        "vit-l14" => "vit_large_patch14_224",
        other => anyhow::bail!("the PyTorch reference knows plain ViT presets only, not `{other}`"),
    })
}

/// A randomly initialised encoder and BC policy for `model` (seed 0), on the CPU: what
/// the benchmarks time (speed and memory do not depend on the weights' values).
pub(crate) struct BenchModel {
    pub(crate) encoder_vs: VarStore,
    pub(crate) encoder: Box<dyn coinbench_models::Encoder>,
    pub(crate) policy_vs: VarStore,
    pub(crate) policy: Policy,
}

impl BenchModel {
    fn new(model: &str, proprio_dim: usize, action_dim: usize) -> Result<BenchModel> {
        BenchModel::on(model, proprio_dim, action_dim, Device::Cpu)
    }

    pub(crate) fn on(model: &str, proprio_dim: usize, action_dim: usize, device: Device) -> Result<BenchModel> {
        let id = ModelId::parse(model)?;
        tch::manual_seed(0);
        let (encoder_vs, encoder) = coinbench_models::build_on(device, |vs| build_encoder(&id, vs.root() / "encoder"))?;
        let config = PolicyConfig::new(encoder.feature_dim(), proprio_dim as i64, action_dim as i64);
        let (policy_vs, policy) =
            coinbench_models::build_on(device, |vs| Ok(Policy::new(&(vs.root() / "policy"), config)))?;
        Ok(BenchModel { encoder_vs, encoder, policy_vs, policy })
    }

    pub(crate) fn parameters(&self) -> i64 {
        self.encoder_vs.variables().values().chain(self.policy_vs.variables().values()).map(|t| t.numel() as i64).sum()
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct EvalBench {
    pub task: String,
    pub model: String,
    pub episodes: usize,
    pub horizon: usize,
    pub workers: usize,
    /// The vector's schedule: 2 groups overlap simulation with inference, 1 batches all.
    pub vector_groups: usize,
    pub vector_torch_threads: i32,
    pub sequential_steps_per_s: f64,
    pub vector_steps_per_s: f64,
    pub python_steps_per_s: f64,
    /// Seconds per lockstep of all envs' simulation + render in the vector, no policy.
    pub sim_round_s: f64,
    /// Seconds per batched encoder + policy forward over all envs, on 1 thread ...
    pub model_batch_s: f64,
    /// ... and on every core.
    pub model_batch_all_cores_s: f64,
    pub ideal_steps_per_s: f64,
    pub eval_vector_vs_sequential: f64,
    pub eval_vector_vs_python: f64,
    pub eval_fraction_of_bound: f64,
    pub repeats: usize,
    /// Each repeat's measurements, in the order taken.
    pub rounds: Vec<EvalRound>,
}

/// One repeat of the evaluation benchmark (env-steps/s, seconds).
#[derive(Debug, Clone, Serialize)]
pub struct EvalRound {
    pub sequential: f64,
    pub vector: f64,
    pub python: f64,
    pub sim_round: f64,
    pub model_one: f64,
    pub model_all: f64,
    pub ideal: f64,
}

/// Env-steps per second of one evaluation of `evaluator`'s setup.
fn eval_rate(
    evaluator: &mut Evaluator,
    encoder: &dyn coinbench_models::Encoder,
    policy: &Policy,
    seed: u64,
    device: Device,
) -> Result<f64> {
    let mut actor = PolicyActor::new(encoder, policy, evaluator.setup().envs, 224, device);
    let out = evaluator.run(crate::evaluate::EvalRound::first(seed), &mut actor)?;
    Ok(out.env_steps as f64 / out.wall_s)
}

/// Env-steps per second of the plain Python loop, in its own process like a user's script.
fn python_rate(spec: &TaskSpec, render: &RenderSettings, model: &str, episodes: usize, seed: u64) -> Result<f64> {
    let script = paths::python_dir().join("tools").join("bench_python_eval.py");
    let out = Command::new(paths::venv_python())
        .arg(&script)
        .arg(spec.to_json())
        .arg(render.to_json())
        .args(["--episodes", &episodes.to_string(), "--model", timm_name(model)?, "--seed", &seed.to_string()])
        .output()
        .context("running the Python reference loop")?;
    anyhow::ensure!(out.status.success(), "the Python reference failed:\n{}", String::from_utf8_lossy(&out.stderr));
    let json: serde_json::Value =
        serde_json::from_slice(out.stdout.split(|&b| b == b'\n').rfind(|l| !l.is_empty()).unwrap_or(&[]))?;
    json["steps_per_s"].as_f64().context("steps_per_s")
}

/// Seconds per lockstep of the vector's simulation and rendering alone (no policy):
/// the envs' part of the bound, as the workers really share the cores.
fn sim_round_s(vector: &mut VecEnv, steps: usize) -> Result<f64> {
    let n = vector.num_envs();
    let dim = vector.spec().action_dim;
    vector.reset(&(0..n).map(|i| Some(i as u64 + 1)).collect::<Vec<_>>())?;
    let mut times = Vec::with_capacity(steps);
    for t in 0..steps {
        let actions: Vec<f32> = (0..n).flat_map(|_| wave(dim, t)).collect();
        let start = Instant::now();
        vector.step(&actions, None)?;
        times.push(start.elapsed().as_secs_f64());
        if (0..n).any(|i| vector.result(i).done) {
            vector.reset(&(0..n).map(|i| Some(i as u64 + 1)).collect::<Vec<_>>())?;
        }
    }
    Ok(median(times))
}

/// Seconds (median of 3) of one evaluation step's model work on `threads` libtorch
/// threads: encode every env's frame, fuse a 3-frame history, run the policy.
fn policy_step_s(
    encoder: &dyn coinbench_models::Encoder,
    policy: &Policy,
    frames: &Tensor,
    proprio: Option<&Tensor>,
    threads: usize,
) -> f64 {
    let previous = tch::get_num_threads();
    tch::set_num_threads(threads as i32);
    let mut times = Vec::new();
    // Run 0 is an untimed warm-up (the allocator, lazy inits, cuDNN's first choice of
    // algorithms), so that the median is of 3 warm runs rather than absorbing a cold one.
    for run in 0..4 {
        let start = Instant::now();
        coinbench_models::no_grad(|| {
            let f = encode_frames(encoder, frames, 224, false);
            let hist = Tensor::stack(&[&f, &f, &f], 1);
            let _ = policy.forward_t(&flare_fuse(&hist, proprio), false);
        });
        // CUDA kernels run asynchronously: the time is the kernels', not their launches'.
        let seconds = crate::timing::synced_seconds(frames.device(), start);
        if run > 0 {
            times.push(seconds);
        }
    }
    tch::set_num_threads(previous);
    median(times)
}

/// Evaluation throughput of the three loops and the bound from the parts. Each repeat
/// measures every loop and part once, in turn, and every ratio is the median of the
/// repeats' ratios: measured as blocks, one loop after another, the machine's drift
/// (±40% within minutes here) lands on one loop only.
pub fn bench_eval(
    spec: &TaskSpec,
    render: &RenderSettings,
    model: &str,
    episodes: usize,
    repeats: usize,
) -> Result<EvalBench> {
    let BenchModel { encoder, policy, .. } = BenchModel::new(model, spec.proprio.dim, spec.action_dim)?;
    let setup = |envs: usize, placement: Placement| EvalSetup {
        spec: spec.clone(),
        render: render.clone(),
        episodes,
        envs,
        placement,
        // The vector schedules itself as runs do (`pipeline_plan`).
        torch_threads: None,
        show_progress: false,
    };
    let mut sequential_eval = Evaluator::new(setup(1, Placement::InProcess))?;
    let mut vector_eval = Evaluator::new(setup(episodes, Placement::Workers))?;
    let mut sim_vector = VecEnv::new(spec, render, episodes, Placement::Workers)?;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let (vector_groups, vector_torch_threads) =
        crate::evaluate::pipeline_plan(episodes, Placement::Workers, cores, Device::Cpu);

    let (height, width) = render.frame_size();
    let frames = Tensor::randint(256, [episodes as i64, height as i64, width as i64, 3], (Kind::Uint8, Device::Cpu));
    let proprio = (spec.proprio.dim > 0)
        .then(|| Tensor::zeros([episodes as i64, spec.proprio.dim as i64], (Kind::Float, Device::Cpu)));
    let model_time = |threads: usize| policy_step_s(encoder.as_ref(), &policy, &frames, proprio.as_ref(), threads);

    let mut rounds: Vec<EvalRound> = Vec::with_capacity(repeats);
    for r in 0..repeats.max(1) {
        let seed = 100 + r as u64 * 1000;
        let sequential = eval_rate(&mut sequential_eval, encoder.as_ref(), &policy, seed, Device::Cpu)?;
        let vector = eval_rate(&mut vector_eval, encoder.as_ref(), &policy, seed, Device::Cpu)?;
        let python = python_rate(spec, render, model, episodes, seed)?;
        let sim_round = sim_round_s(&mut sim_vector, spec.horizon.min(40))?;
        let (model_one, model_all) = (model_time(1), model_time(cores));
        // The better of the two schedules, each perfect: a pipeline, where the envs'
        // simulation hides behind (or hides) a 1-thread policy forward over all envs;
        // or the simulation, then the policy on every core.
        let round = sim_round.max(model_one).min(sim_round + model_all);
        rounds.push(EvalRound {
            sequential,
            vector,
            python,
            sim_round,
            model_one,
            model_all,
            ideal: episodes as f64 / round,
        });
    }
    let m = |f: fn(&EvalRound) -> f64| median(rounds.iter().map(f).collect());
    Ok(EvalBench {
        task: spec.id.clone(),
        model: model.into(),
        episodes,
        horizon: spec.horizon,
        workers: episodes,
        vector_groups,
        vector_torch_threads,
        sequential_steps_per_s: m(|r| r.sequential),
        vector_steps_per_s: m(|r| r.vector),
        python_steps_per_s: m(|r| r.python),
        sim_round_s: m(|r| r.sim_round),
        model_batch_s: m(|r| r.model_one),
        model_batch_all_cores_s: m(|r| r.model_all),
        ideal_steps_per_s: m(|r| r.ideal),
        eval_vector_vs_sequential: m(|r| r.vector / r.sequential),
        eval_vector_vs_python: m(|r| r.vector / r.python),
        eval_fraction_of_bound: m(|r| r.vector / r.ideal),
        repeats,
        rounds,
    })
}

/// The evaluation at one worker count, with the policy on the device asked for.
#[derive(Debug, Clone, Serialize)]
pub struct ScalingPoint {
    pub workers: usize,
    /// Env-steps per second of the vector's evaluation (one episode per worker).
    pub steps_per_s: f64,
    /// Seconds per lockstep of the workers' simulation and rendering alone.
    pub sim_round_s: f64,
    /// Seconds per batched encoder + policy forward over the workers' frames.
    pub model_batch_s: f64,
    /// The bound from the parts: the slower of the two, each perfect and overlapped.
    pub bound_steps_per_s: f64,
    pub fraction_of_bound: f64,
}

/// How the evaluation scales with its workers (1, 2, 4, … as given) with the policy on
/// `device`: where a GPU takes the policy, the workers' simulation is the whole cost.
pub fn eval_scaling(
    spec: &TaskSpec,
    render: &RenderSettings,
    model: &str,
    workers: &[usize],
    device: Device,
) -> Result<Vec<ScalingPoint>> {
    let BenchModel { encoder, policy, .. } = BenchModel::on(model, spec.proprio.dim, spec.action_dim, device)?;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut points = Vec::new();
    for &w in workers {
        let setup = EvalSetup {
            spec: spec.clone(),
            render: render.clone(),
            episodes: w,
            envs: w,
            placement: Placement::Workers,
            torch_threads: None,
            show_progress: false,
        };
        let steps_per_s = eval_rate(&mut Evaluator::new(setup)?, encoder.as_ref(), &policy, 100, device)?;
        let sim_round = sim_round_s(&mut VecEnv::new(spec, render, w, Placement::Workers)?, spec.horizon.min(40))?;
        let (height, width) = render.frame_size();
        let frames = Tensor::randint(256, [w as i64, height as i64, width as i64, 3], (Kind::Uint8, device));
        let proprio =
            (spec.proprio.dim > 0).then(|| Tensor::zeros([w as i64, spec.proprio.dim as i64], (Kind::Float, device)));
        let model_batch = policy_step_s(encoder.as_ref(), &policy, &frames, proprio.as_ref(), cores);
        let bound = w as f64 / sim_round.max(model_batch);
        points.push(ScalingPoint {
            workers: w,
            steps_per_s,
            sim_round_s: sim_round,
            model_batch_s: model_batch,
            bound_steps_per_s: bound,
            fraction_of_bound: steps_per_s / bound,
        });
    }
    Ok(points)
}

#[derive(Debug, Clone, Serialize)]
pub struct TrainBench {
    pub model: String,
    pub batch: usize,
    pub rust_images_per_s: f64,
    pub pytorch_images_per_s: f64,
    /// The median over the interleaved steps of PyTorch's step time over tch's.
    pub train_vs_pytorch: f64,
    /// Each interleaved step's PyTorch time over tch's, in order (the spread the median hides).
    pub step_ratios: Vec<f64>,
    /// Where a step's time goes on each side: the median seconds of each part.
    pub parts: Vec<StepPart>,
}

/// The parts of a training step, in order, as both sides time them.
pub const STEP_PARTS: [&str; 4] = ["preprocess", "forward", "backward", "optimizer"];

/// One part of a training step on both sides (median seconds over the timed steps).
#[derive(Debug, Clone, Serialize)]
pub struct StepPart {
    pub part: String,
    pub tch_s: f64,
    pub pytorch_s: f64,
    /// PyTorch's time over tch's: above 1, tch is faster at this part.
    pub pytorch_over_tch: f64,
}

/// A step's total and its parts' seconds, [`STEP_PARTS`] order.
type StepTimes = (f64, [f64; 4]);

/// One training step of the PyTorch reference, with its parts' times.
fn reference_step(pytorch: &mut ReferenceProcess) -> Result<StepTimes> {
    let reply = pytorch.ask(&serde_json::json!({ "step": true }))?;
    let seconds = |v: &serde_json::Value| v.as_f64().with_context(|| format!("the reference answered {reply}"));
    let mut parts = [0.0; 4];
    for (slot, name) in parts.iter_mut().zip(STEP_PARTS) {
        *slot = seconds(&reply["parts"][name])?;
    }
    Ok((seconds(&reply["seconds"])?, parts))
}

fn step_parts(rust: &[StepTimes], torch: &[StepTimes]) -> Vec<StepPart> {
    STEP_PARTS
        .iter()
        .enumerate()
        .map(|(i, part)| {
            let (tch_s, pytorch_s) =
                (median(rust.iter().map(|s| s.1[i]).collect()), median(torch.iter().map(|s| s.1[i]).collect()));
            StepPart { part: part.to_string(), tch_s, pytorch_s, pytorch_over_tch: pytorch_s / tch_s.max(1e-12) }
        })
        .collect()
}

/// Finetuning steps (encoder + policy, AdamW) on random frame histories, against the
/// same steps in PyTorch eager, the two sides taking turns step by step. `(action_dim,
/// proprio_dim)` size the policy; `reference_env` is set in the PyTorch process's
/// environment (None: removed), e.g. its allocator's settings.
pub fn bench_train(
    model: &str,
    batch: usize,
    steps: usize,
    (action_dim, proprio_dim): (usize, usize),
    reference_env: &[(&str, Option<String>)],
) -> Result<TrainBench> {
    let BenchModel { encoder_vs: vs, encoder, policy_vs: pvs, policy } =
        BenchModel::new(model, proprio_dim, action_dim)?;
    // The optimiser training uses: AdamW with layer-wise decay groups.
    let mut opt =
        GroupedOptimizer::for_encoder_and_policy(Some((encoder.as_ref(), &vs)), &pvs, &OptimConfig::default())?;
    let b = batch as i64;
    let frames = Tensor::randint(256, [3 * b, 256, 256, 3], (Kind::Uint8, Device::Cpu));
    let proprio = Tensor::randn([b, proprio_dim as i64], (Kind::Float, Device::Cpu));
    let target = Tensor::randn([b, action_dim as i64], (Kind::Float, Device::Cpu));
    let mut rust_step = || -> Result<StepTimes> {
        let mut marks = vec![Instant::now()];
        let images = preprocess::crop_normalize(&frames, 224, &encoder.normalization());
        marks.push(Instant::now());
        let f = encoder.forward_t(&images, true).view([b, 3, -1]);
        let p = (proprio_dim > 0).then(|| proprio.shallow_clone());
        let loss = policy.forward_t(&flare_fuse(&f, p.as_ref()), true).mse_loss(&target, tch::Reduction::Mean);
        marks.push(Instant::now());
        let grads = opt.gradients(&loss);
        marks.push(Instant::now());
        opt.step_with(&grads);
        marks.push(Instant::now());
        let part = |i: usize| (marks[i + 1] - marks[i]).as_secs_f64();
        Ok(((marks[4] - marks[0]).as_secs_f64(), [part(0), part(1), part(2), part(3)]))
    };
    let script = paths::python_dir().join("tools").join("bench_python_train.py");
    let args: Vec<String> = [
        ("--model", timm_name(model)?.to_string()),
        ("--batch", batch.to_string()),
        ("--action-dim", action_dim.to_string()),
        ("--proprio-dim", proprio_dim.to_string()),
    ]
    .into_iter()
    .flat_map(|(k, v)| [k.to_string(), v])
    .collect();
    let mut pytorch =
        ReferenceProcess::start(&script, &args, reference_env).context("starting the PyTorch training reference")?;
    let mut pytorch_step = || reference_step(&mut pytorch);
    // Two warm-up steps each, then the sides take turns step by step, the first
    // alternating, so that a drift favours neither.
    for _ in 0..2 {
        rust_step()?;
        pytorch_step()?;
    }
    let (mut rust, mut torch) = (Vec::new(), Vec::new());
    for i in 0..steps {
        if i % 2 == 0 {
            rust.push(rust_step()?);
            torch.push(pytorch_step()?);
        } else {
            torch.push(pytorch_step()?);
            rust.push(rust_step()?);
        }
    }
    let images = 3.0 * batch as f64;
    let total = |steps: &[StepTimes]| median(steps.iter().map(|s| s.0).collect());
    let step_ratios: Vec<f64> = rust.iter().zip(&torch).map(|(r, t)| t.0 / r.0).collect();
    Ok(TrainBench {
        model: model.into(),
        batch,
        rust_images_per_s: images / total(&rust),
        pytorch_images_per_s: images / total(&torch),
        // Images/s ratio: the median of the steps' PyTorch-time / tch-time.
        train_vs_pytorch: median(step_ratios.clone()),
        step_ratios,
        parts: step_parts(&rust, &torch),
    })
}

/// One training run of the memory benchmark.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct MemoryPoint {
    pub store_frames: usize,
    /// Samples per forward/backward piece (None: the whole batch at once).
    pub micro_batch: Option<usize>,
    pub store_gb: f64,
    pub peak_rss_gb: f64,
    pub steps: usize,
    pub seconds: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct MemoryBench {
    pub model: String,
    pub strategy: String,
    pub batch: usize,
    /// Weights, gradients and AdamW's two moments: 16 bytes per parameter.
    pub model_gb: f64,
    /// Every store size with whole batches, then the largest with micro-batches.
    pub points: Vec<MemoryPoint>,
    /// Whole batches, at the largest store.
    pub train_peak_rss_gb: f64,
    /// Micro-batches, at the largest store.
    pub train_peak_rss_gb_micro: f64,
    pub demo_store_gb: f64,
    /// Peak RSS growth per GB of store between the smallest and the largest store.
    pub rss_gb_per_store_gb: f64,
}

const GB: f64 = 1e9;

/// Writes a store of `frames` frames of `spec`'s shapes, in episodes of `episode_len`,
/// with seeded random pixels: memory does not depend on what the pixels show, and
/// rendering gigabytes of real frames would take the benchmark an hour.
pub fn write_synthetic_store(
    dir: &std::path::Path,
    spec: &TaskSpec,
    frames: usize,
    episode_len: usize,
) -> Result<coinbench_demos::store::DemoStore> {
    use coinbench_demos::store::{DemoMeta, DemoSource, DemoWriter, EpisodeData, ExpertInfo};
    let crop = coinbench_core::protocol::CROP;
    let meta = DemoMeta::for_task(
        spec,
        crop,
        serde_json::json!({"synthetic": true}),
        ExpertInfo {
            name: "none (random pixels, memory benchmark)".into(),
            quality: serde_json::Value::Null,
            weights_sha256: None,
        },
        DemoSource::Imported { from: "synthetic".into(), set: None },
    );
    let mut writer = DemoWriter::create(dir, meta)?;
    tch::manual_seed(0);
    let mut written = 0;
    let mut seed = 0;
    while written < frames {
        let len = episode_len.min(frames - written);
        let pixels =
            Vec::<u8>::try_from(Tensor::randint(256, [(len * crop * crop * 3) as i64], (Kind::Uint8, Device::Cpu)))?;
        let actions = Vec::<f32>::try_from(
            Tensor::rand([(len * spec.action_dim) as i64], (Kind::Float, Device::Cpu)) * 2.0 - 1.0,
        )?;
        let proprio = vec![0.0f32; len * spec.proprio.dim];
        writer.push_episode(&EpisodeData {
            seed,
            init_state: &[],
            frames: &pixels,
            actions: &actions,
            proprio: &proprio,
            rewards: &vec![0.0; len],
            successes: &vec![false; len],
            success: false,
        })?;
        written += len;
        seed += 1;
    }
    writer.finish()
}

/// The child side of the memory benchmark: `steps` finetuning steps of `model` on the
/// store at `store_dir` through the real training loop, then this process's peak RSS.
pub fn train_memory_run(
    store_dir: &std::path::Path,
    model: &str,
    batch: usize,
    micro_batch: Option<usize>,
    steps: usize,
) -> Result<MemoryPoint> {
    use crate::trainer::{train, Learner, Strategy, TrainConfig, TrainRecipe};
    let started = Instant::now();
    let store = coinbench_demos::store::DemoStore::open(store_dir)?;
    let BenchModel { encoder_vs: vs, encoder, policy_vs: pvs, policy } =
        BenchModel::new(model, store.proprio_dim(), store.action_dim())?;
    let recipe = TrainRecipe { epochs: 1, batch_size: batch, warmup_epochs: 0, micro_batch, ..TrainRecipe::paper() };
    let cfg = TrainConfig {
        max_steps: Some(steps),
        show_progress: false,
        ..TrainConfig::with_recipe(recipe, Strategy::Finetune, Device::Cpu, 0, model)
    };
    train(
        &cfg,
        Learner { encoder: encoder.as_ref(), encoder_vs: &vs, policy: &policy, policy_vs: &pvs },
        &store,
        &mut |_, _| Ok(0.0),
        &mut |_| {},
    )?;
    let peak = coinbench_core::files::peak_rss_bytes().context("reading VmHWM from /proc/self/status")?;
    let store_bytes = std::fs::metadata(store_dir.join(coinbench_demos::store::FRAMES_FILE))?.len();
    Ok(MemoryPoint {
        store_frames: store.num_frames(),
        micro_batch,
        store_gb: store_bytes as f64 / GB,
        peak_rss_gb: peak as f64 / GB,
        steps,
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// Peak resident memory of finetuning `model` on stores of each size in `store_frames`
/// with whole batches, and on the largest with pieces of `micro_batch` samples. Each
/// run is a fresh child process (`coinbench bench train-memory`), so that one run's
/// peak cannot hide another's. The stores live in a temporary directory under `scratch`.
pub fn bench_train_memory(
    spec: &TaskSpec,
    model: &str,
    batch: usize,
    micro_batch: usize,
    steps: usize,
    store_frames: &[usize],
    scratch: &std::path::Path,
) -> Result<MemoryBench> {
    anyhow::ensure!(!store_frames.is_empty(), "the memory benchmark needs at least one store size");
    let params = BenchModel::new(model, spec.proprio.dim, spec.action_dim)?.parameters();
    std::fs::create_dir_all(scratch)?;
    // Removed on drop, also when a run fails.
    let tmp = tempfile::Builder::new().prefix("bench-memory-").tempdir_in(scratch)?;
    let exe = std::env::current_exe().context("locating this binary to run the training child")?;
    let child = |dir: &std::path::Path, micro: Option<usize>| -> Result<MemoryPoint> {
        let mut cmd = Command::new(&exe);
        cmd.args(["bench", "train-memory", "--store"]).arg(dir);
        cmd.args(["--model", model, "--batch", &batch.to_string(), "--steps", &steps.to_string()]);
        if let Some(m) = micro {
            cmd.args(["--micro-batch", &m.to_string()]);
        }
        let out = cmd.output().context("running the training child of the memory benchmark")?;
        anyhow::ensure!(out.status.success(), "the training child failed:\n{}", String::from_utf8_lossy(&out.stderr));
        let line = out.stdout.split(|&b| b == b'\n').rfind(|l| !l.is_empty()).unwrap_or(&[]);
        serde_json::from_slice(line).context("the training child's JSON line")
    };
    let mut sizes = store_frames.to_vec();
    sizes.sort_unstable();
    let mut points = Vec::new();
    for (i, &frames) in sizes.iter().enumerate() {
        let dir = tmp.path().join(format!("store-{frames}"));
        write_synthetic_store(&dir, spec, frames, 500)?;
        points.push(child(&dir, None)?);
        if i + 1 == sizes.len() {
            points.push(child(&dir, Some(micro_batch))?);
        }
        std::fs::remove_dir_all(&dir)?;
    }
    let whole: Vec<&MemoryPoint> = points.iter().filter(|p| p.micro_batch.is_none()).collect();
    let (first, last) = (whole[0], whole[whole.len() - 1]);
    let growth = if last.store_gb > first.store_gb {
        (last.peak_rss_gb - first.peak_rss_gb) / (last.store_gb - first.store_gb)
    } else {
        0.0
    };
    Ok(MemoryBench {
        model: model.into(),
        strategy: "finetune".into(),
        batch,
        model_gb: 16.0 * params as f64 / GB,
        train_peak_rss_gb: last.peak_rss_gb,
        train_peak_rss_gb_micro: points[points.len() - 1].peak_rss_gb,
        demo_store_gb: last.store_gb,
        rss_gb_per_store_gb: growth,
        points,
    })
}
