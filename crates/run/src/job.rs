//! One training run (task × model × strategy × seed under a preset), end to end:
//! demos (made if missing), encoder and policy, BC training with evaluation every
//! 5 epochs, the result file after every evaluation, the best checkpoint.
//!
//! Result files are written atomically with `status: running` after each
//! evaluation and `complete` at the end, so an interrupted run never reads as
//! complete; running the same seed again skips a complete run (unless forced) and
//! redoes an incomplete one.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use coinbench_core::{paths, DemoSet, TaskSpec};
use coinbench_models::{build_encoder, load_weights, ModelId, Weights};
use coinbench_report::schema::{RunResult, Status, RANDOM_ACTOR};
use tch::{nn::VarStore, Device};

use crate::checkpoint::{self, RunConfig, WeightsFile, CHECKPOINT_SCHEMA, ENCODER_FILE, OPTIMIZER_FILE, POLICY_FILE};
use crate::metrics::{MetricsLog, Mirror};
use crate::preset::Preset;
use coinbench_demos::demo_set::open_set_store;
use coinbench_demos::generate::{generate, GenerateConfig};
use coinbench_demos::store::{DemoRecipe, DemoSource, DemoStore};
use coinbench_train::evaluate::{EvalOutcome, EvalRound, EvalSetup, Evaluator, PolicyActor, RandomActor};
use coinbench_train::optim::GroupedOptimizer;
use coinbench_train::policy::{Policy, PolicyConfig};
use coinbench_train::recording::{EpisodeRecording, Recorder};
use coinbench_train::trainer::{train, Learner, Strategy, TrainConfig};

/// What the command line asks for.
#[derive(Debug, Clone)]
pub struct RunRequest {
    pub task: String,
    pub preset: Preset,
    pub model: String,
    pub weights: String,
    pub strategy: Strategy,
    pub seed: u64,
    pub device: Device,
    /// Rerun even if a complete result exists.
    pub force: bool,
    /// Continue an interrupted run from its last evaluation instead of starting over.
    pub resume: bool,
    pub show_progress: bool,
    /// A demo store named by the user (`--demos DIR`) instead of the preset's: used as it
    /// is, whatever its episode count (it must be of the task, and rendered as evaluation renders).
    pub demos: Option<PathBuf>,
    /// Where the per-epoch metrics are mirrored besides `seed<S>.metrics.jsonl` (`--log`).
    pub log: Vec<Mirror>,
    /// Keep the best evaluation's first episode as the policy saw it ([`best_video_path`]).
    pub video: bool,
}

static DEVICE: std::sync::OnceLock<Device> = std::sync::OnceLock::new();
static DEVICE_CHOICE: std::sync::OnceLock<String> = std::sync::OnceLock::new();

/// The device models are built on, from `--device`: `auto` (CUDA device 0 when libtorch
/// sees one, else the CPU), `cpu`, `cuda` or `cuda:N`. A CUDA device that is not there
/// is refused here, before any work, rather than failing inside libtorch later.
pub fn choose_device(choice: &str) -> Result<Device> {
    let device = match choice {
        "auto" => Device::cuda_if_available(),
        other => coinbench_train::trainer::parse_device(other)
            .map_err(|e| anyhow::anyhow!("--device {other}: {e}; choose auto, cpu, cuda or cuda:N"))?,
    };
    if let Device::Cuda(i) = device {
        let count = tch::Cuda::device_count();
        anyhow::ensure!(
            (i as i64) < count,
            "--device {choice}: libtorch sees {count} CUDA device(s){}; `coinbench doctor` says what this \
             machine has, and --device cpu (or auto) runs without one",
            if count > 0 { format!(" (cuda:0 … cuda:{})", count - 1) } else { String::new() }
        );
    }
    let _ = DEVICE.set(device);
    let _ = DEVICE_CHOICE.set(choice.to_string());
    Ok(device)
}

/// `--device` as given (`auto` where it was not): a command that needs a GPU tells an
/// explicit `cpu` from `auto` on a machine without one.
pub fn device_choice() -> &'static str {
    DEVICE_CHOICE.get().map_or("auto", String::as_str)
}

/// The device training, evaluation, analysis and benchmarks build their models on: the
/// one `--device` chose ([`choose_device`]), else CUDA when present.
pub fn default_device() -> Device {
    *DEVICE.get_or_init(Device::cuda_if_available)
}

/// The demo store `preset`'s runs of `task` read: the preset's own, or the imported set's
/// one (`demo_set`), which every preset naming that set shares.
pub fn demos_dir(preset: &Preset, task: &str) -> PathBuf {
    match preset.demo_set {
        DemoSet::Generated => paths::demos_dir(preset.demos_name(), task),
        set => paths::demo_set_dir(set.name(), task),
    }
}

/// Refuses to make demos for a preset that trains on an imported set.
fn require_generated(preset: &Preset, spec: &TaskSpec) -> Result<()> {
    anyhow::ensure!(
        preset.demo_set.is_generated(),
        "the preset `{}` trains on {}'s demo set (`demo_set: {}`): its demos are imported with `{}`, not generated",
        preset.name,
        preset.demo_set.display_name(),
        preset.demo_set,
        coinbench_demos::demo_set::fetch_command(preset.demo_set, spec.domain)
    );
    Ok(())
}

