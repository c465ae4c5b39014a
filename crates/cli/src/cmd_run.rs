//! `coinbench eval | train | evaluate | demos`: the harness's main job from the command line.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use coinbench_core::progress;
use coinbench_core::stats::{mean, sample_std};
use coinbench_core::Weights;
use coinbench_core::{Metric, TaskSpec};
use coinbench_demos::store::{inspect, inspect_json, DemoStore};
use coinbench_models::named;
use coinbench_report::schema::RunResult;
use coinbench_run::job::{default_device, demos_dir, evaluate_checkpoint, generate_demos, run_seed, RunRequest};
use coinbench_run::metrics::Mirror;
use coinbench_run::preset::Preset;
use coinbench_train::evaluate::EvalOutcome;
use coinbench_train::recording::Recorder;
use coinbench_train::trainer::Strategy;

/// What a training run is: shared by `eval` and `train`.
#[derive(Args, Clone)]
pub struct RunArgs {
    /// Task id (see `coinbench tasks`).
    #[arg(value_name = "TASK")]
    pub task: String,
    /// Preset: paper (the full protocol), smoke (minutes on a CPU), tiny (tests), a file
    /// envs/presets/NAME.json, or a path to a preset file.
    #[arg(long, default_value = "smoke")]
    pub preset: String,
    /// A preset setting changed for this run: KEY=VALUE (VALUE read as JSON, else as a
    /// string; dotted keys reach into tables), repeatable: `--set epochs=20 --set
    /// render.shadows=false`. The run's preset is then named `<preset>+<hash>`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Print the preset as the run applies it (overrides and per-task settings) and exit.
    #[arg(long)]
    pub print_config: bool,
    /// Train on this demo store (e.g. an imported one with fewer episodes than the preset
    /// asks for) instead of the preset's.
    #[arg(long, value_name = "DIR")]
    pub demos: Option<PathBuf>,
    /// Model id, e.g. vit-b16, vit-b16+coin, resnet50, or `random` for uniform random
    /// actions (default: the preset's).
    #[arg(long)]
    pub model: Option<String>,
    /// frozen, finetune or peft (default: the preset's).
    #[arg(long)]
    pub strategy: Option<Strategy>,
    /// A registry name (vc1-vit-b16, …: `coinbench weights list`; fetched on first use),
    /// clip:PATH, mvp:PATH, vc1:PATH, r3m:PATH, vip:PATH, PATH.safetensors, or none. Without
    /// --model, a name for another backbone picks its model (r3m-resnet50: resnet50).
    #[arg(long, default_value = "none")]
    pub weights: String,
    /// Rerun seeds whose result is already complete.
    #[arg(long)]
    pub force: bool,
    /// Continue an interrupted run from its last evaluation (the weights and the
    /// optimiser's state then, the evaluations so far, the same data order and schedule).
    #[arg(long)]
    pub resume: bool,
    /// Mirror the per-epoch metrics (seed<S>.metrics.jsonl) to TensorBoard event files
    /// and/or an offline W&B run beside the result: `--log tensorboard,wandb`.
    #[arg(long, value_delimiter = ',', value_name = "tensorboard,wandb")]
    pub log: Vec<Mirror>,
    /// Keep the best evaluation's first episode beside the result, as the frames the policy
    /// saw (`seed<S>.best.apng`, replaced when a later evaluation becomes the best).
    #[arg(long)]
    pub video: bool,
}

impl RunArgs {
    fn preset(&self) -> Result<Preset> {
        Preset::named(&self.preset)?.with_overrides(&self.set)
    }

    /// The note a score is printed with when the encoder was random-init (not for the
    /// random-actor baseline, which has no encoder).
    fn random_init_note(&self, results: &[RunResult]) -> Option<String> {
        let first = results.first()?;
        let random = Weights::parse(&self.weights).is_ok_and(|w| w == Weights::Random);
        (random && first.model != coinbench_report::schema::RANDOM_ACTOR)
            .then(|| named::random_init_note(&self.task, &first.model))
    }

    /// With `--print-config`: prints the preset as it runs the task; true when it did.
    /// A mistyped `--model` is refused here, before anything is printed or run.
    fn printed_config(&self) -> Result<bool> {
        if let Some(model) = self.model.as_deref().filter(|&m| m != coinbench_report::schema::RANDOM_ACTOR) {
            coinbench_models::ModelId::parse(model)?;
        }
        if self.print_config {
            let preset = self.preset()?.for_task(&TaskSpec::load(&self.task)?)?;
            println!("{}", serde_json::to_string_pretty(&preset)?);
        }
        Ok(self.print_config)
    }

