//! Launching a sweep: which runs still need doing, a submission that freezes the
//! spec, and either the local pool or an sbatch array over exactly those runs.
//! Launching again (`resume`) is the same operation: finished runs, and runs still
//! in Slurm's queue, are left alone.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use crate::device::SweepDevice;
use crate::local::{default_width, run_pool, visible_gpus};
use crate::registry::{read_json, LauncherKind, Registry, Submission};
use crate::run_one::{run_one, RunOneOutcome};
use crate::slurm::{array_script, slurm_gets_gpus, submit, ScriptInput};
use crate::spec::{Catalogue, Run, SweepSpec};
use crate::status::{sweep_status, SweepStatus};

/// How to launch.
#[derive(Debug, Clone)]
pub struct LaunchOptions {
    pub launcher: LauncherKind,
    /// Print the runs (and the sbatch script) without writing or starting anything.
    pub dry_run: bool,
    /// Local pool width; default from the cores or GPUs.
    pub jobs: Option<usize>,
    /// Overrides the sweep file's `retries`.
    pub retries: Option<u32>,
    /// This coinbench binary: what runs are started with.
    pub exe: PathBuf,
    /// `COINBENCH_RESULTS` as the runs will see it.
    pub results_dir: PathBuf,
    /// The parent's `--device`: where the runs train ([`SweepDevice`]).
    pub device: SweepDevice,
}

/// A sweep file expanded against the harness's presets, models and tasks.
pub struct Sweep {
    pub spec: SweepSpec,
    pub runs: Vec<Run>,
    pub registry: Registry,
}

impl Sweep {
    /// The sweep file at `path`, with `--set KEY=VALUE` overrides for every run
    /// ([`SweepSpec::with_overrides`]), expanded into its runs.
    pub fn load(path: &Path, overrides: &[String], catalogue: &dyn Catalogue, registry: Registry) -> Result<Self> {
        let spec = SweepSpec::load(path)?.with_overrides(overrides)?;
        let runs = spec.expand(catalogue).with_context(|| format!("expanding {}", path.display()))?;
        Ok(Sweep { spec, runs, registry })
    }

    pub fn status(&self) -> SweepStatus {
        sweep_status(&self.registry, &self.spec, &self.runs)
    }

    /// The launcher of the sweep's latest submission (what `resume` uses by default).
    pub fn last_launcher(&self) -> Option<LauncherKind> {
        self.registry.submissions(&self.spec.name).last().map(|(_, s)| s.launcher)
    }

    /// Launches every run that is not complete, queued or running, and not out of retries.
    pub fn launch(mut self, options: &LaunchOptions) -> Result<()> {
        if let Some(retries) = options.retries {
            self.spec.retries = retries;
        }
        let status = self.status();
        for note in &status.scheduler_notes {
            eprintln!("note: {note}");
        }
        let pending: Vec<&Run> =
            status.runs.iter().filter(|s| s.state.wants_launch()).map(|s| &self.runs[s.index]).collect();
        let exhausted = status.count("failed (retries used up)");
        eprintln!(
            "sweep {}: {} runs; {} complete, {} queued or running, {} out of retries{}; {} to launch",
            self.spec.name,
            self.runs.len(),
            status.count("complete"),
            status.count("queued") + status.count("running"),
            exhausted,
            if exhausted > 0 { " (raise --retries to try them again)" } else { "" },
            pending.len()
        );
        if options.dry_run {
            for run in &pending {
                println!("{:>4} {} {}", run.index, run.id, run.describe());
            }
        }
        if pending.is_empty() {
            return Ok(());
        }
        let frozen = self.spec.with_env_expanded()?;
        match options.launcher {
            LauncherKind::Local => self.launch_local(&frozen, &pending, options),
            LauncherKind::Slurm => self.launch_slurm(&frozen, &pending, options),
        }
    }