/// `demos generate`: the task's demo store made anew (`force`) or for the first time.
/// The old store steps aside as `<dir>.replaced-<pid>` and comes back if generation
/// fails, or, if the process is killed, at the next use of the store.
pub fn generate_demos(preset: &Preset, spec: &TaskSpec, force: bool, show_progress: bool) -> Result<DemoStore> {
    require_generated(&preset.for_task(spec)?, spec)?;
    let dir = demos_dir(preset, &spec.id);
    restore_set_aside(&dir)?;
    if dir.exists() && !force {
        bail!("{} already exists; pass --force to regenerate it", dir.display());
    }
    let aside = set_aside_path(&dir, std::process::id());
    if dir.exists() {
        std::fs::rename(&dir, &aside)?;
    }
    match ensure_demos(preset, spec, show_progress) {
        Ok(store) => {
            if aside.exists() {
                std::fs::remove_dir_all(&aside)?;
            }
            Ok(store)
        }
        Err(err) => {
            if aside.exists() {
                let _ = std::fs::remove_dir_all(&dir);
                std::fs::rename(&aside, &dir)?;
            }
            Err(err)
        }
    }
}

fn set_aside_path(dir: &Path, pid: u32) -> PathBuf {
    let mut name = dir.file_name().unwrap_or_default().to_os_string();
    name.push(format!(".replaced-{pid}"));
    dir.with_file_name(name)
}

/// A store set aside by a `demos generate --force` that is no longer running: it comes
/// back where no new store took its place, and goes where one did.
pub fn restore_set_aside(dir: &Path) -> Result<()> {
    let (Some(parent), Some(name)) = (dir.parent(), dir.file_name()) else { return Ok(()) };
    let prefix = format!("{}.replaced-", name.to_string_lossy());
    let Ok(entries) = std::fs::read_dir(parent) else { return Ok(()) };
    for entry in entries.flatten() {
        let file_name = entry.file_name().to_string_lossy().to_string();
        let Some(pid) = file_name.strip_prefix(&prefix).and_then(|p| p.parse::<u32>().ok()) else { continue };
        let running = pid == std::process::id() || Path::new(&format!("/proc/{pid}")).exists();
        if running {
            continue;
        }
        let aside = entry.path();
        if dir.exists() {
            std::fs::remove_dir_all(&aside)?;
        } else {
            std::fs::rename(&aside, dir)?;
            eprintln!(
                "{}: restored the demo store an interrupted `demos generate --force` had set aside",
                dir.display()
            );
        }
    }
    Ok(())
}

/// The task's demo store under `preset`, generated with the task's expert if missing.
pub fn ensure_demos(preset: &Preset, spec: &TaskSpec, show_progress: bool) -> Result<DemoStore> {
    let preset = &preset.for_task(spec)?;
    let task = preset.task(spec);
    if !preset.demo_set.is_generated() {
        let render = preset.render.describe(&task);
        let store = open_set_store(preset.demo_set, &task, &render, preset.demos_for(spec), &preset.name)?;
        if show_progress {
            eprintln!("{}: training on {}", spec.id, demo_provenance(&store));
        }
        return Ok(store);
    }
    let dir = demos_dir(preset, &spec.id);
    // Runs of one task started together (a sweep's array tasks) would otherwise all
    // generate the same store: the first makes it under the lock, the others wait and open it.
    let _generating = lock_beside(&dir)?;
    restore_set_aside(&dir)?;
    if !dir.exists() {
        let cfg = GenerateConfig {
            spec: task.clone(),
            render: preset.render.clone(),
            episodes: preset.demos_for(spec),
            max_attempts: 4 * preset.demos_for(spec) + 8,
            // One worker per core: generation is simulation and rendering only.
            workers: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(2),
            show_progress,
        };
        let (_, quality) = generate(&cfg, &dir)?;
        if show_progress {
            eprintln!(
                "{}: {} demos kept of {} attempts; expert {} {:.1} over all, {:.1} over kept ({:.0} s)",
                spec.id,
                quality.kept,
                quality.attempts,
                quality.metric,
                quality.score_all,
                quality.score_kept,
                quality.wall_s
            );
        }
    }
    let store = DemoStore::open(&dir)?;
    store.verify_once()?;
    store.require_render(&preset.render.describe(&task))?;
    // Only a generated store names an expert to compare with: an imported one (pen's
    // CortexBench demos) is used without the task's expert ever being trained here.
    let expert_weights = match (&spec.expert_training, &store.meta().source) {
        (Some(_), DemoSource::Generated) => Some(coinbench_experts::ExpertFiles::of(&spec.id).weights_sha256()?),
        _ => None,
    };
    let recipe = DemoRecipe {
        episodes: preset.demos_for(spec),
        horizon: task.horizon,
        keep: spec.demo_keep,
        expert: &spec.expert,
        expert_weights: expert_weights.as_deref(),
        action_noise: spec.demo_action_noise,
    };
    store.require_generated_like(&recipe, &preset.name)?;
    if show_progress {
        eprintln!("{}: training on {}", spec.id, demo_provenance(&store));
    }
    Ok(store)
}

/// A demo store the user named: verified, of the task, rendered as the run evaluates.
fn named_demos(dir: &Path, preset: &Preset, spec: &TaskSpec, show_progress: bool) -> Result<DemoStore> {
    let store = DemoStore::open(dir)?;
    store.verify_once()?;
    anyhow::ensure!(
        store.meta().task == spec.id,
        "--demos {}: the store is of `{}`, the run of `{}`",
        dir.display(),
        store.meta().task,
        spec.id
    );
    store.require_render(&preset.render.describe(&preset.task(spec)))?;
    if show_progress {
        eprintln!("{}: training on {} (named with --demos)", spec.id, demo_provenance(&store));
    }
    Ok(store)
}

/// Which demos a run uses, as its result records them: how many, generated or imported.
pub fn demo_provenance(store: &DemoStore) -> String {
    let meta = store.meta();
    match &meta.source {
        DemoSource::Generated => {
            format!("{} demos generated by `{}` ({})", store.num_episodes(), meta.expert.name, store.dir().display())
        }
        DemoSource::Imported { set: Some(origin), .. } => format!(
            "{} demos of {}'s {} set ({}, {}{}): its renderer made their frames, this harness's the evaluation's, \
             and the views can differ",
            store.num_episodes(),
            origin.set.display_name(),
            origin.suite,
            origin.entry,
            origin.archive,
            origin.archive_sha256.as_deref().map(|s| format!(" sha256 {s}")).unwrap_or_default()
        ),
        DemoSource::Imported { from, set: None } => format!(
            "all {} demos imported from {from}: CortexBench's renderer made their frames, this harness's the \
             evaluation's, and the views can differ",
            store.num_episodes()
        ),
    }
}

