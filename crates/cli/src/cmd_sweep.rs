//! `coinbench sweep SPEC | status SPEC | resume SPEC`: a grid of training runs,
//! locally or as a Slurm job array (crates/sweep). This file only wires the sweep
//! crate to the harness's presets, models and tasks.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use coinbench_core::paths::runs_dir;
use coinbench_run::preset::Preset;
use coinbench_sweep::{
    run_submission_index, Catalogue, LaunchOptions, LauncherKind, Registry, RunState, Sweep, SweepDevice,
};

/// The harness as the sweep sees it.
struct Harness;

impl Catalogue for Harness {
    fn preset(&self, name: &str, overrides: &[String]) -> Result<serde_json::Value> {
        Ok(serde_json::to_value(Preset::named(name)?.with_overrides(overrides)?)?)
    }

    fn check_model(&self, model: &str, weights: &str) -> Result<()> {
        if model != coinbench_report::schema::RANDOM_ACTOR {
            coinbench_models::ModelId::parse(model)?;
        }
        coinbench_models::Weights::parse(weights)?;
        Ok(())
    }

    fn check_task(&self, task: &str) -> Result<()> {
        coinbench_core::TaskSpec::load(task)?;
        Ok(())
    }

    fn all_tasks(&self) -> Result<Vec<String>> {
        Ok(coinbench_core::all_tasks()?.into_iter().map(|t| t.id).collect())
    }
}

fn registry() -> Registry {
    Registry::new(&coinbench_core::paths::results_dir(), &runs_dir())
}

#[derive(Clone, Copy, ValueEnum)]
pub(crate) enum Launcher {
    /// A pool of concurrent runs on this machine.
    Local,
    /// One sbatch array task per run.
    Slurm,
}

impl From<Launcher> for LauncherKind {
    fn from(l: Launcher) -> Self {
        match l {
            Launcher::Local => LauncherKind::Local,
            Launcher::Slurm => LauncherKind::Slurm,
        }
    }
}

#[derive(Args)]
struct LaunchArgs {
    /// Where the runs go (default: local; `resume`: the launcher last used).
    #[arg(long, value_enum)]
    launcher: Option<Launcher>,
    /// Print the runs (and the sbatch script) and start nothing.
    #[arg(long)]
    dry_run: bool,
    /// Runs at once with the local launcher (default: from the cores, or GPUs where runs need them).
    #[arg(long)]
    jobs: Option<usize>,
    /// Tries after a failure, instead of the sweep file's `retries`.
    #[arg(long)]
    retries: Option<u32>,
}

/// Settings changed for every run of the sweep; `status` and `resume` need the same ones.
#[derive(Args)]
struct SweepOverrides {
    /// A preset setting changed for every run: KEY=VALUE, as `train --set` reads it
    /// (repeatable). The sweep is then recorded as `<name>+<hash>`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
}

/// Runs a sweep file's grid (envs/sweeps/*.json): every run not yet complete.
#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct SweepArgs {
    #[command(subcommand)]
    command: Option<SweepCommand>,
    /// The sweep file.
    #[arg(value_name = "SPEC")]
    spec: Option<PathBuf>,
    #[command(flatten)]
    launch: LaunchArgs,
    #[command(flatten)]
    overrides: SweepOverrides,
}

#[derive(Subcommand)]
enum SweepCommand {
    /// Progress of each run, from the results and from squeue/sacct.
    Status {
        /// The sweep file.
        #[arg(value_name = "SPEC")]
        spec: PathBuf,
        /// Every run as JSON.
        #[arg(long)]
        json: bool,
        #[command(flatten)]
        overrides: SweepOverrides,
    },
    /// Launch again only the runs that are missing, interrupted or failed (launcher: the last one used).
    Resume {
        /// The sweep file.
        #[arg(value_name = "SPEC")]
        spec: PathBuf,
        #[command(flatten)]
        launch: LaunchArgs,
        #[command(flatten)]
        overrides: SweepOverrides,
    },
    /// One run of a submission: what each Slurm array task and local pool slot runs.
    #[command(hide = true)]
    RunOne {
        /// The submission file the launcher wrote (the runs, in array order).
        #[arg(value_name = "SUBMISSION")]
        submission: PathBuf,
        /// The run's place in the submission (the Slurm array index).
        #[arg(long)]
        index: usize,
    },
}

