//! The result file a training run writes (`coinbench.run/1`), how it is written
//! (atomically) and how a directory of them is read back (never crashing on a
//! bad file: it is named in a warning and skipped).

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use coinbench_core::protocol::becomes_best;
use coinbench_core::{slugify, utc_timestamp, write_atomic, Domain, Metric, Strategy};

use crate::tasks::known_task;

/// The `schema` field of every run file this version reads and writes.
pub const RUN_SCHEMA: &str = "coinbench.run/1";
const RUN_SCHEMA_FAMILY: &str = "coinbench.run/";
const RUN_SCHEMA_VERSION: u32 = 1;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Status {
    /// Written after every evaluation while training goes on.
    Running,
    Complete,
    Failed,
}

/// The pretrained weights a run started from, as its result file records them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WeightsRecord {
    /// `clip`, `mvp`, `vc1`, `r3m`, `vip` or `safetensors` ([`coinbench_core::Weights::kind`]).
    pub kind: String,
    pub path: String,
    #[serde(default)]
    pub sha256: Option<String>,
}

/// One evaluation during training (after 6, 11, …, 96 and 100 of 100 epochs: `protocol::evaluates_after`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    pub epoch: u32,
    /// Mean over the episodes, in % (success) or normalised return × 100.
    pub score: f64,
    pub episodes: u32,
    /// Per-episode scores in the unit of `score` (success: 0 or 100).
    #[serde(default)]
    pub episode_scores: Vec<f64>,
    /// The env seed of each episode (absent in results written before it was recorded).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub episode_seeds: Vec<u64>,
    /// Each episode's undiscounted return, as the env summed it (absent in results
    /// written before it was recorded).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub episode_returns: Vec<f64>,
    #[serde(default)]
    pub wall_s: f64,
}

/// The best evaluation so far: the run's score (`protocol::becomes_best`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Best {
    pub epoch: u32,
    pub score: f64,
}

/// One training run of one task, model, strategy and seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunResult {
    pub schema: String,
    pub task: String,
    pub domain: Domain,
    pub metric: Metric,
    /// Model id, e.g. `vit-b16+coin` or `resnet50`.
    pub model: String,
    /// `None` for random initialisation.
    pub weights: Option<WeightsRecord>,
    pub strategy: Strategy,
    pub preset: String,
    pub seed: u64,
    pub status: Status,
    #[serde(default)]
    pub evaluations: Vec<Evaluation>,
    #[serde(default)]
    pub best: Option<Best>,
    /// The full run configuration, recorded as the trainer sees it.
    #[serde(default)]
    pub config: serde_json::Value,
    #[serde(default)]
    pub started: Option<String>,
    #[serde(default)]
    pub finished: Option<String>,
    #[serde(default)]
    pub wall_s: f64,
}