/// An exclusive lock on `DIR.lock`, held until the file is dropped (the kernel
/// releases it if the process dies).
fn lock_beside(dir: &Path) -> Result<std::fs::File> {
    let mut name = dir.file_name().context("demo dir has a name")?.to_os_string();
    name.push(".lock");
    let path = dir.with_file_name(name);
    std::fs::create_dir_all(path.parent().context("demo dir has a parent")?)?;
    let file = std::fs::File::create(&path).with_context(|| format!("creating {}", path.display()))?;
    file.lock().with_context(|| format!("locking {}", path.display()))?;
    Ok(file)
}

/// What the result records of its weights; named weights are fetched (or found in the
/// cache) first, so that the record holds their file's sha256.
fn result_weights(weights: &Weights) -> Result<Option<coinbench_report::WeightsRecord>> {
    if let Weights::Named(named) = weights {
        coinbench_models::named::cached(named)?;
    }
    let (Some(kind), Some(path)) = (weights.kind(), weights.path()) else { return Ok(None) };
    Ok(Some(coinbench_report::WeightsRecord {
        kind: kind.into(),
        path: path.display().to_string(),
        // The file's bytes, not its name, are what the run used.
        sha256: path.is_file().then(|| coinbench_core::sha256_of_file(path).ok()).flatten(),
    }))
}

/// The evaluation setup of `task` under `preset`.
pub fn eval_setup(preset: &Preset, task: &TaskSpec, spec: &TaskSpec, show_progress: bool) -> EvalSetup {
    let (envs, placement) = preset.eval_envs_for(spec);
    EvalSetup {
        spec: task.clone(),
        render: preset.render.clone(),
        episodes: preset.eval_episodes_for(spec),
        envs,
        placement,
        torch_threads: None,
        show_progress,
    }
}

/// What an earlier run of the same slot left.
enum Earlier {
    /// Nothing to reuse: start from scratch.
    Nothing,
    /// Complete, and not forced: it is the answer.
    Complete(RunResult),
    /// Interrupted, with a snapshot to continue from (`--resume`).
    Resumable(RunResult),
}

/// The settings of [`RunConfig`] that decide a run's numbers and are known before it
/// starts: what a complete result in the same slot is compared with before it is reused.
fn run_identity(req: &RunRequest, task: &TaskSpec) -> Result<serde_json::Value> {
    let mut identity = serde_json::json!({
        "task": task,
        "preset": req.preset,
        "model": req.model,
        "weights": req.weights,
        "strategy": req.strategy,
        "seed": req.seed,
        "render": req.preset.render,
        "eval_episodes": req.preset.eval_episodes_for(task),
        "demos_named": req.demos,
        "device_kind": device_kind(req.device),
    });
    if req.model == RANDOM_ACTOR {
        // Uniform random actions use no model: the device cannot change its numbers.
        identity.as_object_mut().expect("the identity is an object").remove("device_kind");
    }
    Ok(identity)
}

/// `cpu` or `cuda` (`mps`, `vulkan`): a run's device without its index. The same seed
/// gives other numbers on another kind (other kernels, TF32), so the kind is part of a
/// run's identity; which GPU of a kind is not.
pub fn device_kind(device: Device) -> String {
    let debug = format!("{device:?}");
    debug.split('(').next().unwrap_or_default().to_lowercase()
}

/// The device kind a result was made on: its `device_kind` where the config has one (the
/// random actor's), else from its provenance (`Cpu`, `Cuda(0)`); a result from before
/// provenance recorded devices was made on the CPU, as every run then was.
fn device_kind_of_result(config: &serde_json::Value) -> serde_json::Value {
    if let Some(kind) = config.get("device_kind") {
        return kind.clone();
    }
    let recorded = config.pointer("/provenance/device").and_then(|d| d.as_str()).filter(|d| !d.is_empty());
    serde_json::Value::from(recorded.map_or("cpu".to_string(), |d| d.split('(').next().unwrap_or(d).to_lowercase()))
}

