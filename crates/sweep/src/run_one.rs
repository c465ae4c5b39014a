//! One run of a sweep, as a Slurm array task or a local pool slot performs it:
//! take the run's lock, skip it if it is complete, otherwise try it (up to the
//! sweep's retries) as a `coinbench train` child process whose output goes to the
//! attempt's log. Only a complete result file of this run's config marks it done.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Instant;

use anyhow::{Context, Result};
use coinbench_core::utc_timestamp;
use coinbench_report::schema::RunResult;

use crate::registry::{Attempt, Completion, Outcome, Registry};
use crate::spec::{Run, SweepSpec};

/// What `run-one` did.
#[derive(Debug)]
pub enum RunOneOutcome {
    AlreadyComplete,
    /// Another process holds the run's lock (an earlier submission's task still on it).
    Busy,
    Complete(Completion),
    /// Every attempt the retries allow has failed.
    Failed {
        failures: u32,
    },
}

/// The name of this machine, for attempt records.
pub fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|_| "unknown".into())
}

/// Performs `run` with the binary `exe` (this coinbench), training on `device` (the
/// `--device` its launcher gave this `run-one`: `cpu`, or `cuda:0` of its GPUs).
pub fn run_one(registry: &Registry, spec: &SweepSpec, run: &Run, exe: &Path, device: &str) -> Result<RunOneOutcome> {
    let Some(_lock) = registry.try_lock(run)? else {
        eprintln!("run {} ({}): another process is on it; leaving it", run.id, run.describe());
        return Ok(RunOneOutcome::Busy);
    };
    if registry.completion(run).is_some() {
        eprintln!("run {} ({}): already complete", run.id, run.describe());
        return Ok(RunOneOutcome::AlreadyComplete);
    }
    let previous = registry.attempts(&run.id);
    let allowed = spec.retries + 1;
    let mut failures = previous.iter().filter(|a| a.outcome == Some(Outcome::Failed)).count() as u32;
    let mut number = previous.last().map_or(0, |a| a.number);
    let slurm_task = match (std::env::var("SLURM_ARRAY_JOB_ID"), std::env::var("SLURM_ARRAY_TASK_ID")) {
        (Ok(job), Ok(task)) => Some(format!("{job}_{task}")),
        _ => None,
    };
    let train_args = run.config.train_args(device);
    while failures < allowed {
        number += 1;
        let mut attempt = Attempt {
            number,
            started: utc_timestamp(),
            host: host_name(),
            pid: std::process::id(),
            slurm_task: slurm_task.clone(),
            finished: None,
            outcome: None,
            exit_code: None,
            wall_s: 0.0,
            command: train_args.clone(),
        };
        registry.save_attempt(&run.id, &attempt)?;
        let log = registry.attempt_path(&run.id, number, "log");
        let stdout = registry.attempt_path(&run.id, number, "stdout");
        eprintln!("run {} ({}): attempt {number} of at most {allowed}, log {}", run.id, run.describe(), log.display());
        let started = Instant::now();
        let status = Command::new(exe)
            .args(&train_args)
            // The run's threads follow its CPUs under both launchers: libtorch's
            // reductions depend on the thread count, so this keeps runs comparable.
            .env("OMP_NUM_THREADS", spec.resources.cpus_per_task.to_string())
            .stdin(Stdio::null())
            .stdout(std::fs::File::create(&stdout)?)
            .stderr(std::fs::File::create(&log)?)
            .status()
            .with_context(|| format!("starting {}", exe.display()))?;
        attempt.wall_s = started.elapsed().as_secs_f64();
        attempt.exit_code = status.code();
        attempt.finished = Some(utc_timestamp());
        let completed = if status.success() {
            reported_result(&stdout)
                .and_then(|result| registry.mark_complete(run, &result.path_in(&registry.runs_root), number))
        } else {
            Err(anyhow::anyhow!("coinbench train exited with {status}"))
        };
        match completed {
            Ok(completion) => {
                attempt.outcome = Some(Outcome::Complete);
                registry.save_attempt(&run.id, &attempt)?;
                let score = completion.score.map_or("-".into(), |s| format!("{s:.1}"));
                eprintln!("run {}: complete, score {score} ({:.0} s)", run.id, attempt.wall_s);
                return Ok(RunOneOutcome::Complete(completion));
            }
            Err(err) => {
                attempt.outcome = Some(Outcome::Failed);
                registry.save_attempt(&run.id, &attempt)?;
                failures += 1;
                eprintln!("run {}: attempt {number} failed: {err:#}\n{}", run.id, last_lines(&log, 5));
            }
        }
    }
    Ok(RunOneOutcome::Failed { failures })
}

/// The result `coinbench train` printed (its stdout is the result as JSON).
fn reported_result(stdout: &Path) -> Result<RunResult> {
    let text = std::fs::read_to_string(stdout)?;
    // Anything a library printed before the JSON is skipped.
    let start =
        if text.starts_with('{') { 0 } else { text.find("\n{").map(|i| i + 1).context("no result JSON on stdout")? };
    let mut stream = serde_json::Deserializer::from_str(&text[start..]).into_iter::<RunResult>();
    stream.next().context("no result JSON on stdout")?.context("the result JSON on stdout is not a run result")
}

/// The last `n` lines of a log, indented, for error messages.
pub fn last_lines(path: &Path, n: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].iter().map(|l| format!("    {l}")).collect::<Vec<_>>().join("\n")
}