impl RunResult {
    /// A run that has just started: status `running`, no evaluations yet.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        task: &str,
        domain: Domain,
        metric: Metric,
        model: &str,
        weights: Option<WeightsRecord>,
        strategy: Strategy,
        preset: &str,
        seed: u64,
        config: serde_json::Value,
    ) -> Self {
        RunResult {
            schema: RUN_SCHEMA.to_string(),
            task: task.to_string(),
            domain,
            metric,
            model: model.to_string(),
            weights,
            strategy,
            preset: preset.to_string(),
            seed,
            status: Status::Running,
            evaluations: Vec::new(),
            best: None,
            config,
            started: Some(utc_timestamp()),
            finished: None,
            wall_s: 0.0,
        }
    }

    /// Records an evaluation and keeps `best` up to date (ties keep the earlier epoch).
    ///
    /// Returns whether it is the new best. As CortexBench's `compute_metrics_from_paths`
    /// keeps its highest score with `>=`, a tie makes the later evaluation the best (the
    /// score is the same; the best checkpoint is then the later, longer-trained policy).
    pub fn push_evaluation(&mut self, evaluation: Evaluation) -> bool {
        let better = becomes_best(evaluation.score, self.best.map(|b| b.score));
        if better {
            self.best = Some(Best { epoch: evaluation.epoch, score: evaluation.score });
        }
        self.evaluations.push(evaluation);
        better
    }

    /// Marks the run finished with `status` (`Complete` or `Failed`).
    pub fn finish(&mut self, status: Status, wall_s: f64) {
        self.status = status;
        self.finished = Some(utc_timestamp());
        self.wall_s = wall_s;
    }

    /// The run's score: its best evaluation.
    pub fn score(&self) -> Option<f64> {
        self.best.map(|b| b.score)
    }

    /// Which table row the run belongs to.
    pub fn row_key(&self) -> RowKey {
        RowKey::new(self.weights.as_ref().map(|w| w.kind.as_str()), &self.model, self.strategy)
    }

    /// The row's name, spelled as the paper's tables spell it where the paper has the row
    /// (e.g. `MVP Finetuned + CoIn`, `CLIP PEFT + AdaptFormer-64`, `VC-1 ViT-L Finetuned`).
    pub fn row_label(&self) -> String {
        self.row_key().label()
    }

    /// `RUNS_ROOT/<preset>/<task>/<row-slug>/seed<S>.json`.
    pub fn path_in(&self, runs_root: &Path) -> PathBuf {
        coinbench_core::paths::result_file(runs_root, &self.preset, &self.task, &self.row_key().slug(), self.seed)
    }

    /// Writes the file atomically at [`RunResult::path_in`] and returns its path.
    pub fn save(&self, runs_root: &Path) -> anyhow::Result<PathBuf> {
        let path = self.path_in(runs_root);
        let mut bytes = serde_json::to_vec_pretty(self)?;
        bytes.push(b'\n');
        write_atomic(&path, &bytes)?;
        Ok(path)
    }

    /// Why a complete run cannot be used in a table, if it cannot.
    pub fn validate(&self) -> Result<(), String> {
        for (name, value) in [("task", &self.task), ("preset", &self.preset), ("model", &self.model)] {
            if value.trim().is_empty() {
                return Err(format!("empty `{name}`"));
            }
        }
        if let Some(known) = known_task(&self.task) {
            if known.domain != self.domain {
                return Err(format!(
                    "task {} belongs to domain {}, the file says {}",
                    self.task, known.domain, self.domain
                ));
            }
            if known.metric != self.metric {
                return Err(format!(
                    "task {} is scored by {}, the file says {}",
                    self.task,
                    known.metric.name(),
                    self.metric.name()
                ));
            }
        }
        for e in &self.evaluations {
            if !e.score.is_finite() {
                return Err(format!("evaluation at epoch {} has a non-finite score", e.epoch));
            }
            if !e.episode_scores.is_empty() && e.episode_scores.len() != e.episodes as usize {
                return Err(format!(
                    "evaluation at epoch {} lists {} episode scores for {} episodes",
                    e.epoch,
                    e.episode_scores.len(),
                    e.episodes
                ));
            }
        }
        let best = self.best.ok_or("no `best` evaluation")?;
        let top = self
            .evaluations
            .iter()
            .map(|e| e.score)
            .fold(None, |acc: Option<f64>, s| Some(acc.map_or(s, |a| a.max(s))))
            .ok_or("no evaluations")?;
        let matches_an_evaluation =
            self.evaluations.iter().any(|e| e.epoch == best.epoch && (e.score - best.score).abs() < 1e-9);
        if (top - best.score).abs() > 1e-9 || !matches_an_evaluation {
            return Err(format!("`best` ({} at epoch {}) is not the best evaluation ({top})", best.score, best.epoch));
        }
        Ok(())
    }
}

/// The identity of a table row: pretrained weights, backbone, strategy and added module.
///
/// Ordered as the paper orders its rows: model family (VIP, R3M, CLIP, MVP, VC-1,
/// then others), backbone, strategy (frozen, finetuned, PEFT), module (none, CoIn, …).
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct RowKey {
    family_rank: u8,
    family: String,
    backbone_rank: u8,
    backbone: String,
    strategy: Strategy,
    module_rank: u8,
    module: String,
    /// False where the backbone is the one the paper uses for this family (not named in its rows).
    show_backbone: bool,
}

/// The model id of the floor row: no encoder, no training, uniform random actions.
pub const RANDOM_ACTOR: &str = "random-actor";