/// Reads the slot's result file and decides what to do with it, saying why on stderr. A
/// complete result made with other settings (another weights file, an edited preset or
/// spec) is refused, naming what differs, rather than reprinted as this run's.
fn earlier_run(
    req: &RunRequest,
    identity: &serde_json::Value,
    result_path: &Path,
    resume_dir: &Path,
) -> Result<Earlier> {
    let Some(previous) = read_result(result_path) else { return Ok(Earlier::Nothing) };
    let (task, seed) = (&req.task, req.seed);
    if req.force {
        return Ok(Earlier::Nothing);
    }
    // Only the identity's keys: the result's config also holds what the run found (best epoch, …).
    let had: serde_json::Map<String, serde_json::Value> = identity
        .as_object()
        .expect("the identity is an object")
        .keys()
        .map(|k| match k.as_str() {
            "device_kind" => (k.clone(), device_kind_of_result(&previous.config)),
            _ => (k.clone(), previous.config.get(k).cloned().unwrap_or_default()),
        })
        .collect();
    let other_device = had.get("device_kind").filter(|kind| Some(*kind) != identity.get("device_kind")).cloned();
    let changed: Vec<String> = coinbench_core::settings_diff::differences(&had.into(), identity)
        .into_iter()
        .map(|d| format!("{}: {} → {}", d.key, d.had, d.now))
        .collect();
    // An unfinished run that is not resumed is started over whatever its settings were.
    let reused = previous.status == Status::Complete || req.resume;
    if let (true, Some(kind)) = (reused, other_device) {
        let kind = kind.as_str().unwrap_or("another device");
        let what = if previous.status == Status::Complete { "complete result" } else { "snapshot to resume" };
        bail!(
            "{task}: seed {seed}: the {what} {} was made on {kind}, and this run is on {}: the same seed gives \
             other numbers there. Pass --device {kind} to {} it there, or --force to redo it on {} (the old \
             result is replaced)",
            result_path.display(),
            device_kind(req.device),
            if previous.status == Status::Complete { "reuse" } else { "resume" },
            device_kind(req.device)
        );
    }
    if reused && !changed.is_empty() {
        let shown = changed.iter().take(6).cloned().collect::<Vec<_>>().join("; ");
        let more = if changed.len() > 6 { format!(" and {} more", changed.len() - 6) } else { String::new() };
        bail!(
            "{task}: seed {seed}: the result {} was made with other settings ({shown}{more}); pass --force to \
             redo it (the old result is replaced), or give the changed settings a preset of their own name",
            result_path.display()
        );
    }
    if previous.status == Status::Complete {
        // A video is usually wanted of the trained policy, which needs no retraining.
        let video = if req.video {
            format!(
                "; to record its best checkpoint's episodes without retraining: coinbench evaluate {} --video DIR",
                checkpoint_dir_of(&previous).display()
            )
        } else {
            String::new()
        };
        eprintln!("{task}: seed {seed} already complete ({}); pass --force to rerun{video}", result_path.display());
        return Ok(Earlier::Complete(previous));
    }
    checkpoint::recover(resume_dir)?;
    if req.resume && resume_dir.join("config.json").is_file() {
        return Ok(Earlier::Resumable(previous));
    }
    if req.resume {
        eprintln!("{task}: seed {seed}: nothing to resume (no snapshot in {}); starting over", resume_dir.display());
    } else {
        eprintln!(
            "{task}: seed {seed}: an unfinished run ({}) is started over; pass --resume to continue it instead",
            result_path.display()
        );
    }
    Ok(Earlier::Nothing)
}

/// `seed<S>.best.apng` beside a run's result: the first episode of the evaluation that
/// made the best checkpoint, as the policy saw it (`--video`). Replaced when a later
/// evaluation becomes the best, and removed then by a run without `--video`, so that it
/// never shows another checkpoint than the best.
pub fn best_video_path(result_path: &Path) -> PathBuf {
    result_path.with_extension(format!("best.{}", coinbench_train::recording::VIDEO_EXTENSION))
}

/// The encoder (with its weights loaded) and the freshly initialised policy of a run.
struct Models {
    id: ModelId,
    encoder_vs: VarStore,
    encoder: Box<dyn coinbench_models::Encoder>,
    policy_vs: VarStore,
    policy: Policy,
    policy_cfg: PolicyConfig,
}

impl Models {
    /// The model a run trains: PEFT freezes the backbone, and CoIn's PEFT variant adds
    /// its bottlenecks. Parsed before any demos are made, so a bad id costs nothing.
    fn id_for(req: &RunRequest, weights: &Weights) -> Result<ModelId> {
        let id = ModelId::parse(&req.model)?.with_weights(weights);
        Ok(if req.strategy == Strategy::Peft { id.peft_variant() } else { id })
    }

    fn build(req: &RunRequest, id: ModelId, spec: &TaskSpec, weights: &Weights) -> Result<Models> {
        tch::manual_seed(req.seed as i64);
        let (encoder_vs, encoder) = coinbench_models::build_on(req.device, |vs| {
            let encoder = build_encoder(&id, vs.root() / "encoder")?;
            load_weights(vs, &id, weights)?;
            Ok(encoder)
        })?;
        let policy_cfg = PolicyConfig::new(encoder.feature_dim(), spec.proprio.dim as i64, spec.action_dim as i64)
            .with_init(req.preset.policy_init);
        let (policy_vs, policy) =
            coinbench_models::build_on(req.device, |vs| Ok(Policy::new(&(vs.root() / "policy"), policy_cfg.clone())))?;
        Ok(Models { id, encoder_vs, encoder, policy_vs, policy, policy_cfg })
    }
}

/// A training run in progress: its result file and checkpoint config, kept on disk
/// after every evaluation.
struct SeedRun<'a> {
    req: &'a RunRequest,
    spec: TaskSpec,
    result: RunResult,
    config: RunConfig,
    checkpoint_dir: PathBuf,
    resume_dir: PathBuf,
    /// A frozen encoder's weights never change: once this run has written them, later
    /// saves link that file. (Only this run's file: an older checkpoint at the same
    /// place may hold other weights.)
    frozen_encoder: Option<PathBuf>,
    started: Instant,
}

