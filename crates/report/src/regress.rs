//! The statistics of the nightly regression: a baseline file of checkpoints with
//! their per-episode scores on fixed seeds, the comparison of a new evaluation
//! with it, and the report.
//!
//! Tolerance, one-sided at `confidence` (default 95%):
//! - success rates: Newcombe's hybrid score interval for the difference of two
//!   proportions, current − baseline, built from both Wilson intervals. A
//!   regression is flagged when even its upper bound is below zero. It is a
//!   two-sample test on purpose: the baseline's 24/25 is itself an estimate from 25
//!   episodes, so treating it as the truth would flag harmless changes. With 25
//!   episodes, 24 → 22 passes and 24 → 12 is flagged.
//! - normalised returns: the drop of the mean must exceed the band
//!   `max(z · √(s_b²/n_b + s_c²/n_c), min_return_band)` (Welch's standard error
//!   from the per-episode sample stds). The minimum band keeps a deterministic
//!   task (per-episode std 0) from flagging numerical noise.
//!
//! The mirror condition (lower bound above zero) marks an improvement, which
//! passes and suggests `--update`.

use anyhow::{bail, Context};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::{Path, PathBuf};

use coinbench_core::stats::{mean, newcombe_difference_interval, normal_quantile, sample_std, wilson_interval};
use coinbench_core::{utc_timestamp, write_atomic, Metric};

pub const BASELINE_SCHEMA: &str = "coinbench.baseline/1";
pub const REPORT_SCHEMA: &str = "coinbench.regress/1";

/// One checkpoint's reference evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BaselineEntry {
    pub checkpoint: PathBuf,
    /// Where known, so that a checkpoint overwritten in place is noticed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub checkpoint_sha256: Option<String>,
    pub task: String,
    pub metric: Metric,
    /// Evaluation seeds; seed `s` runs `episodes` episodes, episode `k` on seed `s + k`.
    pub seeds: Vec<u64>,
    /// Episodes per seed.
    pub episodes: u32,
    /// Mean of `episode_scores`: success in %, or normalised return × 100.
    pub score: f64,
    /// In the unit of `score`; for success each is 0 or 100. Seed-major order.
    pub episode_scores: Vec<f64>,
    /// The device the scores were measured on (`Cpu`, `Cuda(0)`); None in baselines
    /// recorded before it was kept. A nightly on another kind of device is refused
    /// unless allowed ([`device_kind`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub device: Option<String>,
}

/// The kind of a device as recorded (`Cuda(0)` → `Cuda`): evaluations on two GPUs of a
/// kind compare, a GPU's with a CPU's do not bit for bit.
pub fn device_kind(device: &str) -> &str {
    device.split('(').next().unwrap_or(device).trim()
}

impl BaselineEntry {
    pub fn new(
        checkpoint: PathBuf,
        task: &str,
        metric: Metric,
        seeds: Vec<u64>,
        episodes: u32,
        episode_scores: Vec<f64>,
    ) -> anyhow::Result<Self> {
        let entry = BaselineEntry {
            checkpoint,
            checkpoint_sha256: None,
            task: task.to_string(),
            metric,
            seeds,
            episodes,
            score: mean(&episode_scores).unwrap_or(f64::NAN),
            episode_scores,
            device: None,
        };
        entry.validate()?;
        Ok(entry)
    }

    /// The same checkpoint, task, seeds and episodes with new scores (`--update`).
    pub fn with_scores(&self, episode_scores: Vec<f64>) -> anyhow::Result<Self> {
        let mut entry = BaselineEntry::new(
            self.checkpoint.clone(),
            &self.task,
            self.metric,
            self.seeds.clone(),
            self.episodes,
            episode_scores,
        )?;
        entry.checkpoint_sha256 = self.checkpoint_sha256.clone();
        entry.device = self.device.clone();
        Ok(entry)
    }

    /// Episodes in total: seeds × episodes per seed.
    pub fn total_episodes(&self) -> usize {
        self.seeds.len() * self.episodes as usize
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        let what = format!("baseline entry {} ({})", self.checkpoint.display(), self.task);
        if self.seeds.is_empty() || self.episodes == 0 {
            bail!("{what}: no seeds or no episodes");
        }
        if self.episode_scores.len() != self.total_episodes() {
            bail!(
                "{what}: {} episode scores for {} seeds × {} episodes",
                self.episode_scores.len(),
                self.seeds.len(),
                self.episodes
            );
        }
        check_scores(self.metric, &self.episode_scores).with_context(|| what.clone())?;
        let m = mean(&self.episode_scores).unwrap_or(f64::NAN);
        if (m - self.score).abs() > 1e-6 {
            bail!("{what}: score {} is not the mean of its episode scores ({m})", self.score);
        }
        Ok(())
    }
}

