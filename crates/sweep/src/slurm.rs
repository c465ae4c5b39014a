//! The Slurm launcher: an sbatch array script (one array task per run, resources
//! from the sweep file), submission with `sbatch`, and what `squeue` and `sacct`
//! say about a submission's tasks.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use anyhow::{bail, Result};

use crate::spec::Resources;

/// What the array script needs to know.
pub struct ScriptInput<'a> {
    pub job_name: &'a str,
    /// Array indices to run (places in the expansion of the frozen spec).
    pub indices: &'a [usize],
    pub resources: &'a Resources,
    /// This coinbench binary, by absolute path: array tasks run it on the nodes.
    pub exe: &'a Path,
    /// What each task runs: `exe` with these arguments, then the task's array index
    /// (`sweep run-one DIR --index`, `regress … --entry`).
    pub task_args: &'a [String],
    /// Where each task's output goes (`%A_%a.out`).
    pub log_dir: &'a Path,
    /// `COINBENCH_RESULTS` for the tasks, so they write where the submitter reads.
    pub results_dir: &'a Path,
    /// The tasks' `--device` (given before `task_args`): `cuda:0` of the GPUs `--gres`
    /// gives each task, or `cpu` (then no `--gres` line: a task on the CPU holds no GPU).
    pub device: &'a str,
}

/// Whether the array's tasks ask Slurm for GPUs (`gres`, or `gpus` > 0).
pub fn slurm_gets_gpus(resources: &Resources) -> bool {
    resources.gres.is_some() || resources.gpus > 0
}

/// The sbatch script of a submission.
pub fn array_script(input: &ScriptInput) -> String {
    let r = input.resources;
    let mut array = compress_ranges(input.indices);
    if let Some(n) = r.max_parallel {
        array.push_str(&format!("%{n}"));
    }
    let mut lines = vec![
        "#!/bin/bash".to_string(),
        format!("#SBATCH --job-name={}", input.job_name),
        format!("#SBATCH --array={array}"),
        format!("#SBATCH --cpus-per-task={}", r.cpus_per_task),
        format!("#SBATCH --mem={}", r.mem),
        format!("#SBATCH --time={}", r.time),
    ];
    match (&r.gres, r.gpus) {
        _ if input.device == "cpu" => {}
        (Some(gres), _) => lines.push(format!("#SBATCH --gres={gres}")),
        (None, 0) => {}
        (None, n) => lines.push(format!("#SBATCH --gres=gpu:{n}")),
    }
    if let Some(partition) = &r.partition {
        lines.push(format!("#SBATCH --partition={partition}"));
    }
    for option in &r.sbatch {
        lines.push(format!("#SBATCH {option}"));
    }
    lines.push(format!("#SBATCH --output={}/%A_%a.out", input.log_dir.display()));
    lines.push(String::new());
    lines.push("# One array task per index: the command gets its index as the last argument.".into());
    lines.push("# Slurm sets CUDA_VISIBLE_DEVICES to the task's --gres GPUs: the task's cuda:0 is the first.".into());
    lines.push("set -euo pipefail".into());
    lines.push(format!("export COINBENCH_RESULTS={}", shell_quote(&input.results_dir.display().to_string())));
    let mut command = vec![shell_quote(&input.exe.display().to_string()), "--device".into(), input.device.into()];
    command.extend(input.task_args.iter().map(|a| shell_quote(a)));
    lines.push(format!("exec {} \"$SLURM_ARRAY_TASK_ID\"", command.join(" ")));
    lines.push(String::new());
    lines.join("\n")
}

/// `0-3,7,9-10` for [0, 1, 2, 3, 7, 9, 10] (sorted, no repeats).
pub fn compress_ranges(indices: &[usize]) -> String {
    let mut sorted = indices.to_vec();
    sorted.sort_unstable();
    sorted.dedup();
    let mut parts = Vec::new();
    let mut i = 0;
    while i < sorted.len() {
        let start = sorted[i];
        let mut end = start;
        while i + 1 < sorted.len() && sorted[i + 1] == end + 1 {
            i += 1;
            end = sorted[i];
        }
        parts.push(if start == end { start.to_string() } else { format!("{start}-{end}") });
        i += 1;
    }
    parts.join(",")
}

fn shell_quote(text: &str) -> String {
    if text.chars().all(|c| c.is_ascii_alphanumeric() || "/._-+=:,".contains(c)) {
        text.to_string()
    } else {
        format!("'{}'", text.replace('\'', "'\\''"))
    }
}

/// Runs a Slurm client command; a missing one is named with what to do.
fn slurm_command(program: &str, args: &[&str]) -> Result<std::process::Output> {
    Command::new(program).args(args).output().map_err(|e| {
        anyhow::anyhow!(
            "cannot run `{program}` ({e}): the Slurm launcher needs the Slurm client commands on PATH \
             (on Debian: apt-get install slurm-wlm; for a single-node test cluster see crates/sweep/slurm/cluster.sh), \
             or use --launcher local"
        )
    })
}

/// Submits `script` with `sbatch --parsable`; returns the job id.
pub fn submit(script: &Path) -> Result<String> {
    let out = slurm_command("sbatch", &["--parsable", &script.display().to_string()])?;
    if !out.status.success() {
        bail!("sbatch {} failed: {}", script.display(), String::from_utf8_lossy(&out.stderr).trim());
    }
    // `--parsable` prints `JOBID` or `JOBID;CLUSTER`.
    let text = String::from_utf8_lossy(&out.stdout);
    let id = text.trim().split(';').next().unwrap_or_default().to_string();
    anyhow::ensure!(
        !id.is_empty() && id.chars().all(|c| c.is_ascii_digit()),
        "sbatch printed no job id: `{}`",
        text.trim()
    );
    Ok(id)
}