    fn request(&self, seed: u64) -> Result<RunRequest> {
        let preset = self.preset()?;
        let weights = Weights::parse(&self.weights)?;
        Ok(RunRequest {
            task: self.task.clone(),
            model: self.model.clone().unwrap_or_else(|| named::model_following(&preset.model, &weights)),
            strategy: self.strategy.unwrap_or(preset.strategy),
            preset,
            weights: self.weights.clone(),
            seed,
            device: default_device(),
            force: self.force,
            resume: self.resume,
            show_progress: progress::show_bars(),
            demos: self.demos.clone(),
            log: self.log.clone(),
            video: self.video,
        })
    }
}

/// The whole job: demos if missing, train and evaluate each seed, then the scores.
#[derive(Args)]
pub struct EvalArgs {
    #[command(flatten)]
    run: RunArgs,
    /// Comma-separated seeds, one run each (default: the preset's, 100,200,300).
    #[arg(long, value_delimiter = ',')]
    seeds: Option<Vec<u64>>,
    /// Print one JSON object (the preset as applied; per seed its best score and epoch and
    /// every evaluation; the mean and std) instead of the lines, which go to stderr.
    #[arg(long)]
    json: bool,
}

impl EvalArgs {
    pub fn run(self) -> Result<()> {
        let started = std::time::Instant::now();
        if self.run.printed_config()? {
            return Ok(());
        }
        let preset = self.run.preset()?;
        let spec = TaskSpec::load(&self.run.task)?;
        let seeds = self.seeds.clone().unwrap_or_else(|| preset.seeds.clone());
        let mut results = Vec::new();
        for &seed in &seeds {
            let req = self.run.request(seed)?;
            let result = run_seed(&req)?;
            let best = result.best.context("the run finished without an evaluation")?;
            let line = format!(
                "{} {} {} seed {seed}: best {} {:.1} at epoch {}",
                spec.id,
                req.model,
                req.strategy,
                spec.metric.name(),
                best.score,
                best.epoch
            );
            self.say(line);
            results.push(result);
        }
        // The tables' own statistics: mean and sample std over seeds.
        let scores: Vec<f64> = results.iter().filter_map(|r| r.best).map(|b| b.score).collect();
        let mean = mean(&scores).unwrap_or(f64::NAN);
        let std = sample_std(&scores).unwrap_or(0.0);
        let seconds = started.elapsed().as_secs_f64();
        if self.json {
            let preset = preset.for_task(&spec)?;
            println!("{}", serde_json::to_string_pretty(&eval_json(&spec, &preset, &results, mean, std, seconds))?);
            return Ok(());
        }
        println!(
            "{} [{} preset]: {} {mean:.1} ± {std:.1} over seeds {:?} ({seconds:.0} s){}",
            spec.id,
            preset.name,
            spec.metric.name(),
            seeds,
            self.run.random_init_note(&results).map(|n| format!("\n  {n}")).unwrap_or_default()
        );
        Ok(())
    }

    /// A line of the human-readable answer: on stdout, or with `--json` on stderr (unless `--quiet`).
    fn say(&self, line: String) {
        if !self.json {
            println!("{line}");
        } else if progress::show_bars() {
            eprintln!("{line}");
        }
    }
}

/// `eval --json`: the job's answer as one object.
fn eval_json(
    spec: &TaskSpec,
    preset: &Preset,
    results: &[RunResult],
    mean: f64,
    std: f64,
    seconds: f64,
) -> serde_json::Value {
    let seeds: Vec<serde_json::Value> = results
        .iter()
        .map(|r| {
            serde_json::json!({
                "seed": r.seed,
                "best_score": r.best.map(|b| b.score),
                "best_epoch": r.best.map(|b| b.epoch),
                "evaluations": r.evaluations,
            })
        })
        .collect();
    let first = results.first();
    serde_json::json!({
        "task": spec.id,
        "metric": spec.metric.name(),
        "model": first.map(|r| r.model.clone()),
        "strategy": first.map(|r| r.strategy),
        "preset": preset,
        "seeds": seeds,
        "mean": mean,
        "std": std,
        "seconds": seconds,
    })
}

/// Train one seed (BC, evaluated on CortexBench's schedule: after 6, 11, …, 96 and 100 of 100 epochs).
/// Prints the run's result as JSON (what `results/runs/…/seed<S>.json` holds).
#[derive(Args)]
pub struct TrainArgs {
    #[command(flatten)]
    run: RunArgs,
    /// The run's seed: the policy's initialisation, the data order and the evaluation episodes.
    #[arg(long, default_value_t = 100)]
    seed: u64,
}

impl TrainArgs {
    pub fn run(self) -> Result<()> {
        if self.run.printed_config()? {
            return Ok(());
        }
        let result = run_seed(&self.run.request(self.seed)?)?;
        println!("{}", serde_json::to_string_pretty(&result)?);
        // stdout is the result's JSON: the note goes beside it.
        if let Some(note) = self.run.random_init_note(std::slice::from_ref(&result)).filter(|_| progress::show_bars()) {
            eprintln!("{note}");
        }
        Ok(())
    }
}