fn check_scores(metric: Metric, scores: &[f64]) -> anyhow::Result<()> {
    if scores.is_empty() {
        bail!("no episode scores");
    }
    if let Some(bad) = scores.iter().find(|s| !s.is_finite()) {
        bail!("non-finite episode score {bad}");
    }
    if metric == Metric::Success {
        if let Some(bad) = scores.iter().find(|&&s| s != 0.0 && s != 100.0) {
            bail!("success episode scores must be 0 or 100, found {bad}");
        }
    }
    Ok(())
}

/// The baseline file (`coinbench.baseline/1`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Baseline {
    pub schema: String,
    pub created: String,
    pub entries: Vec<BaselineEntry>,
}

impl Baseline {
    pub fn new(entries: Vec<BaselineEntry>) -> Self {
        Baseline { schema: BASELINE_SCHEMA.to_string(), created: utc_timestamp(), entries }
    }

    /// Reads and checks a baseline; every problem is an error that names the file.
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        if !path.exists() {
            bail!(
                "there is no baseline {}: record one from your checkpoints with \
                 `coinbench regress --baseline {} --add results/checkpoints/<preset>/<task>/<row>/seed<S> --seeds 100 --episodes 25` \
                 (once per checkpoint)",
                path.display(),
                path.display()
            );
        }
        let bytes = std::fs::read(path).with_context(|| format!("reading baseline {}", path.display()))?;
        let value: serde_json::Value =
            serde_json::from_slice(&bytes).with_context(|| format!("baseline {} is not valid JSON", path.display()))?;
        match value.get("schema").and_then(|s| s.as_str()) {
            Some(BASELINE_SCHEMA) => {}
            Some(other) => {
                bail!("baseline {} has schema `{other}`; this version reads {BASELINE_SCHEMA}", path.display())
            }
            None => bail!("baseline {} has no `schema` field; this version reads {BASELINE_SCHEMA}", path.display()),
        }
        let baseline: Baseline =
            serde_json::from_value(value).with_context(|| format!("baseline {} is malformed", path.display()))?;
        for entry in &baseline.entries {
            entry.validate().with_context(|| format!("in {}", path.display()))?;
        }
        Ok(baseline)
    }

    /// Writes the baseline atomically, pretty-printed.
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        let mut bytes = serde_json::to_vec_pretty(self)?;
        bytes.push(b'\n');
        write_atomic(path, &bytes).with_context(|| format!("writing baseline {}", path.display()))
    }

    /// A new baseline with each entry's scores replaced by `current[i]`: the scores and
    /// the device that measured them (`--update`).
    pub fn updated(&self, current: &[(Vec<f64>, Option<String>)]) -> anyhow::Result<Baseline> {
        if current.len() != self.entries.len() {
            bail!("{} evaluations for {} baseline entries", current.len(), self.entries.len());
        }
        let entries = self
            .entries
            .iter()
            .zip(current)
            .map(|(e, (scores, device))| {
                let mut entry = e.with_scores(scores.clone())?;
                entry.device = device.clone().or_else(|| e.device.clone());
                Ok(entry)
            })
            .collect::<anyhow::Result<Vec<_>>>()?;
        Ok(Baseline::new(entries))
    }
}

/// The tolerance of the comparison.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Thresholds {
    /// One-sided confidence of a flagged regression.
    pub confidence: f64,
    /// Smallest drop of a normalised return (points on the ×100 scale) that can be flagged.
    pub min_return_band: f64,
}

impl Default for Thresholds {
    fn default() -> Self {
        Thresholds { confidence: 0.95, min_return_band: 1.0 }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Pass,
    Improved,
    Regressed,
    /// The checkpoint could not be evaluated (missing file, crash, bad scores).
    Error,
}

impl Outcome {
    pub fn as_str(self) -> &'static str {
        match self {
            Outcome::Pass => "pass",
            Outcome::Improved => "improved",
            Outcome::Regressed => "REGRESSED",
            Outcome::Error => "ERROR",
        }
    }
}

/// The comparison of one checkpoint's evaluation with its baseline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Verdict {
    pub outcome: Outcome,
    pub baseline_score: f64,
    pub current_score: f64,
    /// current − baseline.
    pub delta: f64,
    /// One-sided bounds of the difference at the thresholds' confidence:
    /// a regression when `delta_high < 0`, an improvement when `delta_low > 0`.
    pub delta_low: f64,
    pub delta_high: f64,
    /// The interval of the current score alone at the same z (Wilson for success
    /// rates, mean ± z·SE for returns), in the score's unit: the trend plot's band.
    #[serde(default)]
    pub current_interval: (f64, f64),
    pub baseline_episodes: usize,
    pub current_episodes: usize,
    /// Success counts, for success rates.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub baseline_successes: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub current_successes: Option<usize>,
    pub method: String,
}