    /// Runs `pending` on this machine, as many at a time as the resources allow.
    fn launch_local(&self, frozen: &SweepSpec, pending: &[&Run], options: &LaunchOptions) -> Result<()> {
        let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
        let gpus = visible_gpus().len();
        let asked = frozen.resources.gpus as usize;
        let gets_gpus = options.device.wants_gpus() && asked > 0 && gpus >= asked;
        let why_none = if asked == 0 {
            "the sweep's runs ask for 0 GPUs".to_string()
        } else {
            format!("each run asks for {asked} GPU(s) and this machine shows {gpus}")
        };
        let run_device = options.device.run_device(gets_gpus, &why_none)?;
        let width = options.jobs.unwrap_or_else(|| {
            let usable = if gets_gpus { gpus } else { 0 };
            default_width(&frozen.resources, cores, usable)
        });
        if asked > 0 && !gets_gpus && options.device.wants_gpus() {
            eprintln!("warning: {why_none}: the runs go on the CPU (--device cpu)");
        }
        if options.dry_run {
            println!("local launcher: {width} runs at a time ({cores} cores, {gpus} GPUs), on {run_device}");
            return Ok(());
        }
        let (dir, _) = self.registry.new_submission(frozen, LauncherKind::Local, pending)?;
        let gpus_per_run = if gets_gpus { asked } else { 0 };
        let summary = run_pool(&self.registry, pending, width, gpus_per_run, run_device, &options.exe, &dir)?;
        if !summary.failed.is_empty() {
            bail!(
                "{} of {} runs did not complete (indices {:?}); see `coinbench sweep status`",
                summary.failed.len(),
                pending.len(),
                summary.failed
            );
        }
        eprintln!("sweep {}: {} runs complete", self.spec.name, summary.complete);
        Ok(())
    }

    /// Submits `pending` as one Slurm job array.
    fn launch_slurm(&self, frozen: &SweepSpec, pending: &[&Run], options: &LaunchOptions) -> Result<()> {
        let indices: Vec<usize> = pending.iter().map(|r| r.index).collect();
        let next = self.registry.submissions(&self.spec.name).last().map_or(1, |(_, s)| s.number + 1);
        let planned_dir = self.registry.sweep_dir(&self.spec.name).join("submissions").join(format!("{next:03}"));
        let gets_gpus = options.device.wants_gpus() && slurm_gets_gpus(&frozen.resources);
        let device = options.device.run_device(gets_gpus, "the sweep's runs ask Slurm for no GPU")?;
        let script_for = |dir: &Path| {
            let task_args = ["sweep".to_string(), "run-one".into(), dir.display().to_string(), "--index".into()];
            array_script(&ScriptInput {
                job_name: &format!("coinbench-{}", self.spec.name),
                indices: &indices,
                resources: &frozen.resources,
                exe: &options.exe,
                task_args: &task_args,
                log_dir: &dir.join("logs"),
                results_dir: &options.results_dir,
                device,
            })
        };
        if options.dry_run {
            println!("{}", script_for(&absolute(&planned_dir)));
            return Ok(());
        }
        let (dir, mut submission) = self.registry.new_submission(frozen, LauncherKind::Slurm, pending)?;
        let script_path = dir.join("array.sbatch");
        std::fs::write(&script_path, script_for(&absolute(&dir)))?;
        let job = match submit(&script_path) {
            Ok(job) => job,
            Err(err) => {
                // Nothing was queued: leave no submission that status would wait on.
                let _ = std::fs::remove_dir_all(&dir);
                return Err(err);
            }
        };
        submission.slurm_job = Some(job.clone());
        self.registry.save_submission(&dir, &submission)?;
        println!(
            "submitted job {job}: {} array tasks ({}); follow with `coinbench sweep status`",
            indices.len(),
            dir.display()
        );
        Ok(())
    }
}

/// Performs run `index` of the submission in `dir` (what an array task or pool slot
/// runs), training on `device`, the `--device` its launcher gave it.
pub fn run_submission_index(
    dir: &Path,
    index: usize,
    catalogue: &dyn Catalogue,
    registry: &Registry,
    exe: &Path,
    device: &str,
) -> Result<()> {
    let spec = SweepSpec::load(&dir.join("spec.json"))?;
    let submission: Submission = read_json(&dir.join("submission.json"))?;
    let expected = submission
        .runs
        .get(&index)
        .with_context(|| format!("submission {} has no run at index {index}", dir.display()))?;
    let runs = spec.expand(catalogue)?;
    let run = runs
        .get(index)
        .with_context(|| format!("{} expands to {} runs, not {}", dir.display(), runs.len(), index + 1))?;
    if &run.id != expected {
        bail!(
            "run {index} of {} is now {} but was {expected} when submitted: its config changed since \
             (a preset file or the harness's presets?); launch the sweep again with `coinbench sweep resume`",
            dir.display(),
            run.id
        );
    }
    match run_one(registry, &spec, run, exe, device)? {
        RunOneOutcome::Failed { failures } => bail!("run {} failed {failures} times; retries used up", run.id),
        _ => Ok(()),
    }
}

fn absolute(path: &Path) -> PathBuf {
    std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf())
}
