//! The nightly's history: one JSON line per night beside the baseline
//! (`<baseline>.history.jsonl`), each with the date, the harness commit and, per
//! checkpoint, its score with its interval, the verdict, the demo set and the
//! provenance of the process that evaluated it. The trend plots, the blame and
//! `regress --history` read it.
//!
//! A night is appended by rewriting the file atomically (the old lines and the new
//! one, then a rename), so a killed nightly leaves the history as it was. A line that
//! does not parse (a copy cut short, a hand edit) is skipped with a warning naming
//! it; the lines around it are kept.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::{Deserialize, Serialize};

use coinbench_core::{write_atomic, Metric};

use crate::regress::{Outcome, Report};

pub const HISTORY_SCHEMA: &str = "coinbench.nightly/1";

/// Where one checkpoint's numbers came from tonight: the process that evaluated it
/// (on a cluster, each array task reports its own node's).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalProvenance {
    pub harness_commit: Option<String>,
    pub git_dirty: Option<bool>,
    /// Package → version (torch, mujoco, …, and tch).
    pub libraries: BTreeMap<String, String>,
    /// The device the policy ran on (`Cpu`, `Cuda(0)`).
    pub device: String,
    /// The OpenGL renderer the frames came from, as `coinbench doctor` describes it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub renderer: Option<String>,
    pub host: String,
}

/// What the evaluation of one baseline entry produced (a pool task's or array task's
/// answer): its per-episode scores or why there are none, the checkpoint's demo set
/// and the provenance.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct CheckpointEvaluation {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episode_scores: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// The identity of the demos the checkpoint was trained on (the demo store's frames' sha256).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub demo_set: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub provenance: Option<EvalProvenance>,
    /// Said about the comparison (a device other than the baseline's, allowed).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub notes: Vec<String>,
}

impl CheckpointEvaluation {
    pub fn scores(&self) -> Result<Vec<f64>, String> {
        match (&self.episode_scores, &self.error) {
            (Some(scores), None) => Ok(scores.clone()),
            (_, Some(error)) => Err(error.clone()),
            (None, None) => Err("the evaluation reported no scores".into()),
        }
    }
}

/// One checkpoint on one night.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NightCheckpoint {
    pub checkpoint: PathBuf,
    pub task: String,
    pub metric: Metric,
    pub outcome: Outcome,
    pub baseline_score: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score: Option<f64>,
    /// The interval of tonight's score alone (the trend plot's band).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub score_interval: Option<(f64, f64)>,
    /// The bounds of current − baseline the verdict was read from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub delta_bounds: Option<(f64, f64)>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub demo_set: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub provenance: Option<EvalProvenance>,
}

/// One night: a line of the history file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NightRecord {
    pub schema: String,
    /// UTC, `YYYY-MM-DDTHH:MM:SSZ`.
    pub date: String,
    /// The commit of the harness that compared (each checkpoint's evaluator records its own too).
    pub harness_commit: Option<String>,
    /// `local` or `slurm`.
    pub launcher: String,
    pub checkpoints: Vec<NightCheckpoint>,
}

impl NightRecord {
    /// Tonight's record from the report and the evaluations it was built from (same order).
    pub fn new(
        report: &Report,
        evaluations: &[CheckpointEvaluation],
        harness_commit: Option<String>,
        launcher: &str,
    ) -> Self {
        let checkpoints = report
            .rows
            .iter()
            .zip(evaluations)
            .map(|(row, evaluation)| NightCheckpoint {
                checkpoint: row.checkpoint.clone(),
                task: row.task.clone(),
                metric: row.metric,
                outcome: row.outcome(),
                baseline_score: row.verdict.as_ref().map(|v| v.baseline_score),
                score: row.verdict.as_ref().map(|v| v.current_score),
                score_interval: row.verdict.as_ref().map(|v| v.current_interval),
                delta_bounds: row.verdict.as_ref().map(|v| (v.delta_low, v.delta_high)),
                error: row.error.clone(),
                demo_set: evaluation.demo_set.clone(),
                provenance: evaluation.provenance.clone(),
            })
            .collect();
        NightRecord {
            schema: HISTORY_SCHEMA.to_string(),
            date: report.created.clone(),
            harness_commit,
            launcher: launcher.to_string(),
            checkpoints,
        }
    }

    pub fn checkpoint(&self, path: &Path) -> Option<&NightCheckpoint> {
        self.checkpoints.iter().find(|c| c.checkpoint == path)
    }
}

