//! `coinbench regress`: the nightly regression of checkpoint scores.
//!
//! The baseline lists checkpoints with their seeds, episodes and per-episode scores.
//! Each is evaluated again on the same seeds (in child processes: the sweeps' local
//! pool, or a Slurm array, see `regress_eval`); the comparison (a confidence interval
//! on the difference of success rates, a noise band for returns) lives in
//! `coinbench_report::regress`, the history, blame, trend plots and JUnit XML beside it.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;
use coinbench_report::history::{
    append_night, history_path, load_history, CheckpointEvaluation, HistoryTable, NightRecord,
};
use coinbench_report::junit::write_junit;
use coinbench_report::nightly_report::write_report;
use coinbench_report::regress::{Baseline, BaselineEntry, Report, Thresholds};
use coinbench_run::provenance::git_state;

use crate::cmd_sweep::Launcher;
use crate::regress_eval::{evaluate, evaluate_all, evaluate_entry, save_evaluation, this_device, Launch};

/// The exit code of a detected regression (or a checkpoint that could not be evaluated):
/// apart from an error (1) and a bad command line (2, clap's), so a nightly job can tell them apart.
pub const REGRESSION_EXIT_CODE: i32 = 3;

#[derive(Args)]
pub struct RegressArgs {
    /// The baseline file (coinbench.baseline/1) [default: $COINBENCH_RESULTS/baselines/nightly.json].
    #[arg(long)]
    baseline: Option<PathBuf>,
    /// Record the current scores as the new baseline instead of comparing.
    #[arg(long)]
    update: bool,
    /// Add a checkpoint to the baseline (with --seeds and --episodes), evaluated now; may be repeated.
    #[arg(long, value_name = "CHECKPOINT")]
    add: Vec<PathBuf>,
    /// Comma-separated seeds the added checkpoint is evaluated on (episode k of seed s uses s + k).
    #[arg(long, value_delimiter = ',', default_value = "100")]
    seeds: Vec<u64>,
    /// Episodes per seed of the added checkpoint (default: its run's evaluation episodes).
    #[arg(long)]
    episodes: Option<u32>,
    /// Where the JSON report goes (default: beside the baseline, `<name>.report.json`).
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
    /// Also write the morning's report into DIR: report.md (tonight's verdicts, what changed
    /// for each regression, the trend plots trend-<n>.png) and report.json.
    #[arg(long, value_name = "DIR")]
    report: Option<PathBuf>,
    /// Also write the verdicts as JUnit XML (one test case per checkpoint, a regression as a failure).
    #[arg(long, value_name = "FILE")]
    junit: Option<PathBuf>,
    /// Print the history of the nightly (one row per night) and exit.
    #[arg(long)]
    history: bool,
    /// Where the checkpoints are evaluated: the local process pool, or one Slurm array task each.
    #[arg(long, value_enum, default_value = "local")]
    launcher: Launcher,
    /// Checkpoints evaluated at once by the local launcher (default: the cores).
    #[arg(long)]
    jobs: Option<usize>,
    /// Extra sbatch option for the Slurm launcher's array, e.g. `--partition=gpu`; may be repeated.
    #[arg(long, value_name = "OPTION", allow_hyphen_values = true)]
    sbatch: Vec<String>,
    /// Compare evaluations made on another kind of device (CPU or CUDA) than the baseline's,
    /// with a warning, instead of refusing those checkpoints.
    #[arg(long)]
    allow_device_change: bool,
    /// One-sided confidence of a flagged regression.
    #[arg(long, default_value_t = 0.95)]
    confidence: f64,
    /// (What a pool slot or array task runs.) Evaluate this baseline entry alone into --evaluations.
    #[arg(long, hide = true, requires = "evaluations")]
    entry: Option<usize>,
    /// (With --entry.) The directory the entry's evaluation is written into, for the parent to gather.
    #[arg(long, hide = true, value_name = "DIR")]
    evaluations: Option<PathBuf>,
}

impl RegressArgs {
    fn baseline_path(&self) -> PathBuf {
        self.baseline.clone().unwrap_or_else(|| coinbench_core::paths::results_dir().join("baselines/nightly.json"))
    }