/// Evaluate a saved checkpoint (a directory under results/checkpoints/).
#[derive(Args)]
pub struct EvaluateArgs {
    /// The checkpoint directory (results/checkpoints/<preset>/<task>/<row>/seed<S>).
    #[arg(value_name = "CHECKPOINT")]
    checkpoint: PathBuf,
    /// Evaluation episodes (default: the run's).
    #[arg(long)]
    episodes: Option<usize>,
    /// Evaluate on another task (its action and proprio sizes must fit the checkpoint)
    /// (default: the checkpoint's task).
    #[arg(long)]
    task: Option<String>,
    /// Seed of the evaluation episodes (default: the run's; episode k uses seed + k).
    #[arg(long)]
    seed: Option<u64>,
    /// Write every evaluated episode into DIR (made if missing) as an animated PNG of the
    /// frames the policy saw, one per step (the 224×224 centre crop the encoder gets),
    /// named by episode, seed and score: `episode03_seed103_success.apng`.
    #[arg(long, value_name = "DIR")]
    video: Option<PathBuf>,
    /// Print one JSON object (checkpoint, task, metric, score and every episode's seed,
    /// score, return, success and steps) instead of the summary line.
    #[arg(long)]
    json: bool,
}

impl EvaluateArgs {
    pub fn run(self) -> Result<()> {
        if let Some(dir) = &self.video {
            make_video_dir(dir)?;
        }
        let mut written = Vec::new();
        let mut recorder = self.video.as_ref().map(|dir| {
            // Every episode of the evaluation (`--episodes` says how many).
            Recorder::new(usize::MAX, |episode| {
                let path = dir.join(episode.file_name());
                episode.write_apng(&path)?;
                written.push((path, episode.num_frames(), episode.width, episode.height));
                Ok(())
            })
        });
        let (config, outcome) = evaluate_checkpoint(
            &self.checkpoint,
            self.task.as_deref(),
            self.episodes,
            self.seed,
            default_device(),
            progress::show_bars(),
            recorder.as_mut(),
        )?;
        drop(recorder);
        written.sort();
        if self.json {
            let videos: Vec<&PathBuf> = written.iter().map(|(path, ..)| path).collect();
            let task = self.task.clone().unwrap_or_else(|| config.task.id.clone());
            let json = evaluate_json(&self.checkpoint, &task, config.task.metric, &outcome, config.best_score, &videos);
            println!("{}", serde_json::to_string_pretty(&json)?);
            return Ok(());
        }
        for (path, frames, width, height) in &written {
            println!("{}: {frames} frames of {width}×{height}", path.display());
        }
        let recorded = config.best_score.map(|s| format!("{s:.1}")).unwrap_or_else(|| "-".into());
        println!(
            "{}: {} {:.1} over {} episodes (recorded at training: {recorded})",
            self.checkpoint.display(),
            config.task.metric.name(),
            outcome.score,
            outcome.episode_scores.len()
        );
        Ok(())
    }
}

/// `evaluate --json`: the evaluation and each of its episodes. `success` is null where the
/// task is scored by return.
fn evaluate_json(
    checkpoint: &std::path::Path,
    task: &str,
    metric: Metric,
    outcome: &EvalOutcome,
    recorded_score: Option<f64>,
    videos: &[&PathBuf],
) -> serde_json::Value {
    let episodes: Vec<serde_json::Value> = (0..outcome.episode_scores.len())
        .map(|k| {
            let score = outcome.episode_scores[k];
            serde_json::json!({
                "seed": outcome.episode_seeds[k],
                "score": score,
                "return": outcome.episode_returns[k],
                "success": (metric == Metric::Success).then_some(score > 0.0),
                "steps": outcome.episode_steps[k],
            })
        })
        .collect();
    serde_json::json!({
        "checkpoint": checkpoint,
        "task": task,
        "metric": metric.name(),
        "score": outcome.score,
        "recorded_score": recorded_score,
        "episodes": episodes,
        "env_steps": outcome.env_steps,
        "wall_s": outcome.wall_s,
        "videos": videos,
    })
}

/// `--video DIR`: made if missing, before anything runs; a path that is not a directory
/// is refused.
fn make_video_dir(dir: &std::path::Path) -> Result<()> {
    anyhow::ensure!(
        !dir.exists() || dir.is_dir(),
        "--video {}: that is a file, not a directory; name a directory to write the episodes into (it is made \
         if missing), e.g. --video {}",
        dir.display(),
        dir.parent().unwrap_or(std::path::Path::new("")).join("videos").display()
    );
    std::fs::create_dir_all(dir).with_context(|| format!("creating --video directory {}", dir.display()))
}

