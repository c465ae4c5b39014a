//! The sweep's state on disk, beside the results it produces. Every file has one
//! writer: a run's directory is written only by the process holding its lock, a
//! submission's only by the command that made it, and each file is replaced
//! atomically, so a process killed at any point leaves nothing that reads as done.
//!
//! ```text
//! results/sweeps/
//!     runs/<run-id>/                  one per run config (shared by every sweep that has the run)
//!         run.json                    the GridRun the id hashes
//!         lock                        held (flock) while an attempt runs
//!         attempts/<n>.json           written when attempt n starts, rewritten when it ends
//!         attempts/<n>.log            the trainer's stderr; attempts/<n>.stdout its result JSON
//!         complete.json               written last, after the result file is complete
//!                                     (a run without one may adopt the result in its slot)
//!     <sweep-name>/submissions/<k>/   one per launch
//!         spec.json                   the sweep file as launched (variables expanded)
//!         submission.json             launcher, array index -> run id, Slurm job id
//!         array.sbatch, logs/         the Slurm script and the array tasks' own output
//! ```

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use coinbench_core::{utc_timestamp, write_atomic};
use coinbench_report::schema::{parse_run, RunResult};
use serde::{de::DeserializeOwned, Deserialize, Serialize};

use crate::spec::{GridRun, Run, SweepSpec};

/// How an attempt ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Complete,
    /// The trainer exited non-zero, or exited 0 without a complete result.
    Failed,
}

/// One try at a run. A record with no `outcome` belongs to an attempt that is
/// running or was killed (cancelled, timed out, the node died).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Attempt {
    pub number: u32,
    pub started: String,
    pub host: String,
    pub pid: u32,
    /// `JOBID_TASK` when the attempt ran as a Slurm array task.
    #[serde(default)]
    pub slurm_task: Option<String>,
    #[serde(default)]
    pub finished: Option<String>,
    #[serde(default)]
    pub outcome: Option<Outcome>,
    #[serde(default)]
    pub exit_code: Option<i32>,
    #[serde(default)]
    pub wall_s: f64,
    /// The `coinbench train` arguments of the attempt (its `--device` among them).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub command: Vec<String>,
}

/// Written once a run's result file is complete.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Completion {
    pub result: PathBuf,
    pub attempt: u32,
    pub finished: String,
    pub score: Option<f64>,
}

/// Which launcher made a submission.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LauncherKind {
    Local,
    Slurm,
}

/// One launch of (part of) a sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Submission {
    pub number: u32,
    pub launcher: LauncherKind,
    pub submitted: String,
    /// Array index (the run's place in the expansion of `spec.json`) -> run id.
    pub runs: BTreeMap<usize, String>,
    #[serde(default)]
    pub slurm_job: Option<String>,
}

/// `results/sweeps/` and the result files' root (`results/runs/`).
#[derive(Debug, Clone)]
pub struct Registry {
    pub root: PathBuf,
    pub runs_root: PathBuf,
}

impl Registry {
    pub fn new(results_dir: &Path, runs_root: &Path) -> Self {
        Registry { root: results_dir.join("sweeps"), runs_root: runs_root.to_path_buf() }
    }

    pub fn run_dir(&self, id: &str) -> PathBuf {
        self.root.join("runs").join(id)
    }

    pub fn sweep_dir(&self, name: &str) -> PathBuf {
        self.root.join(name)
    }

    /// Takes the run's lock without waiting; `None` when another process holds it.
    pub fn try_lock(&self, run: &Run) -> Result<Option<File>> {
        let dir = self.run_dir(&run.id);
        std::fs::create_dir_all(dir.join("attempts")).with_context(|| format!("creating {}", dir.display()))?;
        let path = dir.join("run.json");
        if !path.exists() {
            write_json(&path, &run.config)?;
        }
        let lock = File::create(dir.join("lock")).with_context(|| format!("creating {}/lock", dir.display()))?;
        match lock.try_lock() {
            Ok(()) => Ok(Some(lock)),
            Err(std::fs::TryLockError::WouldBlock) => Ok(None),
            Err(std::fs::TryLockError::Error(e)) => Err(e).with_context(|| format!("locking {}/lock", dir.display())),
        }
    }

    /// Whether an attempt holds the run's lock right now (on this machine, or on any
    /// node where the filesystem passes locks on).
    pub fn is_locked(&self, id: &str) -> bool {
        match File::open(self.run_dir(id).join("lock")) {
            Ok(file) => matches!(file.try_lock(), Err(std::fs::TryLockError::WouldBlock)),
            Err(_) => false,
        }
    }

    /// The run's attempts, oldest first.
    pub fn attempts(&self, id: &str) -> Vec<Attempt> {
        let dir = self.run_dir(id).join("attempts");
        let mut attempts: Vec<Attempt> = std::fs::read_dir(&dir)
            .into_iter()
            .flatten()
            .flatten()
            .filter(|e| e.path().extension().is_some_and(|x| x == "json"))
            .filter_map(|e| read_json(&e.path()).ok())
            .collect();
        attempts.sort_by_key(|a| a.number);
        attempts
    }

    pub fn attempt_path(&self, id: &str, number: u32, ext: &str) -> PathBuf {
        self.run_dir(id).join("attempts").join(format!("{number:03}.{ext}"))
    }