    pub fn run(self) -> Result<()> {
        let baseline_path = self.baseline_path();
        if let (Some(index), Some(dir)) = (self.entry, &self.evaluations) {
            let baseline = Baseline::load(&baseline_path)?;
            // `--update` is how a baseline moves to another device, so it compares on any.
            let evaluation = evaluate_entry(&baseline, index, self.allow_device_change || self.update);
            return save_evaluation(dir, index, &evaluation);
        }
        if !self.add.is_empty() {
            return self.add_checkpoints(&baseline_path);
        }
        if self.history {
            let (nights, warnings) = load_history(&history_path(&baseline_path))?;
            warnings.iter().for_each(|w| eprintln!("warning: {w}"));
            print!("{}", HistoryTable(&nights));
            return Ok(());
        }
        let baseline = Baseline::load(&baseline_path)?;
        let launch = match self.launcher {
            Launcher::Local => Launch::Local {
                jobs: self.jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
            },
            Launcher::Slurm => Launch::Slurm { sbatch: self.sbatch.clone() },
        };
        let evaluations = evaluate_all(&baseline_path, &baseline, &launch, self.allow_device_change || self.update)?;
        for note in evaluations.iter().flat_map(|e| &e.notes) {
            eprintln!("warning: {note}");
        }
        if self.update {
            return update(&baseline_path, &baseline, &evaluations);
        }
        let thresholds = Thresholds { confidence: self.confidence, ..Thresholds::default() };
        let current: Vec<Result<Vec<f64>, String>> = evaluations.iter().map(CheckpointEvaluation::scores).collect();
        let report = Report::build(&baseline_path, &baseline, &current, thresholds)?;
        print!("{report}");
        self.record(&baseline_path, &report, &evaluations)?;
        if report.failed() {
            std::process::exit(REGRESSION_EXIT_CODE);
        }
        Ok(())
    }

    /// `--add`: evaluates each checkpoint now and puts it in the baseline (replacing an entry of the same path).
    fn add_checkpoints(&self, baseline_path: &Path) -> Result<()> {
        let mut baseline =
            if baseline_path.exists() { Baseline::load(baseline_path)? } else { Baseline::new(Vec::new()) };
        for checkpoint in &self.add {
            let scored = evaluate(checkpoint, &self.seeds, self.episodes)?;
            let mut entry = BaselineEntry::new(
                checkpoint.clone(),
                &scored.task,
                scored.metric,
                self.seeds.clone(),
                scored.episodes,
                scored.scores,
            )?;
            entry.device = Some(this_device());
            println!(
                "added {} ({}): {:.1} over {} episodes",
                checkpoint.display(),
                scored.task,
                entry.score,
                entry.total_episodes()
            );
            baseline.entries.retain(|e| e.checkpoint != *checkpoint);
            baseline.entries.push(entry);
            baseline.save(baseline_path)?;
        }
        Ok(())
    }

    /// Writes what tonight gave: the JSON report, the history's new night, and the JUnit
    /// XML and Markdown report where asked for.
    fn record(&self, baseline_path: &Path, report: &Report, evaluations: &[CheckpointEvaluation]) -> Result<()> {
        let out = self.json.clone().unwrap_or_else(|| baseline_path.with_extension("report.json"));
        report.save_json(&out)?;
        println!("report written to {}", out.display());
        let launcher = match self.launcher {
            Launcher::Local => "local",
            Launcher::Slurm => "slurm",
        };
        let night = NightRecord::new(report, evaluations, git_state().0, launcher);
        let history = history_path(baseline_path);
        let (mut nights, warnings) = load_history(&history)?;
        warnings.iter().for_each(|w| eprintln!("warning: {w}"));
        append_night(&history, &night)?;
        nights.push(night);
        println!("night {} recorded in {}", nights.len(), history.display());
        if let Some(file) = &self.junit {
            write_junit(report, file)?;
            println!("JUnit XML written to {}", file.display());
        }
        if let Some(dir) = &self.report {
            let md = write_report(dir, report, &nights)
                .with_context(|| format!("writing the report in {}", dir.display()))?;
            println!("morning report written to {}", md.display());
        }
        Ok(())
    }
}

/// `--update`: the baseline's entries with tonight's scores, on the devices that measured them.
fn update(baseline_path: &Path, baseline: &Baseline, evaluations: &[CheckpointEvaluation]) -> Result<()> {
    let current = evaluations
        .iter()
        .zip(&baseline.entries)
        .map(|(e, entry)| {
            let scores = e.scores().map_err(|err| anyhow::anyhow!("{}: {err}", entry.checkpoint.display()))?;
            Ok((scores, e.provenance.as_ref().map(|p| p.device.clone())))
        })
        .collect::<Result<Vec<_>>>()?;
    baseline.updated(&current)?.save(baseline_path)?;
    println!("recorded a new baseline in {}", baseline_path.display());
    Ok(())
}
