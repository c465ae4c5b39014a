//! The local launcher: a pool of concurrent `coinbench sweep run-one` child
//! processes on this machine, the same command a Slurm array task runs. The pool is
//! as wide as the machine's cores (or GPUs, where runs need them) allow.

use std::path::Path;
use std::process::{Child, Command, Stdio};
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

struct Slot {
    child: Child,
    run: usize,
    gpus: Vec<String>,
    started: Instant,
}

/// Runs `runs` (of the submission in `submission_dir`) `width` at a time; each
/// child's output goes to `logs/<index>.log` of the submission.
/// Starts `coinbench sweep run-one` for `run`, its output in the submission's log of
/// the run, on `device` (`cpu`, or `cuda:0` of the given GPUs, which it alone sees).
fn start_run(exe: &Path, submission_dir: &Path, run: &Run, gpus: &[String], device: &str) -> Result<Child> {
    let log = submission_dir.join("logs").join(format!("{}.log", run.index));
    let out = std::fs::File::create(&log).with_context(|| format!("creating {}", log.display()))?;
    let mut command = Command::new(exe);
    command
        .args(["sweep", "run-one"])
        .arg(submission_dir)
        .args(["--index", &run.index.to_string(), "--device", device])
        .stdin(Stdio::null())
        .stdout(out.try_clone()?)
        .stderr(out);
    if !gpus.is_empty() {
        command.env("CUDA_VISIBLE_DEVICES", gpus.join(","));
    }
    command.spawn().with_context(|| format!("starting {}", exe.display()))
}

/// Each run gets `gpus_per_run` of the visible GPUs (0: none, and `device` is `cpu`).
pub fn run_pool(
    registry: &Registry,
    runs: &[&Run],
    width: usize,
    gpus_per_run: usize,
    device: &str,
    exe: &Path,
    submission_dir: &Path,
) -> Result<PoolSummary> {
    let mut free_gpus = if gpus_per_run > 0 { visible_gpus() } else { Vec::new() };
    let use_gpus = gpus_per_run > 0 && free_gpus.len() >= gpus_per_run;
    let mut queue: Vec<&Run> = runs.iter().rev().copied().collect();
    let mut slots: Vec<Slot> = Vec::new();
    let mut summary = PoolSummary::default();
    let total = runs.len();
    // No more slots than runs: the line then says how many really run side by side.
    let width = width.clamp(1, total.max(1));
    eprintln!("local launcher: {total} runs, {width} at a time");
    while !queue.is_empty() || !slots.is_empty() {
        while slots.len() < width.max(1) {
            let Some(run) = queue.pop() else { break };
            let gpus: Vec<String> = if use_gpus { free_gpus.drain(..gpus_per_run).collect() } else { Vec::new() };
            let child = start_run(exe, submission_dir, run, &gpus, device)?;
            eprintln!(
                "[{}/{total} done] started run {} ({}): {}",
                summary.complete + summary.failed.len(),
                run.index,
                run.id,
                run.describe()
            );
            slots.push(Slot { child, run: run.index, gpus, started: Instant::now() });
        }
        std::thread::sleep(Duration::from_millis(200));
        let mut i = 0;
        while i < slots.len() {
            let Some(status) = slots[i].child.try_wait()? else {
                i += 1;
                continue;
            };
            let slot = slots.swap_remove(i);
            free_gpus.extend(slot.gpus);
            let run = runs.iter().find(|r| r.index == slot.run).expect("a slot runs one of the runs");
            let done = summary.complete + summary.failed.len() + 1;
            match registry.completion(run) {
                Some((completion, _)) if status.success() => {
                    summary.complete += 1;
                    let score = completion.score.map_or("-".into(), |s| format!("{s:.1}"));
                    eprintln!(
                        "[{done}/{total} done] run {} complete: score {score} ({:.0} s)",
                        run.index,
                        slot.started.elapsed().as_secs_f64()
                    );
                }
                _ => {
                    summary.failed.push(run.index);
                    let log = submission_dir.join("logs").join(format!("{}.log", run.index));
                    eprintln!(
                        "[{done}/{total} done] run {} did not complete ({status}); log {}\n{}",
                        run.index,
                        log.display(),
                        crate::run_one::last_lines(&log, 4)
                    );
                }
            }
        }
    }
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