impl SeedRun<'_> {
    /// Takes back the snapshot's weights and the evaluations up to its epoch (a kill
    /// between an evaluation and its snapshot loses that evaluation, which is redone);
    /// returns the epoch training goes on after and the optimiser state to go on with
    /// (none in a snapshot from before coinbench saved it: the moments then restart).
    fn resume(&mut self, previous: RunResult, models: &mut Models) -> Result<(usize, Option<PathBuf>)> {
        let saved = checkpoint::restore(&self.resume_dir, &mut models.encoder_vs, &mut models.policy_vs)?;
        let after = saved.saved_epoch.unwrap_or(0);
        let optimizer = Some(self.resume_dir.join(OPTIMIZER_FILE)).filter(|p| p.is_file());
        if optimizer.is_none() {
            eprintln!(
                "{}: seed {}: the snapshot has no optimiser state; its moments restart",
                self.spec.id, self.req.seed
            );
        }
        for evaluation in previous.evaluations.into_iter().filter(|e| e.epoch as usize <= after) {
            self.result.push_evaluation(evaluation);
        }
        eprintln!(
            "{}: seed {}: resuming after epoch {after} of {} ({} evaluations kept)",
            self.spec.id,
            self.req.seed,
            self.req.preset.recipe.epochs,
            self.result.evaluations.len()
        );
        Ok((after, optimizer))
    }

    fn save_result(&mut self) -> Result<()> {
        self.result.config = serde_json::to_value(&self.config)?;
        self.result.save(&paths::runs_dir())?;
        Ok(())
    }

    /// Evaluates the policy after `epoch` trained epochs, keeps the best checkpoint
    /// and the resume snapshot, and rewrites the result file.
    fn on_eval(
        &mut self,
        epoch: usize,
        optimizer: &GroupedOptimizer,
        models: &Models,
        evaluator: &mut Evaluator,
        crop: i64,
    ) -> Result<f64> {
        let req = self.req;
        let mut actor =
            PolicyActor::new(models.encoder.as_ref(), &models.policy, evaluator.setup().envs, crop, req.device);
        // Kept evaluations of a resumed run count: the index is the evaluation's place in the run.
        let round = EvalRound { seed: req.seed, evaluation: self.result.evaluations.len() };
        let mut first_episode = None;
        let mut recorder = req.video.then(|| {
            Recorder::new(1, |episode| {
                first_episode = Some(episode);
                Ok(())
            })
        });
        let outcome: EvalOutcome = evaluator.run_recording(round, &mut actor, recorder.as_mut())?;
        drop(recorder);
        let improved = self.result.push_evaluation(evaluation_record(&outcome, epoch));
        self.config.saved_epoch = Some(epoch);
        let frozen = self.frozen_encoder.clone();
        let encoder_file = || frozen.clone().map_or(WeightsFile::Save(&models.encoder_vs), WeightsFile::Link);
        if improved {
            self.config.best_epoch = Some(epoch);
            self.config.best_score = Some(outcome.score);
            let policy = WeightsFile::Save(&models.policy_vs);
            checkpoint::save(&self.checkpoint_dir, &self.config, encoder_file(), policy, None)?;
            self.keep_best_video(first_episode)?;
        }
        // The snapshot `--resume` continues from, saved before the result that refers to it;
        // after an improvement it holds the best checkpoint's weights, linked, not rewritten.
        let (encoder, policy) = if improved {
            let best = &self.checkpoint_dir;
            (WeightsFile::Link(best.join(ENCODER_FILE)), WeightsFile::Link(best.join(POLICY_FILE)))
        } else {
            (encoder_file(), WeightsFile::Save(&models.policy_vs))
        };
        checkpoint::save(&self.resume_dir, &self.config, encoder, policy, Some(optimizer))?;
        if req.strategy == Strategy::Frozen {
            self.frozen_encoder = Some(self.resume_dir.join(ENCODER_FILE));
        }
        self.save_result()?;
        if req.show_progress {
            eprintln!(
                "{} [{} preset] seed {} epoch {epoch}: {} {:.1} ({:.0} s, {} env steps)",
                self.spec.id,
                req.preset.name,
                req.seed,
                self.spec.metric.name(),
                outcome.score,
                outcome.wall_s,
                outcome.env_steps
            );
        }
        Ok(outcome.score)
    }

    /// Writes the new best evaluation's first episode over [`best_video_path`], or removes
    /// an older one there when this run records none.
    fn keep_best_video(&self, episode: Option<EpisodeRecording>) -> Result<()> {
        let path = best_video_path(&self.result.path_in(&paths::runs_dir()));
        match episode {
            Some(episode) => episode.write_apng(&path),
            None if path.exists() => {
                std::fs::remove_file(&path).with_context(|| format!("removing the outdated {}", path.display()))
            }
            None => Ok(()),
        }
    }

    /// Marks the result complete (the resume snapshot is no longer needed) or failed.
    fn finish(mut self, trained: Result<()>) -> Result<RunResult> {
        let elapsed = self.started.elapsed().as_secs_f64();
        match trained {
            Ok(()) => {
                self.result.finish(Status::Complete, elapsed);
                self.result.save(&paths::runs_dir())?;
                if self.resume_dir.exists() {
                    std::fs::remove_dir_all(&self.resume_dir)?;
                }
                Ok(self.result)
            }
            Err(err) => {
                self.result.finish(Status::Failed, elapsed);
                let _ = self.result.save(&paths::runs_dir());
                Err(err)
            }
        }
    }
}

