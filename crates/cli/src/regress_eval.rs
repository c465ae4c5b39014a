//! The evaluations of a nightly: each baseline entry is evaluated by a child
//! `coinbench regress --entry I` (a slot of the sweeps' local process pool, or a task of
//! a Slurm array through the sweeps' submitter), which writes what it found to
//! `<evaluations>/entry-I.json`; the parent gathers those files into one report.
//! Every evaluation runs libtorch on one thread, whichever launcher ran it, so that a
//! checkpoint scores the same under both (and the pool runs checkpoints side by side).

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{Context, Result};
use coinbench_core::{progress, utc_timestamp, write_atomic, Metric};
use coinbench_report::history::{CheckpointEvaluation, EvalProvenance};
use coinbench_report::regress::{device_kind, Baseline, BaselineEntry};
use coinbench_run::job::{default_device, evaluate_checkpoint};
use coinbench_run::provenance::Provenance;
use coinbench_sim::renderer::RendererInfo;
use coinbench_sweep::local::{run_tasks, PoolTask};
use coinbench_sweep::slurm::{array_script, submit, wait_for_array, ScriptInput};
use coinbench_sweep::spec::Resources;
use coinbench_train::trainer::device_name;

/// What an evaluation of a checkpoint over seeds gave: task, metric, episodes per seed,
/// per-episode scores (seed-major) and the checkpoint's demo set.
pub struct Scored {
    pub task: String,
    pub metric: Metric,
    pub episodes: u32,
    pub scores: Vec<f64>,
    pub demo_set: String,
}

/// Per-episode scores of `checkpoint` over `seeds` × `episodes`, on one libtorch thread.
pub fn evaluate(checkpoint: &Path, seeds: &[u64], episodes: Option<u32>) -> Result<Scored> {
    tch::set_num_threads(1);
    let mut scores = Vec::new();
    let mut info = None;
    for &seed in seeds {
        let (config, outcome) = evaluate_checkpoint(
            checkpoint,
            None,
            episodes.map(|e| e as usize),
            Some(seed),
            default_device(),
            progress::show_bars(),
            None,
        )?;
        info = Some((config.task.id.clone(), config.task.metric, outcome.episode_scores.len() as u32, config));
        scores.extend(outcome.episode_scores);
    }
    let (task, metric, episodes, config) = info.context("no seeds given")?;
    Ok(Scored { task, metric, episodes, scores, demo_set: config.demo_frames_sha256 })
}

/// The device evaluations run on here, as recorded (`Cpu`, `Cuda(0)`).
pub fn this_device() -> String {
    format!("{:?}", default_device())
}

/// Where this process's numbers come from, with the renderer it draws through.
fn eval_provenance() -> EvalProvenance {
    // The defaults an evaluation runs with (no preset sets TF32 or determinism for it).
    let p =
        Provenance::now(default_device(), coinbench_train::numerics::Numerics::chosen(default_device(), None, None));
    EvalProvenance {
        harness_commit: p.git_commit,
        git_dirty: p.git_dirty,
        libraries: p.libraries,
        device: p.device,
        renderer: RendererInfo::current().ok().map(|r| r.describe()),
        host: p.host,
    }
}

/// Whether `entry` may be compared on this device: an error naming the fixes where the
/// kinds differ and that is not allowed, else notes for the report.
fn device_check(entry: &BaselineEntry, allow_change: bool) -> Result<Vec<String>, String> {
    let now = this_device();
    let Some(recorded) = &entry.device else {
        return Ok(vec![format!(
            "{}: the baseline does not record its device (recorded before coinbench kept it); \
             `coinbench regress --update` records it",
            entry.checkpoint.display()
        )]);
    };
    if device_kind(recorded) == device_kind(&now) {
        return Ok(Vec::new());
    }
    let said = format!(
        "{}: evaluated on {now} but its baseline was recorded on {recorded}; scores on another kind of device \
         differ in their numerics",
        entry.checkpoint.display()
    );
    if allow_change {
        Ok(vec![format!("{said} (compared anyway: --allow-device-change)")])
    } else {
        Err(format!(
            "{said}: run the nightly where the baseline was recorded (CUDA_VISIBLE_DEVICES= for the CPU), \
             record a baseline on this device with `coinbench regress --update`, or compare anyway with \
             --allow-device-change"
        ))
    }
}

/// Evaluates entry `index` of the baseline as the nightly does (what a pool slot or array task runs).
pub fn evaluate_entry(baseline: &Baseline, index: usize, allow_device_change: bool) -> CheckpointEvaluation {
    let Some(entry) = baseline.entries.get(index) else {
        return CheckpointEvaluation {
            error: Some(format!("the baseline has {} entries, not {}", baseline.entries.len(), index + 1)),
            ..CheckpointEvaluation::default()
        };
    };
    let notes = match device_check(entry, allow_device_change) {
        Ok(notes) => notes,
        Err(refused) => return CheckpointEvaluation { error: Some(refused), ..CheckpointEvaluation::default() },
    };
    let mut evaluation = match evaluate(&entry.checkpoint, &entry.seeds, Some(entry.episodes)) {
        Ok(scored) => CheckpointEvaluation {
            episode_scores: Some(scored.scores),
            demo_set: Some(scored.demo_set),
            ..CheckpointEvaluation::default()
        },
        Err(e) => CheckpointEvaluation { error: Some(format!("{e:#}")), ..CheckpointEvaluation::default() },
    };
    evaluation.notes = notes;
    evaluation.provenance = Some(eval_provenance());
    evaluation
}