/// The history file of a baseline: `nightly.json` → `nightly.history.jsonl`.
pub fn history_path(baseline: &Path) -> PathBuf {
    baseline.with_extension("history.jsonl")
}

/// The nights recorded in `path` (none if it does not exist yet), and a warning for
/// each line that could not be read.
pub fn load_history(path: &Path) -> anyhow::Result<(Vec<NightRecord>, Vec<String>)> {
    if !path.exists() {
        return Ok((Vec::new(), Vec::new()));
    }
    let bytes = std::fs::read(path).with_context(|| format!("reading history {}", path.display()))?;
    let text = String::from_utf8_lossy(&bytes);
    let (mut nights, mut warnings) = (Vec::new(), Vec::new());
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        match serde_json::from_str::<NightRecord>(line) {
            Ok(night) if night.schema == HISTORY_SCHEMA => nights.push(night),
            Ok(night) => warnings.push(format!(
                "{} line {}: schema `{}`, this version reads {HISTORY_SCHEMA}; skipped",
                path.display(),
                i + 1,
                night.schema
            )),
            Err(e) => warnings.push(format!(
                "{} line {}: not a night record ({e}; a run killed while writing, or an edit?); skipped",
                path.display(),
                i + 1
            )),
        }
    }
    Ok((nights, warnings))
}

/// Appends `night` to the history at `path`: the file is rewritten atomically with
/// its old bytes (an unreadable line stays, on a line of its own) and the new line.
pub fn append_night(path: &Path, night: &NightRecord) -> anyhow::Result<()> {
    let mut bytes = match std::fs::read(path) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
        Err(e) => return Err(e).with_context(|| format!("reading history {}", path.display())),
    };
    if !bytes.is_empty() && !bytes.ends_with(b"\n") {
        bytes.push(b'\n');
    }
    bytes.extend(serde_json::to_vec(night)?);
    bytes.push(b'\n');
    write_atomic(path, &bytes).with_context(|| format!("writing history {}", path.display()))
}

/// `3.1.6` style versions of the libraries a bump of which usually moves scores.
const TABLE_LIBRARIES: [&str; 3] = ["torch", "mujoco", "tch"];

fn short_commit(commit: &Option<String>) -> String {
    commit.as_deref().map_or("-".into(), |c| c.chars().take(10).collect())
}

fn cell(checkpoint: &NightCheckpoint) -> String {
    match (checkpoint.score, checkpoint.score_interval) {
        (Some(score), Some((low, high))) => {
            format!("{score:.1} [{low:.1}, {high:.1}] {}", checkpoint.outcome.as_str())
        }
        _ => checkpoint.outcome.as_str().to_string(),
    }
}

/// The history as a table: a row per night (date, commit, libraries, device, and each
/// checkpoint's score [interval] verdict), the checkpoints numbered in a legend below.
pub struct HistoryTable<'a>(pub &'a [NightRecord]);

impl fmt::Display for HistoryTable<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut checkpoints: Vec<&Path> = Vec::new();
        for night in self.0 {
            for c in &night.checkpoints {
                if !checkpoints.contains(&c.checkpoint.as_path()) {
                    checkpoints.push(&c.checkpoint);
                }
            }
        }
        let mut header = vec!["night".to_string(), "date".into(), "commit".into()];
        header.extend(TABLE_LIBRARIES.iter().map(|l| l.to_string()));
        header.push("device".into());
        header.extend((1..=checkpoints.len()).map(|i| format!("#{i}")));
        let mut lines = vec![header];
        for (n, night) in self.0.iter().enumerate() {
            let provenance = night.checkpoints.iter().find_map(|c| c.provenance.as_ref());
            let library = |name: &str| provenance.and_then(|p| p.libraries.get(name)).cloned().unwrap_or("-".into());
            let mut row = vec![(n + 1).to_string(), night.date.clone(), short_commit(&night.harness_commit)];
            row.extend(TABLE_LIBRARIES.iter().map(|l| library(l)));
            row.push(provenance.map_or("-".into(), |p| p.device.clone()));
            row.extend(checkpoints.iter().map(|c| night.checkpoint(c).map_or("-".into(), cell)));
            lines.push(row);
        }
        crate::regress::write_columns(f, &lines)?;
        for (i, c) in checkpoints.iter().enumerate() {
            writeln!(f, "#{}: {}", i + 1, c.display())?;
        }
        writeln!(f, "{} nights", self.0.len())
    }
}