impl SweepArgs {
    /// `device` is the global `--device`: where the runs train ([`SweepDevice`]).
    pub fn run(self, device: &str) -> Result<()> {
        let exe = std::env::current_exe().context("locating the coinbench binary")?;
        match self.command {
            Some(SweepCommand::Status { spec, json, overrides }) => status(&spec, &overrides.set, json),
            Some(SweepCommand::Resume { spec, launch, overrides }) => {
                let sweep = Sweep::load(&spec, &overrides.set, &Harness, registry())?;
                let last = sweep.last_launcher().with_context(|| {
                    format!("{} was never launched; start it with `coinbench sweep {}`", spec.display(), spec.display())
                })?;
                let launcher = launch.launcher.map(LauncherKind::from).unwrap_or(last);
                sweep.launch(&options(&launch, launcher, exe, device)?)
            }
            Some(SweepCommand::RunOne { submission, index }) => {
                run_submission_index(&submission, index, &Harness, &registry(), &exe, device)
            }
            None => {
                let spec = self.spec.context("name a sweep file, e.g. `coinbench sweep envs/sweeps/main.json`")?;
                let launcher = self.launch.launcher.map_or(LauncherKind::Local, LauncherKind::from);
                Sweep::load(&spec, &self.overrides.set, &Harness, registry())?.launch(&options(
                    &self.launch,
                    launcher,
                    exe,
                    device,
                )?)
            }
        }
    }
}

fn options(args: &LaunchArgs, launcher: LauncherKind, exe: PathBuf, device: &str) -> Result<LaunchOptions> {
    Ok(LaunchOptions {
        launcher,
        dry_run: args.dry_run,
        jobs: args.jobs,
        retries: args.retries,
        exe,
        results_dir: std::path::absolute(coinbench_core::paths::results_dir())
            .unwrap_or_else(|_| coinbench_core::paths::results_dir()),
        device: SweepDevice::parse(device)?,
    })
}

fn status(spec: &std::path::Path, overrides: &[String], json: bool) -> Result<()> {
    let sweep = Sweep::load(spec, overrides, &Harness, registry())?;
    let status = sweep.status();
    if json {
        println!("{}", serde_json::to_string_pretty(&status)?);
        return Ok(());
    }
    let words = ["complete", "queued", "running", "interrupted", "failed", "failed (retries used up)", "not started"];
    let counts: Vec<String> =
        words.iter().map(|w| (w, status.count(w))).filter(|(_, n)| *n > 0).map(|(w, n)| format!("{n} {w}")).collect();
    println!("sweep {} ({} runs): {}", sweep.spec.name, status.runs.len(), counts.join(", "));
    if !status.slurm_jobs.is_empty() {
        println!("slurm jobs: {}", status.slurm_jobs.join(", "));
    }
    for note in &status.scheduler_notes {
        println!("note: {note}");
    }
    for run in status.runs.iter().filter(|r| r.state.word() != "complete") {
        let log = run.log.as_ref().map(|l| format!("  log {}", l.display())).unwrap_or_default();
        let state = match &run.state {
            RunState::Queued { slurm_state } | RunState::Interrupted { slurm_state: Some(slurm_state) } => {
                format!("{} ({})", run.state.word(), slurm_state.to_lowercase())
            }
            other => other.word().to_string(),
        };
        println!("{:>4} {} {state:<20} attempts {}  {}{log}", run.index, run.id, run.attempts, run.run);
    }
    Ok(())
}
