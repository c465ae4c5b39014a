//! Task specs: one declarative JSON file per task under `envs/`, the single source
//! of every per-task value (simulator id, camera, horizon, proprio, metric, ...).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::paths;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Domain {
    Adroit,
    Metaworld,
    Dmc,
}

impl Domain {
    pub fn name(self) -> &'static str {
        match self {
            Domain::Adroit => "adroit",
            Domain::Metaworld => "metaworld",
            Domain::Dmc => "dmc",
        }
    }
}

/// How a task is scored, as its spec and its result files name it.
pub use coinbench_report::schema::Metric;

/// When an episode counts as a success.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum SuccessRule {
    /// The goal is achieved on more than `more_than` steps (Adroit).
    GoalSteps { more_than: usize },
    /// `info['success']` at the final step (MetaWorld).
    FinalStep,
    /// Scored by return, not success (DMC).
    None,
}

impl SuccessRule {
    /// Whether an episode with these per-step success flags counts as a success.
    pub fn episode_succeeded(self, successes: &[bool]) -> bool {
        match self {
            SuccessRule::GoalSteps { more_than } => successes.iter().filter(|&&s| s).count() > more_than,
            SuccessRule::FinalStep => successes.last().copied().unwrap_or(false),
            SuccessRule::None => false,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Proprio {
    /// `hand_qpos` (Adroit), `obs_prefix` (MetaWorld) or `none` (DMC).
    pub source: String,
    pub dim: usize,
}

/// A camera given by name (Adroit, MetaWorld) or by index (DMC).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Camera {
    Index(i64),
    Name(String),
}

impl std::fmt::Display for Camera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Camera::Index(i) => write!(f, "{i}"),
            Camera::Name(n) => f.write_str(n),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskSpec {
    pub schema: String,
    /// Position in the paper's tables.
    pub order: usize,
    pub id: String,
    pub paper_name: String,
    pub domain: Domain,
    pub simulator: String,
    pub env_id: String,
    pub camera: Camera,
    /// Corner cameras of MetaWorld look at the scene upside down.
    pub rotate_180: bool,
    /// Policy steps per episode.
    pub horizon: usize,
    /// Simulator steps per policy step; their rewards are summed.
    pub action_repeat: usize,
    pub action_dim: usize,
    pub proprio: Proprio,
    pub metric: Metric,
    pub success_rule: SuccessRule,
    /// Returns are divided by this and multiplied by 100 (DMC: 1000).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub return_scale: Option<f64>,
    pub eval_episodes: usize,
    pub demos: usize,
    /// Which expert makes this task's demonstrations: a scripted one (`metaworld-scripted`,
    /// `reacher-scripted`, ...) or `sac`, a state-based policy trained by `coinbench experts train`.
    pub expert: String,
    /// How a learned expert is trained (only for `expert: "sac"`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub expert_training: Option<ExpertTraining>,
}

/// The recipe of a learned expert: enough to retrain it reproducibly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExpertTraining {
    /// Environment steps (policy steps, after action repeat).
    pub steps: usize,
    pub seed: u64,
    /// The learner's settings that differ from its defaults (`SacConfig`), e.g. `{"n_step": 3}`.
    #[serde(default, skip_serializing_if = "serde_json::Map::is_empty")]
    pub sac: serde_json::Map<String, serde_json::Value>,
}

pub const SPEC_SCHEMA: &str = "coinbench.task/1";

#[derive(Debug, thiserror::Error)]
pub enum SpecError {
    #[error("unknown task `{given}`; valid tasks: {}", valid.join(", "))]
    UnknownTask { given: String, valid: Vec<String> },
    #[error("task spec {path}: {message}")]
    Invalid { path: String, message: String },
}

impl TaskSpec {
    /// The spec of task `id`, from `envs/ID.json`.
    pub fn load(id: &str) -> Result<TaskSpec, SpecError> {
        let path = paths::envs_dir().join(format!("{id}.json"));
        if !path.is_file() {
            let valid = all_tasks()?.into_iter().map(|t| t.id).collect();
            return Err(SpecError::UnknownTask { given: id.to_string(), valid });
        }
        Self::load_file(&path)
    }

    pub fn load_file(path: &Path) -> Result<TaskSpec, SpecError> {
        let invalid = |message: String| SpecError::Invalid { path: path.display().to_string(), message };
        let text = std::fs::read_to_string(path).map_err(|e| invalid(e.to_string()))?;
        let spec: TaskSpec = serde_json::from_str(&text).map_err(|e| invalid(e.to_string()))?;
        if spec.schema != SPEC_SCHEMA {
            return Err(invalid(format!("schema `{}`, expected `{SPEC_SCHEMA}`", spec.schema)));
        }
        let stem = path.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
        if stem != spec.id {
            return Err(invalid(format!("file name says `{stem}` but id is `{}`", spec.id)));
        }
        Ok(spec)
    }

    /// The task's score of one episode, in %: success (0 or 100) or normalised return.
    pub fn episode_score(&self, total_return: f64, successes: &[bool]) -> f64 {
        match self.metric {
            Metric::Success => {
                if self.episode_succeeded(successes) {
                    100.0
                } else {
                    0.0
                }
            }
            Metric::NormalizedReturn => total_return / self.return_scale.unwrap_or(1000.0) * 100.0,
        }
    }

    /// Whether an episode with these per-step success flags counts as a success.
    pub fn episode_succeeded(&self, successes: &[bool]) -> bool {
        self.success_rule.episode_succeeded(successes)
    }

    /// The spec as the JSON object the Python adapters take.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a task spec always serialises")
    }
}

/// All task specs under `envs/`, in the order of the paper's tables.
pub fn all_tasks() -> Result<Vec<TaskSpec>, SpecError> {
    let dir = paths::envs_dir();
    let entries = std::fs::read_dir(&dir).map_err(|e| SpecError::Invalid {
        path: dir.display().to_string(),
        message: format!("{e}; run from a coinbench checkout or set COINBENCH_ROOT"),
    })?;
    let mut specs = Vec::new();
    for entry in entries.flatten() {
        let path = entry.path();
        if path.extension().is_some_and(|e| e == "json") {
            specs.push(TaskSpec::load_file(&path)?);
        }
    }
    specs.sort_by_key(|s| s.order);
    Ok(specs)
}