/// The file a child writes entry `index`'s evaluation to.
pub fn entry_file(dir: &Path, index: usize) -> PathBuf {
    dir.join(format!("entry-{index}.json"))
}

pub fn save_evaluation(dir: &Path, index: usize, evaluation: &CheckpointEvaluation) -> Result<()> {
    let path = entry_file(dir, index);
    let mut bytes = serde_json::to_vec_pretty(evaluation)?;
    bytes.push(b'\n');
    write_atomic(&path, &bytes).with_context(|| format!("writing {}", path.display()))
}

/// How the entries are spread.
pub enum Launch {
    /// The sweeps' process pool, this many at a time.
    Local { jobs: usize },
    /// One Slurm array task per entry; extra `#SBATCH` options.
    Slurm { sbatch: Vec<String> },
}

/// A fresh directory for tonight's evaluations beside the baseline:
/// `<baseline>.evaluations/<UTC time>-<pid>/` (with `logs/`).
fn evaluations_dir(baseline: &Path) -> Result<PathBuf> {
    let stamp: String = utc_timestamp().chars().filter(|c| c.is_ascii_alphanumeric()).collect();
    let dir = baseline.with_extension("evaluations").join(format!("{stamp}-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("logs")).with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}

/// Evaluates every entry of the baseline at `baseline_path` in child processes; one
/// evaluation per entry, in order (an entry whose child left nothing is an error naming its log).
pub fn evaluate_all(
    baseline_path: &Path,
    baseline: &Baseline,
    launch: &Launch,
    allow_device_change: bool,
) -> Result<Vec<CheckpointEvaluation>> {
    let baseline_path = std::path::absolute(baseline_path)?;
    let dir = evaluations_dir(&baseline_path)?;
    let exe = std::env::current_exe().context("locating the coinbench binary")?;
    let mut task_args = vec!["regress".to_string(), "--baseline".into(), baseline_path.display().to_string()];
    task_args.extend(["--evaluations".to_string(), dir.display().to_string()]);
    if allow_device_change {
        task_args.push("--allow-device-change".into());
    }
    task_args.push("--entry".into());
    let n = baseline.entries.len();
    match launch {
        Launch::Local { jobs } => {
            let tasks = (0..n)
                .map(|i| {
                    let mut command = Command::new(&exe);
                    // The parent's device, not each child's `auto` (cuda:0 wherever one is visible).
                    command.args(["--device", &device_name(default_device())]).args(&task_args).arg(i.to_string());
                    let label = format!("checkpoint {i}: {}", baseline.entries[i].checkpoint.display());
                    PoolTask { command, label, log: dir.join("logs").join(format!("{i}.log")) }
                })
                .collect();
            eprintln!("local launcher: {n} checkpoints, {} at a time", (*jobs).clamp(1, n.max(1)));
            run_tasks(tasks, *jobs, 0, |i, status, seconds, _| {
                format!("checkpoint {i} evaluated ({status}, {seconds:.0} s)")
            })?;
        }
        Launch::Slurm { sbatch } => {
            let resources = Resources {
                gpus: 0,
                cpus_per_task: 1,
                mem: "4G".into(),
                time: "02:00:00".into(),
                partition: None,
                gres: None,
                max_parallel: None,
                sbatch: sbatch.clone(),
            };
            let indices: Vec<usize> = (0..n).collect();
            let script = array_script(&ScriptInput {
                job_name: "coinbench-regress",
                indices: &indices,
                resources: &resources,
                exe: &exe,
                task_args: &task_args,
                log_dir: &dir.join("logs"),
                results_dir: &std::path::absolute(coinbench_core::paths::results_dir())?,
                // The tasks ask Slurm for no GPU, so they evaluate on the CPU.
                device: "cpu",
            });
            let script_path = dir.join("array.sbatch");
            write_atomic(&script_path, script.as_bytes())?;
            let job = submit(&script_path)?;
            eprintln!("submitted job {job}: {n} array tasks, one per checkpoint ({})", dir.display());
            wait_for_array(&job)?;
        }
    }
    Ok((0..n).map(|i| gathered(&dir, i)).collect())
}

/// The evaluation a child wrote for entry `i`, or an error saying where to look.
fn gathered(dir: &Path, i: usize) -> CheckpointEvaluation {
    let path = entry_file(dir, i);
    let read = std::fs::read(&path)
        .map_err(|e| e.to_string())
        .and_then(|bytes| serde_json::from_slice(&bytes).map_err(|e| e.to_string()));
    read.unwrap_or_else(|e| CheckpointEvaluation {
        error: Some(format!(
            "its evaluation left no readable {} ({e}); see the logs in {}",
            path.display(),
            dir.join("logs").display()
        )),
        ..CheckpointEvaluation::default()
    })
}