/// Compares a new evaluation (`current`: per-episode scores, same unit as the
/// baseline's) with `baseline`. Errors on scores that cannot be compared.
pub fn compare(baseline: &BaselineEntry, current: &[f64], thresholds: &Thresholds) -> anyhow::Result<Verdict> {
    check_scores(baseline.metric, current).context("current evaluation")?;
    if !(thresholds.confidence > 0.5 && thresholds.confidence < 1.0) {
        bail!("confidence must lie in (0.5, 1), got {}", thresholds.confidence);
    }
    let z = normal_quantile(thresholds.confidence);
    let old = &baseline.episode_scores;
    let (n_old, n_new) = (old.len(), current.len());
    let old_mean = mean(old).unwrap_or(0.0);
    let new_mean = mean(current).unwrap_or(0.0);
    let delta = new_mean - old_mean;
    let percent = thresholds.confidence * 100.0;

    let (delta_low, delta_high, successes, method, current_interval) = match baseline.metric {
        Metric::Success => {
            let k_old = old.iter().filter(|&&s| s == 100.0).count();
            let k_new = current.iter().filter(|&&s| s == 100.0).count();
            let (low, high) = newcombe_difference_interval(k_new as u64, n_new as u64, k_old as u64, n_old as u64, z);
            let (w_low, w_high) = wilson_interval(k_new as u64, n_new as u64, z);
            (
                low * 100.0,
                high * 100.0,
                Some((k_old, k_new)),
                format!("Newcombe score interval of the difference of success rates, one-sided {percent}%"),
                (w_low * 100.0, w_high * 100.0),
            )
        }
        Metric::NormalizedReturn => {
            let s_old = sample_std(old).unwrap_or(0.0);
            let s_new = sample_std(current).unwrap_or(0.0);
            let se = (s_old * s_old / n_old as f64 + s_new * s_new / n_new as f64).sqrt();
            let band = (z * se).max(thresholds.min_return_band);
            (
                delta - band,
                delta + band,
                None,
                format!(
                    "mean change against max(z·SE, {}) with SE from per-episode stds, one-sided {percent}%",
                    thresholds.min_return_band
                ),
                (new_mean - z * s_new / (n_new as f64).sqrt(), new_mean + z * s_new / (n_new as f64).sqrt()),
            )
        }
    };
    let outcome = if delta_high < 0.0 {
        Outcome::Regressed
    } else if delta_low > 0.0 {
        Outcome::Improved
    } else {
        Outcome::Pass
    };
    Ok(Verdict {
        outcome,
        baseline_score: old_mean,
        current_score: new_mean,
        delta,
        delta_low,
        delta_high,
        current_interval,
        baseline_episodes: n_old,
        current_episodes: n_new,
        baseline_successes: successes.map(|s| s.0),
        current_successes: successes.map(|s| s.1),
        method,
    })
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReportRow {
    pub checkpoint: PathBuf,
    pub task: String,
    pub metric: Metric,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub verdict: Option<Verdict>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

impl ReportRow {
    pub fn outcome(&self) -> Outcome {
        self.verdict.as_ref().map_or(Outcome::Error, |v| v.outcome)
    }
}

/// The nightly report: one row per baseline entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub schema: String,
    pub created: String,
    pub baseline: PathBuf,
    pub thresholds: Thresholds,
    pub rows: Vec<ReportRow>,
}

impl Report {
    pub fn new(baseline: &Path, thresholds: Thresholds) -> Self {
        Report {
            schema: REPORT_SCHEMA.to_string(),
            created: utc_timestamp(),
            baseline: baseline.to_path_buf(),
            thresholds,
            rows: Vec::new(),
        }
    }

    /// Compares `current` with `entry` and records the verdict (or why it could not be compared).
    pub fn add(&mut self, entry: &BaselineEntry, current: &[f64]) {
        match compare(entry, current, &self.thresholds) {
            Ok(verdict) => self.push(entry, Some(verdict), None),
            Err(e) => self.push(entry, None, Some(format!("{e:#}"))),
        }
    }

    /// Records that `entry`'s checkpoint could not be evaluated; it counts as a failure.
    pub fn add_error(&mut self, entry: &BaselineEntry, message: &str) {
        self.push(entry, None, Some(message.to_string()));
    }

    fn push(&mut self, entry: &BaselineEntry, verdict: Option<Verdict>, error: Option<String>) {
        self.rows.push(ReportRow {
            checkpoint: entry.checkpoint.clone(),
            task: entry.task.clone(),
            metric: entry.metric,
            verdict,
            error,
        });
    }

    /// The whole baseline at once: `current[i]` is entry i's evaluation or why it failed.
    pub fn build(
        baseline_path: &Path,
        baseline: &Baseline,
        current: &[Result<Vec<f64>, String>],
        thresholds: Thresholds,
    ) -> anyhow::Result<Report> {
        if current.len() != baseline.entries.len() {
            bail!("{} evaluations for {} baseline entries", current.len(), baseline.entries.len());
        }
        let mut report = Report::new(baseline_path, thresholds);
        for (entry, result) in baseline.entries.iter().zip(current) {
            match result {
                Ok(scores) => report.add(entry, scores),
                Err(message) => report.add_error(entry, message),
            }
        }
        Ok(report)
    }

    /// Whether the nightly must fail: a regression, or a checkpoint that could not be checked.
    pub fn failed(&self) -> bool {
        self.rows.iter().any(|r| matches!(r.outcome(), Outcome::Regressed | Outcome::Error))
    }

    pub fn count(&self, outcome: Outcome) -> usize {
        self.rows.iter().filter(|r| r.outcome() == outcome).count()
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a report serialises")
    }

    /// Writes the JSON report atomically.
    pub fn save_json(&self, path: &Path) -> anyhow::Result<()> {
        let mut text = self.to_json();
        text.push('\n');
        write_atomic(path, text.as_bytes()).with_context(|| format!("writing report {}", path.display()))
    }
}

fn score_text(score: f64, successes: Option<usize>, episodes: usize) -> String {
    match successes {
        Some(k) => format!("{score:.1} ({k}/{episodes})"),
        None => format!("{score:.1} (n={episodes})"),
    }
}

fn signed1(x: f64) -> String {
    let s = format!("{x:+.1}");
    if s == "-0.0" || s == "+0.0" {
        "0.0".to_string()
    } else {
        s
    }
}

/// `lines` (the first the header) as columns two spaces apart, each line trimmed.
pub fn write_columns(f: &mut fmt::Formatter<'_>, lines: &[Vec<String>]) -> fmt::Result {
    let columns = lines.iter().map(Vec::len).max().unwrap_or(0);
    let widths: Vec<usize> = (0..columns)
        .map(|c| lines.iter().map(|l| l.get(c).map_or(0, |cell| cell.chars().count())).max().unwrap_or(0))
        .collect();
    for line in lines {
        let mut text = String::new();
        for (c, cell) in line.iter().enumerate() {
            text.push_str(cell);
            if c + 1 < line.len() {
                text.push_str(&" ".repeat(widths[c] - cell.chars().count() + 2));
            }
        }
        writeln!(f, "{}", text.trim_end())?;
    }
    Ok(())
}

/// A readable, column-aligned table, then a summary line; ends with a newline.
impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let percent = self.thresholds.confidence * 100.0;
        writeln!(
            f,
            "Regression check against {} ({} checkpoints; one-sided {percent}%: success by the Newcombe interval \
             of the difference, returns by a z·SE band of at least {})",
            self.baseline.display(),
            self.rows.len(),
            self.thresholds.min_return_band
        )?;
        let header = ["checkpoint", "task", "metric", "baseline", "current", "Δ", "bounds of Δ", "verdict"];
        let mut lines: Vec<Vec<String>> = vec![header.iter().map(|s| s.to_string()).collect()];
        for row in &self.rows {
            let mut cells = vec![row.checkpoint.display().to_string(), row.task.clone(), row.metric.name().to_string()];
            match (&row.verdict, &row.error) {
                (Some(v), _) => cells.extend([
                    score_text(v.baseline_score, v.baseline_successes, v.baseline_episodes),
                    score_text(v.current_score, v.current_successes, v.current_episodes),
                    signed1(v.delta),
                    format!("[{}, {}]", signed1(v.delta_low), signed1(v.delta_high)),
                    v.outcome.as_str().to_string(),
                ]),
                (None, error) => cells.extend([
                    String::new(),
                    String::new(),
                    String::new(),
                    String::new(),
                    format!("ERROR: {}", error.as_deref().unwrap_or("not evaluated")),
                ]),
            }
            lines.push(cells);
        }
        write_columns(f, &lines)?;
        writeln!(
            f,
            "{} passed, {} improved, {} regressed, {} errors",
            self.count(Outcome::Pass),
            self.count(Outcome::Improved),
            self.count(Outcome::Regressed),
            self.count(Outcome::Error)
        )
    }
}