/// The demo store a `demos` command works on: the task's, under a preset.
#[derive(Args)]
pub struct StoreArgs {
    /// Task id (see `coinbench tasks`).
    #[arg(value_name = "TASK")]
    task: String,
    /// The preset whose store it is (its demo count, horizon and render settings).
    #[arg(long, default_value = "smoke")]
    preset: String,
}

#[derive(Subcommand)]
pub enum DemosCommand {
    /// Make demos with the task's expert (only successful episodes are kept).
    Generate {
        #[command(flatten)]
        store: StoreArgs,
        /// Replace an existing store (kept until the new one is complete).
        #[arg(long)]
        force: bool,
    },
    /// Import a CortexBench pickle (a list of path dicts).
    Import {
        #[command(flatten)]
        store: StoreArgs,
        /// The CortexBench pickle file (a list of path dicts with images, actions and proprio).
        #[arg(value_name = "PICKLE")]
        pickle: PathBuf,
    },
    /// Import a public demo set: CortexBench's (one zip per suite), every task of it.
    Fetch(crate::cmd_demo_sets::FetchArgs),
    /// Show what a store holds; --verify checks every checksum.
    Inspect {
        /// Task id (its store under the preset), or a store directory.
        #[arg(value_name = "TASK")]
        task: String,
        /// The preset whose store is shown.
        #[arg(long, default_value = "smoke")]
        preset: String,
        /// Re-hash every file and fail if a checksum does not match.
        #[arg(long)]
        verify: bool,
        /// Print one JSON object (the store's header and every episode's seed, steps,
        /// return and success) instead of the summary.
        #[arg(long)]
        json: bool,
    },
}

impl DemosCommand {
    pub fn run(self) -> Result<()> {
        match self {
            DemosCommand::Generate { store, force } => {
                let preset = Preset::named(&store.preset)?;
                let spec = TaskSpec::load(&store.task)?;
                let store = generate_demos(&preset, &spec, force, progress::show_bars())?;
                println!("{}", inspect(&store));
            }
            DemosCommand::Import { store, pickle } => {
                let preset = Preset::named(&store.preset)?;
                let spec = TaskSpec::load(&store.task)?;
                let preset = preset.for_task(&spec)?;
                anyhow::ensure!(
                    preset.demo_set.is_generated(),
                    "the preset `{}` trains on {}'s set, which is imported whole: `coinbench demos fetch {} --from \
                     PATH`",
                    preset.name,
                    preset.demo_set.display_name(),
                    preset.demo_set
                );
                let dir = demos_dir(&preset, &spec.id);
                let store = coinbench_demos::import::import_demos(&dir, &preset.task(&spec), &preset.render, &pickle)?;
                println!("{}", inspect(&store));
            }
            DemosCommand::Fetch(args) => args.run()?,
            DemosCommand::Inspect { task, preset, verify, json } => {
                let preset = Preset::named(&preset)?;
                let dir =
                    if std::path::Path::new(&task).is_dir() { PathBuf::from(&task) } else { demos_dir(&preset, &task) };
                let store = DemoStore::open(&dir)?;
                if verify {
                    store.verify()?;
                }
                if json {
                    println!("{}", serde_json::to_string_pretty(&inspect_json(&store))?);
                } else {
                    println!("{}", inspect(&store));
                }
            }
        }
        Ok(())
    }
}

/// Prints the protocol table of a task (or of all 12): each fact the harness uses, CortexBench's
/// value, the source it was read from, and whether it matches, differs on purpose, or is unsettled.
#[derive(Args)]
pub struct ProtocolArgs {
    /// Task id (see `coinbench tasks`); all tasks when omitted.
    #[arg(value_name = "TASK")]
    task: Option<String>,
    /// Preset whose values are shown (its own changes are marked as the preset's).
    #[arg(long, default_value = "paper")]
    preset: String,
    /// One JSON object per task instead of Markdown.
    #[arg(long)]
    json: bool,
}

impl ProtocolArgs {
    pub fn run(self) -> Result<()> {
        use coinbench_run::protocol_table::{CortexBench, ProtocolTable};
        let preset = Preset::named(&self.preset)?;
        let reference = CortexBench::load()?;
        let specs = match &self.task {
            Some(task) => vec![TaskSpec::load(task)?],
            None => coinbench_core::all_tasks()?,
        };
        for spec in &specs {
            let table = ProtocolTable::new(spec, &preset.for_task(spec)?, &reference);
            if self.json {
                println!("{}", serde_json::to_string(&table)?);
            } else {
                println!("{}", table.to_markdown());
            }
        }
        if !self.json {
            println!("Sources:");
            for (tag, source) in &reference.sources {
                println!("- {tag}: {source}");
            }
        }
        Ok(())
    }
}