/// Trains and evaluates one seed; returns its result (also written under results/runs).
pub fn run_seed(req: &RunRequest) -> Result<RunResult> {
    let started = Instant::now();
    let spec = TaskSpec::load(&req.task)?;
    // Everything below sees the preset as it runs this task (its per-task settings applied).
    let req = &RunRequest { preset: req.preset.for_task(&spec)?, ..req.clone() };
    let task = req.preset.task(&spec);
    let weights = Weights::parse(&req.weights)?;
    let result = RunResult::new(
        &spec.id,
        spec.domain,
        spec.metric,
        &req.model,
        result_weights(&weights)?,
        req.strategy,
        &req.preset.name,
        req.seed,
        serde_json::Value::Null,
    );
    let resume_dir = resume_dir_of(&result);
    let identity = run_identity(req, &task)?;
    let earlier = earlier_run(req, &identity, &result.path_in(&paths::runs_dir()), &resume_dir)?;
    if let Earlier::Complete(previous) = earlier {
        return Ok(previous);
    }
    if req.model == RANDOM_ACTOR {
        let result = RunResult { config: identity, ..result };
        return run_random_actor(req, &task, &spec, result, started);
    }
    let id = Models::id_for(req, &weights)?;
    let store = match &req.demos {
        Some(dir) => named_demos(dir, &req.preset, &spec, req.show_progress)?,
        None => ensure_demos(&req.preset, &spec, req.show_progress)?,
    };
    let mut models = Models::build(req, id, &spec, &weights)?;
    let config = run_config(req, &task, &store, &models);
    let checkpoint_dir = checkpoint_dir_of(&result);
    let mut run = SeedRun { req, spec, result, config, checkpoint_dir, resume_dir, frozen_encoder: None, started };
    let (resume_after_epoch, resume_optimizer) = match earlier {
        Earlier::Resumable(previous) => run.resume(previous, &mut models)?,
        _ => (0, None),
    };
    run.config.best_epoch = run.result.best.map(|b| b.epoch as usize);
    run.config.best_score = run.result.best.map(|b| b.score);
    run.save_result()?;

    let mut train_cfg = train_config(&req.preset, req.strategy, &models.id, req.device, req.seed, req.show_progress);
    train_cfg.resume_after_epoch = resume_after_epoch;
    train_cfg.resume_optimizer = resume_optimizer;
    let run_name = format!("{} {} {} seed {}", task.id, req.model, req.strategy, req.seed);
    let slot = run.result.path_in(Path::new("")).with_extension("");
    let metrics = MetricsLog::open(
        &run.result.path_in(&paths::runs_dir()),
        resume_after_epoch,
        &req.log,
        &paths::logs_dir_of(&slot),
        &run_name,
        &serde_json::to_value(&run.config)?,
    )?;
    let mut evaluator = Evaluator::new(eval_setup(&req.preset, &task, &run.spec, req.show_progress))?;
    let m = &models;
    let learner =
        Learner { encoder: m.encoder.as_ref(), encoder_vs: &m.encoder_vs, policy: &m.policy, policy_vs: &m.policy_vs };
    let trained = train(
        &train_cfg,
        learner,
        &store,
        &mut |epoch, optimizer| run.on_eval(epoch, optimizer, m, &mut evaluator, train_cfg.crop),
        &mut |report| {
            if coinbench_core::progress::verbose() {
                eprintln!("{run_name}: {}", epoch_line(report));
            }
            if let Err(e) = metrics.append(report) {
                eprintln!("{}: could not append to the metrics log: {e:#}", task.id);
            }
        },
    );
    drop(evaluator);
    run.finish(trained.map(|_| ()))
}

/// `--verbose`'s line for a trained epoch: what the metrics log records of it.
fn epoch_line(report: &coinbench_train::trainer::EpochReport) -> String {
    let encoder_lr = report.encoder_lr.map_or("frozen".to_string(), |lr| format!("{lr:.2e}"));
    format!(
        "epoch {} loss {:.5}, encoder lr {encoder_lr}, policy lr {:.2e}, {:.1} s, {:.1} samples/s",
        report.epoch, report.mean_loss, report.policy_lr, report.seconds, report.samples_per_s
    )
}

/// The numerics a run's preset chooses on its device, as its provenance records them.
fn numerics_of(req: &RunRequest) -> coinbench_train::numerics::Numerics {
    coinbench_train::numerics::Numerics::chosen(req.device, req.preset.recipe.tf32, req.preset.recipe.deterministic)
}

/// The config a run records before it trains (its best epoch and score are added as it goes).
fn run_config(req: &RunRequest, task: &TaskSpec, store: &DemoStore, models: &Models) -> RunConfig {
    RunConfig {
        schema: CHECKPOINT_SCHEMA.into(),
        task: task.clone(),
        preset: req.preset.clone(),
        model: req.model.clone(),
        weights: req.weights.clone(),
        strategy: req.strategy,
        seed: req.seed,
        render: req.preset.render.clone(),
        eval_episodes: req.preset.eval_episodes_for(task),
        demos: store.num_episodes(),
        demo_store: store.dir().to_path_buf(),
        demo_source: demo_provenance(store),
        demos_named: req.demos.clone(),
        demo_frames_sha256: store.frames_sha256().to_string(),
        policy: models.policy_cfg.clone(),
        best_epoch: None,
        best_score: None,
        saved_epoch: None,
        provenance: crate::provenance::Provenance::now(req.device, numerics_of(req)),
    }
}

/// The floor row: uniform random actions, evaluated at every evaluation the preset's
/// training would make (the same episodes, the same best-of rule), with no demos and
/// no training, so that a table shows how far above chance each row is.
fn run_random_actor(
    req: &RunRequest,
    task: &TaskSpec,
    spec: &TaskSpec,
    mut result: RunResult,
    started: Instant,
) -> Result<RunResult> {
    let preset = &req.preset;
    let mut evaluator = Evaluator::new(eval_setup(preset, task, spec, req.show_progress))?;
    let epochs = coinbench_core::protocol::evaluation_epochs(preset.recipe.epochs, preset.recipe.eval_every);
    for (evaluation, &epoch) in epochs.iter().enumerate() {
        let round = EvalRound { seed: req.seed, evaluation };
        let mut actor = RandomActor::new(spec.action_dim, req.seed ^ (evaluation as u64) << 32);
        let outcome = evaluator.run(round, &mut actor)?;
        result.push_evaluation(evaluation_record(&outcome, epoch));
        if req.show_progress {
            eprintln!(
                "{} [{} preset] seed {} random actions, evaluation {}: {} {:.1}",
                spec.id,
                preset.name,
                req.seed,
                evaluation + 1,
                spec.metric.name(),
                outcome.score
            );
        }
    }
    result.finish(Status::Complete, started.elapsed().as_secs_f64());
    result.save(&paths::runs_dir())?;
    Ok(result)
}

/// `results/checkpoints/<preset>/<task>/<row-slug>/seed<S>`.
pub fn checkpoint_dir_of(result: &RunResult) -> PathBuf {
    paths::checkpoint_dir(&result.preset, &result.task, &result.row_key().slug(), result.seed)
}