/// `squeue`'s view of some array jobs: (job id, array index) -> state, for tasks still queued or running.
pub fn queued_tasks(job_ids: &[String]) -> Result<BTreeMap<(String, usize), String>> {
    let mut tasks = BTreeMap::new();
    if job_ids.is_empty() {
        return Ok(tasks);
    }
    // One job at a time: squeue rejects the whole list when one id has left its memory.
    for job in job_ids {
        let out = slurm_command("squeue", &["-h", "-r", "-j", job, "-o", "%i|%T"])?;
        if !out.status.success() {
            let err = String::from_utf8_lossy(&out.stderr);
            if err.contains("Invalid job id") {
                continue;
            }
            bail!("squeue -j {job} failed: {}", err.trim());
        }
        tasks.extend(array_task_lines(&String::from_utf8_lossy(&out.stdout)));
    }
    Ok(tasks)
}

/// Blocks until every task of the array job `job` has left Slurm's queue, saying so
/// whenever the count of tasks still queued or running changes.
pub fn wait_for_array(job: &str) -> Result<()> {
    let mut last = None;
    loop {
        let left = queued_tasks(&[job.to_string()])?.len();
        if last != Some(left) {
            eprintln!("slurm job {job}: {left} array tasks queued or running");
            last = Some(left);
        }
        if left == 0 {
            return Ok(());
        }
        std::thread::sleep(std::time::Duration::from_secs(1));
    }
}

/// `sacct`'s final states of some array jobs' tasks, or why sacct cannot say
/// (a cluster without accounting storage answers so).
pub fn accounted_tasks(job_ids: &[String]) -> Result<BTreeMap<(String, usize), String>, String> {
    if job_ids.is_empty() {
        return Ok(BTreeMap::new());
    }
    let list = job_ids.join(",");
    let out =
        slurm_command("sacct", &["-n", "-P", "-X", "-j", &list, "-o", "JobID,State"]).map_err(|e| e.to_string())?;
    let stderr = String::from_utf8_lossy(&out.stderr).trim().to_string();
    if !out.status.success() || stderr.contains("disabled") {
        return Err(format!("sacct: {}", if stderr.is_empty() { "failed".into() } else { stderr }));
    }
    Ok(array_task_lines(&String::from_utf8_lossy(&out.stdout)))
}

/// `JOBID_INDEX|STATE` lines (squeue `-o %i|%T`, sacct `-P -o JobID,State`) as
/// (job id, array index) -> state; other lines (steps, collapsed ranges) are skipped.
fn array_task_lines(text: &str) -> BTreeMap<(String, usize), String> {
    text.lines()
        .filter_map(|line| {
            let (id, state) = line.trim().split_once('|')?;
            let (job, index) = id.split_once('_')?;
            Some(((job.to_string(), index.parse().ok()?), state.to_string()))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_compress() {
        assert_eq!(compress_ranges(&[0, 1, 2, 3, 7, 9, 10]), "0-3,7,9-10");
        assert_eq!(compress_ranges(&[5]), "5");
        assert_eq!(compress_ranges(&[3, 1, 2, 2]), "1-3");
    }

    #[test]
    fn array_task_lines_are_read() {
        let tasks = array_task_lines("12_0|RUNNING\n12_[1-3%2]|PENDING\n12_4.batch|CANCELLED\n13_7|COMPLETED\n");
        let expected: BTreeMap<(String, usize), String> =
            [(("12".into(), 0), "RUNNING".into()), (("13".into(), 7), "COMPLETED".into())].into_iter().collect();
        assert_eq!(tasks, expected);
    }

    #[test]
    fn a_gpu_task_asks_for_its_gres_and_trains_on_cuda0_and_a_cpu_task_holds_no_gpu() {
        let resources = Resources {
            gpus: 1,
            cpus_per_task: 8,
            mem: "64G".into(),
            time: "1:00:00".into(),
            partition: None,
            gres: None,
            max_parallel: None,
            sbatch: Vec::new(),
        };
        assert!(slurm_gets_gpus(&resources));
        let task_args = ["sweep".to_string(), "run-one".into(), "/s".into(), "--index".into()];
        let script = |device| {
            array_script(&ScriptInput {
                job_name: "j",
                indices: &[0, 1],
                resources: &resources,
                exe: Path::new("/bin/coinbench"),
                task_args: &task_args,
                log_dir: Path::new("/s/logs"),
                results_dir: Path::new("/r"),
                device,
            })
        };
        let gpu = script("cuda:0");
        assert!(gpu.contains("#SBATCH --gres=gpu:1\n"), "{gpu}");
        assert!(
            gpu.contains("exec /bin/coinbench --device cuda:0 sweep run-one /s --index \"$SLURM_ARRAY_TASK_ID\"\n"),
            "{gpu}"
        );
        let cpu = script("cpu");
        assert!(!cpu.contains("#SBATCH --gres") && cpu.contains("--device cpu sweep run-one"), "{cpu}");
        assert!(!slurm_gets_gpus(&Resources { gpus: 0, ..resources.clone() }));
    }

    #[test]
    fn quoting() {
        assert_eq!(shell_quote("/a/b-c.json"), "/a/b-c.json");
        assert_eq!(shell_quote("/a b/it's"), "'/a b/it'\\''s'");
    }
}