impl RowKey {
    /// `weights_kind` is `None` for random initialisation; `model` is a model id such as `vit-b16+coin`.
    pub fn new(weights_kind: Option<&str>, model: &str, strategy: Strategy) -> Self {
        if model == RANDOM_ACTOR {
            return RowKey {
                family_rank: 8,
                family: "Random actions".into(),
                backbone_rank: 0,
                backbone: String::new(),
                strategy,
                module_rank: 0,
                module: String::new(),
                show_backbone: false,
            };
        }
        let (family_rank, family, paper_backbone) = match weights_kind {
            Some("vip") => (0, "VIP".to_string(), Some("resnet50")),
            Some("r3m") => (1, "R3M".to_string(), Some("resnet50")),
            Some("clip") => (2, "CLIP".to_string(), Some("vit-b16")),
            Some("mvp") => (3, "MVP".to_string(), Some("vit-b16")),
            Some("vc1") => (4, "VC-1".to_string(), Some("vit-b16")),
            Some("timm") => (5, "timm".to_string(), None),
            Some(other) => (6, other.to_string(), None),
            None => (7, "Random-init".to_string(), None),
        };
        let (backbone_id, module_id) = match model.split_once('+') {
            Some((b, m)) => (b, m),
            None => (model, ""),
        };
        let (backbone_rank, backbone) = match backbone_id {
            "resnet50" => (0, "ResNet-50"),
            "vit-ti16" => (1, "ViT-Ti"),
            "vit-s16" => (2, "ViT-S"),
            "vit-b16" => (3, "ViT-B"),
            "vit-l14" => (4, "ViT-L"),
            other => (5, other),
        };
        let (module_rank, module) = match module_id {
            "" => (0, ""),
            "coin" => (1, "CoIn"),
            "coin-f2" => (2, "CoIn (F2 only)"),
            "adaptformer64" => (3, "AdaptFormer-64"),
            "roboadapter64" => (4, "RoboAdapter-64"),
            "roboadapter192" => (5, "RoboAdapter-192"),
            "vitadapter" => (6, "ViT-Adapter"),
            other => (7, other),
        };
        RowKey {
            family_rank,
            family,
            backbone_rank,
            backbone: backbone.to_string(),
            strategy,
            module_rank,
            module: module.to_string(),
            show_backbone: paper_backbone != Some(backbone_id),
        }
    }

    /// E.g. `MVP Finetuned + CoIn`, `VC-1 ViT-L Finetuned`, `Random-init ViT-B Frozen`.
    pub fn label(&self) -> String {
        if self.family_rank == 8 {
            return self.family.clone();
        }
        let mut label = self.family.clone();
        if self.show_backbone {
            label.push(' ');
            label.push_str(&self.backbone);
        }
        label.push(' ');
        label.push_str(self.strategy.paper_word());
        if !self.module.is_empty() {
            label.push_str(" + ");
            label.push_str(&self.module);
        }
        label
    }

    /// The label as a directory name: lower case, runs of other characters as one `-`.
    pub fn slug(&self) -> String {
        slugify(&self.label())
    }

    /// The model family as the paper names it (`MVP`, `VC-1`, …).
    pub fn family(&self) -> &str {
        &self.family
    }
}

/// Why a file under the results directory was not used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Problem {
    #[error("cannot be read: {0}")]
    Unreadable(String),
    #[error("is not valid JSON or not a run result: {0}")]
    Corrupt(String),
    #[error("has no `schema` field (older than {RUN_SCHEMA}?)")]
    NoSchema,
    #[error("has schema `{found}`, which is {age} than the supported {RUN_SCHEMA}")]
    OtherSchemaVersion { found: String, age: &'static str },
    #[error("has schema `{found}`, not a run result ({RUN_SCHEMA})")]
    NotARun { found: String },
    #[error("is a partial run (status {status})")]
    Partial { status: &'static str },
    #[error("is inconsistent: {0}")]
    Invalid(String),
    #[error("is superseded by {kept} (same preset, task, row and seed, finished later)")]
    Duplicate { kept: PathBuf },
}

/// A file that was skipped, and why.
#[derive(Debug, Clone, PartialEq)]
pub struct Warning {
    pub path: PathBuf,
    pub problem: Problem,
}

impl fmt::Display for Warning {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "skipped {}: {}", self.path.display(), self.problem)
    }
}