/// The snapshot of an unfinished run, beside its best checkpoint: `.../seed<S>-resume`.
pub fn resume_dir_of(result: &RunResult) -> PathBuf {
    paths::resume_dir(&result.preset, &result.task, &result.row_key().slug(), result.seed)
}

fn read_result(path: &Path) -> Option<RunResult> {
    let text = std::fs::read_to_string(path).ok()?;
    serde_json::from_str(&text).ok()
}

/// The trainer's settings under `preset`.
pub fn train_config(
    preset: &Preset,
    strategy: Strategy,
    id: &ModelId,
    device: Device,
    seed: u64,
    show: bool,
) -> TrainConfig {
    let mut recipe = preset.recipe.clone();
    if id.flavour == coinbench_models::Flavour::Clip {
        recipe.optim.encoder_lr = preset.clip_encoder_lr;
    }
    let mut cfg = TrainConfig::with_recipe(recipe, strategy, device, seed, &id.to_string());
    cfg.feature_cache_dir = Some(paths::feature_cache_dir());
    cfg.show_progress = show;
    cfg
}

/// Evaluates a saved checkpoint on its own task (or `task`, which must fit it) with
/// the run's seed, the way training evaluated it; the episodes `recorder` asks for are
/// recorded as the policy saw them.
pub fn evaluate_checkpoint(
    dir: &Path,
    task: Option<&str>,
    episodes: Option<usize>,
    seed: Option<u64>,
    device: Device,
    show: bool,
    recorder: Option<&mut Recorder>,
) -> Result<(RunConfig, EvalOutcome)> {
    let ckpt = checkpoint::load(dir, device)?;
    let config = ckpt.config.clone();
    let spec = match task {
        Some(t) => TaskSpec::load(t)?,
        None => TaskSpec::load(&config.task.id)?,
    };
    anyhow::ensure!(
        config.policy.action_dim as usize == spec.action_dim,
        "checkpoint {} outputs {} actions but {} takes {}: it was trained on {}",
        dir.display(),
        config.policy.action_dim,
        spec.id,
        spec.action_dim,
        config.task.id
    );
    anyhow::ensure!(
        config.policy.proprio_dim as usize == spec.proprio.dim,
        "checkpoint {} expects {} proprio values but {} gives {}",
        dir.display(),
        config.policy.proprio_dim,
        spec.id,
        spec.proprio.dim
    );
    let preset = &config.preset;
    let task_run = preset.task(&spec);
    let mut setup = eval_setup(preset, &task_run, &spec, show);
    if let Some(n) = episodes {
        setup.episodes = n;
        setup.envs = setup.envs.min(n);
    }
    let mut evaluator = Evaluator::new(setup)?;
    let crop = coinbench_core::protocol::CROP as i64;
    let mut actor = PolicyActor::new(ckpt.encoder.as_ref(), &ckpt.policy, evaluator.setup().envs, crop, device);
    // The episodes of the evaluation that made the checkpoint the best, so that its score
    // is reproduced (tasks whose evaluations draw new initial states differ per evaluation).
    let evaluation = config.best_epoch.map_or(0, |epoch| {
        coinbench_core::protocol::evaluation_index(epoch, preset.recipe.epochs, preset.recipe.eval_every)
    });
    let round = EvalRound { seed: seed.unwrap_or(config.seed), evaluation };
    let outcome = evaluator.run_recording(round, &mut actor, recorder).context("evaluating the checkpoint")?;
    Ok((config, outcome))
}