    pub fn save_attempt(&self, id: &str, attempt: &Attempt) -> Result<()> {
        write_json(&self.attempt_path(id, attempt.number, "json"), attempt)
    }

    /// The run's completion, if its result file is still there, complete, and of this
    /// config; or, with no record of it, the result [`Registry::adopted`] finds in its slot.
    pub fn completion(&self, run: &Run) -> Option<(Completion, RunResult)> {
        let Ok(completion) = read_json::<Completion>(&self.run_dir(&run.id).join("complete.json")) else {
            return self.adopted(run);
        };
        let result = parse_run(&std::fs::read(&completion.result).ok()?).ok()?;
        result_matches(&result, &run.config).then_some((completion, result))
    }

    /// A complete result in the run's slot that this sweep never recorded (the run files
    /// of a sweep copied from another machine or checkout, or `coinbench train` run by
    /// hand), counted as the run's when nothing in it can differ from what the run would
    /// make: random initialisation (a weights path can name another file by now), the
    /// run's preset settings exactly, and the preset's demos (not a `--demos` store).
    pub fn adopted(&self, run: &Run) -> Option<(Completion, RunResult)> {
        let path = self.runs_root.join(run.config.result_slot());
        let result = parse_run(&std::fs::read(&path).ok()?).ok()?;
        let recorded = |key: &str| result.config.get(key).cloned().unwrap_or_default();
        // result_matches holds the recorded weights to the run's `none`.
        let same = result_matches(&result, &run.config)
            && run.config.weights == "none"
            && recorded("preset") == run.config.preset_settings
            && recorded("demos_named").is_null();
        let completion =
            Completion { result: path, attempt: 0, finished: result.finished.clone()?, score: result.score() };
        same.then_some((completion, result))
    }

    /// Records the run as complete; `result` must be a complete result file of it.
    pub fn mark_complete(&self, run: &Run, result_path: &Path, attempt: u32) -> Result<Completion> {
        let result =
            parse_run(&std::fs::read(result_path)?).map_err(|p| anyhow::anyhow!("{} {p}", result_path.display()))?;
        anyhow::ensure!(
            result_matches(&result, &run.config),
            "{} does not hold run {} ({})",
            result_path.display(),
            run.id,
            run.describe()
        );
        let completion =
            Completion { result: result_path.to_path_buf(), attempt, finished: utc_timestamp(), score: result.score() };
        write_json(&self.run_dir(&run.id).join("complete.json"), &completion)?;
        Ok(completion)
    }

    /// The sweep's submissions, oldest first.
    pub fn submissions(&self, sweep: &str) -> Vec<(PathBuf, Submission)> {
        let dir = self.sweep_dir(sweep).join("submissions");
        let mut subs: Vec<(PathBuf, Submission)> = std::fs::read_dir(&dir)
            .into_iter()
            .flatten()
            .flatten()
            .filter_map(|e| {
                let sub = read_json(&e.path().join("submission.json")).ok()?;
                Some((e.path(), sub))
            })
            .collect();
        subs.sort_by_key(|(_, s): &(PathBuf, Submission)| s.number);
        subs
    }

    /// Makes the next submission's directory with the frozen spec and the run map.
    pub fn new_submission(
        &self,
        spec: &SweepSpec,
        launcher: LauncherKind,
        runs: &[&Run],
    ) -> Result<(PathBuf, Submission)> {
        let number = self.submissions(&spec.name).last().map_or(1, |(_, s)| s.number + 1);
        let dir = self.sweep_dir(&spec.name).join("submissions").join(format!("{number:03}"));
        std::fs::create_dir_all(dir.parent().context("a submission dir has a parent")?)?;
        // create_dir, not create_dir_all: of two launches at once, one gets the number.
        std::fs::create_dir(&dir)
            .with_context(|| format!("creating {} (is another launch of this sweep running?)", dir.display()))?;
        std::fs::create_dir(dir.join("logs"))?;
        write_json(&dir.join("spec.json"), spec)?;
        let submission = Submission {
            number,
            launcher,
            submitted: utc_timestamp(),
            runs: runs.iter().map(|r| (r.index, r.id.clone())).collect(),
            slurm_job: None,
        };
        write_json(&dir.join("submission.json"), &submission)?;
        Ok((dir, submission))
    }

    pub fn save_submission(&self, dir: &Path, submission: &Submission) -> Result<()> {
        write_json(&dir.join("submission.json"), submission)
    }
}

/// A result file holds a run when the fields the sweep sets are the run's.
fn result_matches(result: &RunResult, config: &GridRun) -> bool {
    let recorded = |key: &str| result.config.get(key).and_then(|v| v.as_str()).map(str::to_string);
    result.task == config.task
        && result.model == config.model
        && result.strategy == config.strategy
        && result.seed == config.seed
        && result.preset == config.preset
        && recorded("weights").as_deref() == Some(config.weights.as_str())
}

pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let mut bytes = serde_json::to_vec_pretty(value)?;
    bytes.push(b'\n');
    write_atomic(path, &bytes).with_context(|| format!("writing {}", path.display()))
}

pub fn read_json<T: DeserializeOwned>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{} is not valid", path.display()))
}
