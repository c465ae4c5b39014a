//! Where each run of a sweep stands, from the run registry (completions, attempt
//! records, locks) and, for Slurm submissions, from `squeue` and `sacct`.

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::Serialize;

use crate::registry::{LauncherKind, Outcome, Registry};
use crate::slurm;
use crate::spec::{Run, SweepSpec};

#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "state")]
pub enum RunState {
    Complete {
        score: Option<f64>,
    },
    /// In Slurm's queue: pending, running, completing, … (squeue's word).
    Queued {
        slurm_state: String,
    },
    /// An attempt holds the run's lock.
    Running,
    /// The last attempt failed; `exhausted` when the retries are used up.
    Failed {
        failures: u32,
        exhausted: bool,
    },
    /// The last attempt started and never finished (cancelled, timed out, killed).
    Interrupted {
        slurm_state: Option<String>,
    },
    NotStarted,
}

impl RunState {
    pub fn word(&self) -> &'static str {
        match self {
            RunState::Complete { .. } => "complete",
            RunState::Queued { .. } => "queued",
            RunState::Running => "running",
            RunState::Failed { exhausted: true, .. } => "failed (retries used up)",
            RunState::Failed { .. } => "failed",
            RunState::Interrupted { .. } => "interrupted",
            RunState::NotStarted => "not started",
        }
    }

    /// Whether a launch or resume should (re)start the run.
    pub fn wants_launch(&self) -> bool {
        matches!(self, RunState::Interrupted { .. } | RunState::NotStarted | RunState::Failed { exhausted: false, .. })
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct RunStatus {
    pub index: usize,
    pub id: String,
    pub run: String,
    #[serde(flatten)]
    pub state: RunState,
    pub attempts: usize,
    /// The latest attempt's log.
    pub log: Option<PathBuf>,
}

/// The sweep's runs with their states, and what the scheduler could not tell.
#[derive(Debug, Clone, Serialize)]
pub struct SweepStatus {
    pub runs: Vec<RunStatus>,
    pub slurm_jobs: Vec<String>,
    /// Why sacct or squeue said nothing (e.g. accounting storage disabled).
    pub scheduler_notes: Vec<String>,
}

impl SweepStatus {
    pub fn count(&self, word: &str) -> usize {
        self.runs.iter().filter(|r| r.state.word() == word).count()
    }
}

/// The state of every run in `runs` (the expansion of `spec`).
pub fn sweep_status(registry: &Registry, spec: &SweepSpec, runs: &[Run]) -> SweepStatus {
    let submissions = registry.submissions(&spec.name);
    // (job, array index) -> run id, over every Slurm submission of this sweep.
    let mut slurm_runs: BTreeMap<(String, usize), String> = BTreeMap::new();
    for (_, sub) in &submissions {
        if let (LauncherKind::Slurm, Some(job)) = (sub.launcher, &sub.slurm_job) {
            for (index, id) in &sub.runs {
                slurm_runs.insert((job.clone(), *index), id.clone());
            }
        }
    }
    let jobs: Vec<String> = submissions.iter().filter_map(|(_, s)| s.slurm_job.clone()).collect();
    let mut notes = Vec::new();
    let by_id = |tasks: BTreeMap<(String, usize), String>| -> BTreeMap<String, String> {
        tasks.into_iter().filter_map(|(key, state)| slurm_runs.get(&key).map(|id| (id.clone(), state))).collect()
    };
    let queued = match slurm::queued_tasks(&jobs) {
        Ok(tasks) => by_id(tasks),
        Err(e) => {
            notes.push(format!("{e:#}"));
            BTreeMap::new()
        }
    };
    let accounted = match slurm::accounted_tasks(&jobs) {
        Ok(tasks) => by_id(tasks),
        Err(e) => {
            notes.push(e);
            BTreeMap::new()
        }
    };
    let allowed = spec.retries + 1;
    let statuses = runs
        .iter()
        .map(|run| {
            let attempts = registry.attempts(&run.id);
            let failures = attempts.iter().filter(|a| a.outcome == Some(Outcome::Failed)).count() as u32;
            let state = if let Some((completion, _)) = registry.completion(run) {
                RunState::Complete { score: completion.score }
            } else if let Some(state) = queued.get(&run.id) {
                RunState::Queued { slurm_state: state.clone() }
            } else if registry.is_locked(&run.id) {
                RunState::Running
            } else {
                match attempts.last() {
                    None => RunState::NotStarted,
                    Some(a) if a.outcome.is_none() => {
                        RunState::Interrupted { slurm_state: accounted.get(&run.id).cloned() }
                    }
                    Some(a) if a.outcome == Some(Outcome::Failed) => {
                        RunState::Failed { failures, exhausted: failures >= allowed }
                    }
                    // Complete once, but its result file is gone or was replaced.
                    Some(_) => RunState::NotStarted,
                }
            };
            RunStatus {
                index: run.index,
                id: run.id.clone(),
                run: run.describe(),
                state,
                attempts: attempts.len(),
                log: attempts.last().map(|a| registry.attempt_path(&run.id, a.number, "log")),
            }
        })
        .collect();
    SweepStatus { runs: statuses, slurm_jobs: jobs, scheduler_notes: notes }
}