/// The result file's record of an evaluation made after `epoch` trained epochs.
fn evaluation_record(outcome: &EvalOutcome, epoch: usize) -> coinbench_report::schema::Evaluation {
    coinbench_report::schema::Evaluation {
        epoch: epoch as u32,
        score: outcome.score,
        episodes: outcome.episode_scores.len() as u32,
        episode_scores: outcome.episode_scores.clone(),
        episode_seeds: outcome.episode_seeds.clone(),
        episode_returns: outcome.episode_returns.clone(),
        wall_s: outcome.wall_s,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn request(preset: Preset, weights: &str) -> RunRequest {
        RunRequest {
            task: "metaworld-drawer-open".into(),
            model: preset.model.clone(),
            strategy: preset.strategy,
            preset,
            weights: weights.into(),
            seed: 100,
            device: Device::Cpu,
            force: false,
            resume: false,
            show_progress: false,
            demos: None,
            log: vec![],
            video: false,
        }
    }

    /// A complete result of `req` in `runs`, as a run leaves it.
    fn complete_result(req: &RunRequest, runs: &Path) -> PathBuf {
        let spec = TaskSpec::load(&req.task).unwrap();
        let task = req.preset.task(&spec);
        let mut result = RunResult::new(
            &spec.id,
            spec.domain,
            spec.metric,
            &req.model,
            None,
            req.strategy,
            &req.preset.name,
            req.seed,
            run_identity(req, &task).unwrap(),
        );
        result.finish(Status::Complete, 1.0);
        result.save(runs).unwrap()
    }

    /// The provenance records the device kind, the fp32 precision and deterministic
    /// mode the preset chose: the CPU computes in IEEE fp32 whatever `tf32` says, CUDA
    /// follows the settings (TF32 off and deterministic by default).
    #[test]
    fn the_provenance_records_the_numerics_of_the_device_and_settings() {
        let mut req = request(Preset::tiny(), "none");
        let numerics = |req: &RunRequest| {
            let n = crate::provenance::Provenance::now(req.device, numerics_of(req)).numerics;
            (n.device_kind, n.fp32_precision, n.deterministic)
        };
        let text = |k: &str, p: &str, d: bool| (k.to_string(), p.to_string(), d);
        assert_eq!(numerics(&req), text("cpu", "ieee", true));
        req.preset.recipe.tf32 = Some(true);
        assert_eq!(numerics(&req), text("cpu", "ieee", true), "the CPU has no TF32");
        req.device = Device::Cuda(0);
        assert_eq!(numerics(&req), text("cuda", "tf32", true));
        req.preset.recipe = Preset::tiny().recipe;
        assert_eq!(numerics(&req), text("cuda", "ieee", true));
        req.preset.recipe.deterministic = Some(false);
        assert_eq!(numerics(&req), text("cuda", "ieee", false));
        // Recorded in the result's JSON, under provenance.numerics.
        let json = serde_json::to_value(crate::provenance::Provenance::now(req.device, numerics_of(&req))).unwrap();
        assert_eq!(json["numerics"]["fp32_precision"], "ieee");
        assert_eq!(json["numerics"]["device_kind"], "cuda");
    }

    #[test]
    fn a_store_set_aside_by_a_killed_regeneration_comes_back_or_goes() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("metaworld-drawer-open");
        // No process has this pid: the generation that set the store aside is gone.
        let dead = set_aside_path(&dir, u32::MAX - 1);
        std::fs::create_dir_all(&dead).unwrap();
        std::fs::write(dead.join("meta.json"), "old").unwrap();
        restore_set_aside(&dir).unwrap();
        assert_eq!(std::fs::read_to_string(dir.join("meta.json")).unwrap(), "old", "no new store: the old one is back");
        assert!(!dead.exists());
        // A new store took its place: the old one goes.
        std::fs::create_dir_all(&dead).unwrap();
        restore_set_aside(&dir).unwrap();
        assert!(!dead.exists() && dir.join("meta.json").is_file());
        // A running generation's (this process's) is left alone.
        let live = set_aside_path(&dir, std::process::id());
        std::fs::create_dir_all(&live).unwrap();
        restore_set_aside(&dir).unwrap();
        assert!(live.exists());
    }

    #[test]
    fn a_complete_result_of_other_settings_is_refused_naming_them() {
        let tmp = tempfile::tempdir().unwrap();
        let req = request(Preset::tiny(), "none");
        let path = complete_result(&req, tmp.path());
        let task = req.preset.task(&TaskSpec::load(&req.task).unwrap());
        let same = earlier_run(&req, &run_identity(&req, &task).unwrap(), &path, tmp.path()).unwrap();
        assert!(matches!(same, Earlier::Complete(_)), "the same settings reuse the result");

        // The preset edited under the same name: the slot is the same, the numbers are not.
        let mut edited = Preset::tiny();
        edited.recipe.epochs = 7;
        edited.recipe.optim.policy_lr = 3e-4;
        let changed = request(edited, "none");
        let err = earlier_run(&changed, &run_identity(&changed, &task).unwrap(), &path, tmp.path()).err().unwrap();
        let err = err.to_string();
        assert!(err.contains("preset.epochs: 3 → 7") && err.contains("preset.policy_lr: 0.001 → 0.0003"), "{err}");
        assert!(err.contains("--force"), "{err}");
        // Forced, it is redone.
        let forced = RunRequest { force: true, ..changed };
        let redo = earlier_run(&forced, &run_identity(&forced, &task).unwrap(), &path, tmp.path()).unwrap();
        assert!(matches!(redo, Earlier::Nothing));
    }

    #[test]
    fn a_result_made_on_the_cpu_is_neither_reused_nor_resumed_by_a_gpu_run() {
        let tmp = tempfile::tempdir().unwrap();
        let cpu = request(Preset::tiny(), "none");
        let task = cpu.preset.task(&TaskSpec::load(&cpu.task).unwrap());
        let path = complete_result(&cpu, tmp.path());
        let identity = |req: &RunRequest| run_identity(req, &task).unwrap();
        assert_eq!(identity(&cpu)["device_kind"], "cpu");
        // Another GPU index is the same kind: which GPU does not change the numbers' kind.
        let gpu = RunRequest { device: Device::Cuda(1), ..request(Preset::tiny(), "none") };
        assert_eq!(identity(&gpu)["device_kind"], "cuda");
        let err = earlier_run(&gpu, &identity(&gpu), &path, tmp.path()).err().unwrap().to_string();
        assert!(err.contains("complete result") && err.contains("made on cpu, and this run is on cuda"), "{err}");
        assert!(err.contains("--device cpu to reuse it") && err.contains("--force"), "{err}");

        // An interrupted CPU run with a snapshot: --resume on the GPU is refused the same way.
        let mut result: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        result["status"] = "running".into();
        std::fs::write(&path, serde_json::to_vec(&result).unwrap()).unwrap();
        let resume = RunRequest { resume: true, ..gpu };
        let err = earlier_run(&resume, &identity(&resume), &path, tmp.path()).err().unwrap().to_string();
        assert!(err.contains("snapshot to resume") && err.contains("--device cpu to resume it"), "{err}");

        // A result from before the device was recorded was made on the CPU: a CPU run reuses it.
        result["status"] = "complete".into();
        result["config"].as_object_mut().unwrap().remove("device_kind");
        std::fs::write(&path, serde_json::to_vec(&result).unwrap()).unwrap();
        assert!(matches!(earlier_run(&cpu, &identity(&cpu), &path, tmp.path()).unwrap(), Earlier::Complete(_)));
        // The device a result's provenance names, where its config has no `device_kind`.
        result["config"]["provenance"] = serde_json::json!({"device": "Cuda(0)"});
        std::fs::write(&path, serde_json::to_vec(&result).unwrap()).unwrap();
        assert!(earlier_run(&cpu, &identity(&cpu), &path, tmp.path()).is_err(), "a GPU result is not a CPU run's");
        // The random actor uses no model: its result stands on any device.
        let random =
            RunRequest { model: RANDOM_ACTOR.into(), device: Device::Cuda(0), ..request(Preset::tiny(), "none") };
        assert!(identity(&random).get("device_kind").is_none());
    }
}
