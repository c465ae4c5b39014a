//! The local launcher: a pool of concurrent `coinbench sweep run-one` child
//! processes on this machine, the same command a Slurm array task runs. The pool is
//! as wide as the machine's cores (or GPUs, where runs need them) allow.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};

use crate::registry::Registry;
use crate::spec::{Resources, Run};

/// The GPUs this process may use: `CUDA_VISIBLE_DEVICES` where set, else those `nvidia-smi -L` lists.
pub fn visible_gpus() -> Vec<String> {
    if let Ok(list) = std::env::var("CUDA_VISIBLE_DEVICES") {
        return list.split(',').map(str::trim).filter(|s| !s.is_empty()).map(str::to_string).collect();
    }
    match Command::new("nvidia-smi").arg("-L").output() {
        Ok(out) if out.status.success() => String::from_utf8_lossy(&out.stdout)
            .lines()
            .filter(|l| l.starts_with("GPU "))
            .enumerate()
            .map(|(i, _)| i.to_string())
            .collect(),
        _ => Vec::new(),
    }
}

/// How many runs fit at once: cores / cpus_per_task, and GPUs / gpus where runs need GPUs and there are some.
pub fn default_width(resources: &Resources, cores: usize, gpus: usize) -> usize {
    let by_cores = (cores / resources.cpus_per_task.max(1) as usize).max(1);
    if resources.gpus > 0 && gpus >= resources.gpus as usize {
        by_cores.min(gpus / resources.gpus as usize)
    } else {
        by_cores
    }
}

/// What a pool did.
#[derive(Debug, Default)]
pub struct PoolSummary {
    pub complete: usize,
    pub failed: Vec<usize>,
}

/// One child process of a pool: its command, a name for the progress lines, and the
/// file its stdout and stderr go to.
pub struct PoolTask {
    pub command: Command,
    pub label: String,
    pub log: PathBuf,
}

struct Slot {
    child: Child,
    task: usize,
    gpus: Vec<String>,
    started: Instant,
}

/// Starts a pool task, its output in its log, on the given GPUs when there are any.
fn start_task(task: &mut PoolTask, gpus: Option<&Vec<String>>) -> Result<Child> {
    if let Some(dir) = task.log.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let out = std::fs::File::create(&task.log).with_context(|| format!("creating {}", task.log.display()))?;
    task.command.stdin(Stdio::null()).stdout(out.try_clone()?).stderr(out);
    if let Some(gpus) = gpus {
        task.command.env("CUDA_VISIBLE_DEVICES", gpus.join(","));
    }
    task.command.spawn().with_context(|| format!("starting {}", task.command.get_program().to_string_lossy()))
}

/// Runs `tasks` `width` at a time (each on `gpus_per_task` of the visible GPUs where
/// there are enough, else on the CPU). `finished(i, status, seconds, done)` is told of
/// each task as it ends, `done` counting it; it returns the progress line to print.
pub fn run_tasks(
    mut tasks: Vec<PoolTask>,
    width: usize,
    gpus_per_task: usize,
    mut finished: impl FnMut(usize, ExitStatus, f64, usize) -> String,
) -> Result<()> {
    let mut free_gpus = if gpus_per_task > 0 { visible_gpus() } else { Vec::new() };
    let use_gpus = gpus_per_task > 0 && free_gpus.len() >= gpus_per_task;
    let total = tasks.len();
    let mut queue: Vec<usize> = (0..total).rev().collect();
    let mut slots: Vec<Slot> = Vec::new();
    let mut done = 0;
    while !queue.is_empty() || !slots.is_empty() {
        while slots.len() < width.max(1) {
            let Some(i) = queue.pop() else { break };
            let gpus: Vec<String> = if use_gpus { free_gpus.drain(..gpus_per_task).collect() } else { Vec::new() };
            let child = start_task(&mut tasks[i], use_gpus.then_some(&gpus))?;
            eprintln!("[{done}/{total} done] started {}", tasks[i].label);
            slots.push(Slot { child, task: i, gpus, started: Instant::now() });
        }
        std::thread::sleep(Duration::from_millis(200));
        let mut s = 0;
        while s < slots.len() {
            let Some(status) = slots[s].child.try_wait()? else {
                s += 1;
                continue;
            };
            let slot = slots.swap_remove(s);
            free_gpus.extend(slot.gpus);
            done += 1;
            eprintln!(
                "[{done}/{total} done] {}",
                finished(slot.task, status, slot.started.elapsed().as_secs_f64(), done)
            );
        }
    }
    Ok(())
}

/// Runs `runs` (of the submission in `submission_dir`) `width` at a time as
/// `coinbench sweep run-one` children on `device` (`cpu`, or `cuda:0` of the
/// `gpus_per_run` GPUs each alone sees); each child's output goes to
/// `logs/<index>.log` of the submission.
pub fn run_pool(
    registry: &Registry,
    runs: &[&Run],
    width: usize,
    gpus_per_run: usize,
    device: &str,
    exe: &Path,
    submission_dir: &Path,
) -> Result<PoolSummary> {
    let log_of = |run: &Run| submission_dir.join("logs").join(format!("{}.log", run.index));
    let tasks = runs
        .iter()
        .map(|run| {
            let mut command = Command::new(exe);
            command.args(["sweep", "run-one"]).arg(submission_dir).args([
                "--index",
                &run.index.to_string(),
                "--device",
                device,
            ]);
            PoolTask { command, label: format!("run {} ({}): {}", run.index, run.id, run.describe()), log: log_of(run) }
        })
        .collect();
    let mut summary = PoolSummary::default();
    // No more slots than runs: the line then says how many really run side by side.
    let width = width.clamp(1, runs.len().max(1));
    eprintln!("local launcher: {} runs, {width} at a time", runs.len());
    run_tasks(tasks, width, gpus_per_run, |i, status, seconds, _| {
        let run = runs[i];
        match registry.completion(run) {
            Some((completion, _)) if status.success() => {
                summary.complete += 1;
                let score = completion.score.map_or("-".into(), |s| format!("{s:.1}"));
                format!("run {} complete: score {score} ({seconds:.0} s)", run.index)
            }
            _ => {
                summary.failed.push(run.index);
                let log = log_of(run);
                format!(
                    "run {} did not complete ({status}); log {}\n{}",
                    run.index,
                    log.display(),
                    crate::run_one::last_lines(&log, 4)
                )
            }
        }
    })?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn resources(gpus: u32, cpus_per_task: u32) -> Resources {
        Resources {
            gpus,
            cpus_per_task,
            mem: "1G".into(),
            time: "1:00:00".into(),
            partition: None,
            gres: None,
            max_parallel: None,
            sbatch: Vec::new(),
        }
    }

    #[test]
    fn the_pool_is_as_wide_as_cores_or_gpus_allow() {
        assert_eq!(default_width(&resources(0, 1), 2, 0), 2);
        assert_eq!(default_width(&resources(0, 8), 2, 0), 1, "at least one run");
        assert_eq!(default_width(&resources(1, 8), 64, 4), 4, "one run per GPU");
        assert_eq!(default_width(&resources(2, 4), 64, 4), 2);
        assert_eq!(default_width(&resources(1, 8), 16, 4), 2, "cores still bound it");
        assert_eq!(default_width(&resources(1, 1), 2, 0), 2, "no GPUs: runs go on the CPUs");
    }
}
