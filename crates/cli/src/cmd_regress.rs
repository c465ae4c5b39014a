//! `coinbench regress`: the nightly regression of checkpoint scores.
//!
//! The baseline lists checkpoints with their seeds, episodes and per-episode scores.
//! Each is evaluated again on the same seeds; the comparison (a confidence interval
//! on the difference of success rates, a noise band for returns) lives in
//! `coinbench_report::regress`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use coinbench_core::{progress, Metric};
use coinbench_report::regress::{Baseline, BaselineEntry, Report, Thresholds};
use coinbench_run::job::{default_device, evaluate_checkpoint};

/// The exit code of a detected regression (or a checkpoint that could not be evaluated):
/// apart from an error (1) and a bad command line (2, clap's), so a nightly job can tell them apart.
pub const REGRESSION_EXIT_CODE: i32 = 3;

#[derive(Args)]
pub struct RegressArgs {
    /// The baseline file (coinbench.baseline/1).
    #[arg(long, default_value = "results/baselines/nightly.json")]
    baseline: PathBuf,
    /// Record the current scores as the new baseline instead of comparing.
    #[arg(long)]
    update: bool,
    /// Add a checkpoint to the baseline (with --seeds and --episodes), evaluated now.
    #[arg(long, value_name = "CHECKPOINT")]
    add: Option<PathBuf>,
    /// Comma-separated seeds the added checkpoint is evaluated on (episode k of seed s uses s + k).
    #[arg(long, value_delimiter = ',', default_value = "100")]
    seeds: Vec<u64>,
    /// Episodes per seed of the added checkpoint (default: its run's evaluation episodes).
    #[arg(long)]
    episodes: Option<u32>,
    /// Where the JSON report goes (default: beside the baseline, `<name>.report.json`).
    #[arg(long, value_name = "FILE")]
    report: Option<PathBuf>,
    /// One-sided confidence of a flagged regression.
    #[arg(long, default_value_t = 0.95)]
    confidence: f64,
}

/// Per-episode scores of `checkpoint` over `seeds` × `episodes` (seed-major).
fn evaluate(
    checkpoint: &std::path::Path,
    seeds: &[u64],
    episodes: Option<u32>,
) -> Result<(String, Metric, u32, Vec<f64>)> {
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
        let metric = config.task.metric;
        info = Some((config.task.id.clone(), metric, outcome.episode_scores.len() as u32));
        scores.extend(outcome.episode_scores);
    }
    let (task, metric, episodes) = info.context("no seeds given")?;
    Ok((task, metric, episodes, scores))
}

impl RegressArgs {
    pub fn run(self) -> Result<()> {
        if let Some(checkpoint) = &self.add {
            let mut baseline =
                if self.baseline.exists() { Baseline::load(&self.baseline)? } else { Baseline::new(Vec::new()) };
            let (task, metric, episodes, scores) = evaluate(checkpoint, &self.seeds, self.episodes)?;
            let entry = BaselineEntry::new(checkpoint.clone(), &task, metric, self.seeds.clone(), episodes, scores)?;
            println!(
                "added {} ({task}): {:.1} over {} episodes",
                checkpoint.display(),
                entry.score,
                entry.total_episodes()
            );
            baseline.entries.retain(|e| e.checkpoint != *checkpoint);
            baseline.entries.push(entry);
            baseline.save(&self.baseline)?;
            return Ok(());
        }
        let baseline = Baseline::load(&self.baseline)?;
        let current: Vec<Result<Vec<f64>, String>> = baseline
            .entries
            .iter()
            .map(|e| {
                evaluate(&e.checkpoint, &e.seeds, Some(e.episodes))
                    .map(|(_, _, _, scores)| scores)
                    .map_err(|err| format!("{err:#}"))
            })
            .collect();
        if self.update {
            let scores: Vec<Vec<f64>> =
                current.into_iter().collect::<Result<_, _>>().map_err(|e| anyhow::anyhow!(e))?;
            baseline.updated(&scores)?.save(&self.baseline)?;
            println!("recorded a new baseline in {}", self.baseline.display());
            return Ok(());
        }
        let thresholds = Thresholds { confidence: self.confidence, ..Thresholds::default() };
        let report = Report::build(&self.baseline, &baseline, &current, thresholds)?;
        print!("{report}");
        let out = self.report.clone().unwrap_or_else(|| self.baseline.with_extension("report.json"));
        report.save_json(&out)?;
        println!("report written to {}", out.display());
        if report.failed() {
            std::process::exit(REGRESSION_EXIT_CODE);
        }
        Ok(())
    }
}