/// Parses one run file; every way it can be unusable is a [`Problem`].
pub fn parse_run(bytes: &[u8]) -> Result<RunResult, Problem> {
    let value: serde_json::Value = serde_json::from_slice(bytes).map_err(|e| Problem::Corrupt(e.to_string()))?;
    let schema = match value.get("schema") {
        None => return Err(Problem::NoSchema),
        Some(s) => s.as_str().ok_or_else(|| Problem::Corrupt("`schema` is not a string".into()))?.to_string(),
    };
    if schema != RUN_SCHEMA {
        return Err(match schema.strip_prefix(RUN_SCHEMA_FAMILY).and_then(|v| v.parse::<u32>().ok()) {
            Some(v) => Problem::OtherSchemaVersion {
                found: schema,
                age: if v < RUN_SCHEMA_VERSION { "older" } else { "newer" },
            },
            None => Problem::NotARun { found: schema },
        });
    }
    let run: RunResult = serde_json::from_value(value).map_err(|e| Problem::Corrupt(e.to_string()))?;
    match run.status {
        Status::Complete => {}
        Status::Running => return Err(Problem::Partial { status: "running" }),
        Status::Failed => return Err(Problem::Partial { status: "failed" }),
    }
    run.validate().map_err(Problem::Invalid)?;
    Ok(run)
}

/// Every complete run under `dir` (recursively, `*.json`, in path order), and a
/// warning for each file that was skipped. Never fails: an unreadable directory is a warning too.
///
/// Where two files hold the same preset, task, row and seed, the one finished
/// later is kept (ties: the later path) and the other is named in a warning.
pub fn load_runs(dir: &Path) -> (Vec<RunResult>, Vec<Warning>) {
    let mut warnings = Vec::new();
    let mut files = Vec::new();
    collect_json_files(dir, &mut files, &mut warnings);
    files.sort();

    let mut by_identity: BTreeMap<(String, String, String, u64), (PathBuf, RunResult)> = BTreeMap::new();
    for path in files {
        let parsed =
            std::fs::read(&path).map_err(|e| Problem::Unreadable(e.to_string())).and_then(|bytes| parse_run(&bytes));
        let run = match parsed {
            Ok(run) => run,
            Err(problem) => {
                warnings.push(Warning { path, problem });
                continue;
            }
        };
        let identity = (run.preset.clone(), run.task.clone(), run.row_label(), run.seed);
        match by_identity.remove(&identity) {
            None => {
                by_identity.insert(identity, (path, run));
            }
            Some((old_path, old_run)) => {
                // Paths come in sorted order, so on equal `finished` the new one is the later path.
                let (kept, dropped) =
                    if old_run.finished > run.finished { ((old_path, old_run), path) } else { ((path, run), old_path) };
                warnings.push(Warning { path: dropped, problem: Problem::Duplicate { kept: kept.0.clone() } });
                by_identity.insert(identity, kept);
            }
        }
    }
    let mut runs: Vec<(PathBuf, RunResult)> = by_identity.into_values().collect();
    runs.sort_by(|a, b| a.0.cmp(&b.0));
    (runs.into_iter().map(|(_, r)| r).collect(), warnings)
}

fn collect_json_files(dir: &Path, files: &mut Vec<PathBuf>, warnings: &mut Vec<Warning>) {
    let entries = match std::fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) => {
            warnings.push(Warning { path: dir.to_path_buf(), problem: Problem::Unreadable(e.to_string()) });
            return;
        }
    };
    for entry in entries {
        let entry = match entry {
            Ok(entry) => entry,
            Err(e) => {
                warnings.push(Warning { path: dir.to_path_buf(), problem: Problem::Unreadable(e.to_string()) });
                continue;
            }
        };
        let path = entry.path();
        let is_dir = entry.file_type().map(|t| t.is_dir()).unwrap_or(false) || path.is_dir();
        if is_dir {
            collect_json_files(&path, files, warnings);
        } else if path.extension().is_some_and(|e| e == "json") {
            files.push(path);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels() {
        let l = |k: Option<&str>, m: &str, s| RowKey::new(k, m, s).label();
        assert_eq!(l(Some("mvp"), "vit-b16", Strategy::Finetune), "MVP Finetuned");
        assert_eq!(l(Some("mvp"), "vit-b16+coin", Strategy::Finetune), "MVP Finetuned + CoIn");
        assert_eq!(l(Some("vip"), "resnet50", Strategy::Frozen), "VIP Frozen");
        assert_eq!(l(Some("vc1"), "vit-l14+coin", Strategy::Finetune), "VC-1 ViT-L Finetuned + CoIn");
        assert_eq!(l(Some("clip"), "vit-b16+adaptformer64", Strategy::Peft), "CLIP PEFT + AdaptFormer-64");
        assert_eq!(l(None, "vit-ti16", Strategy::Finetune), "Random-init ViT-Ti Finetuned");
        assert_eq!(
            RowKey::new(Some("vc1"), "vit-b16+coin-f2", Strategy::Finetune).slug(),
            "vc-1-finetuned-coin-f2-only"
        );
    }
}
