//! The sweep file (`envs/sweeps/*.json`, schema `coinbench.sweep/1`): a grid of
//! rows (model, weights, strategies) × tasks × seeds under a preset, the resources
//! each run needs, and how often a failed run is tried again. Expanding it gives
//! the runs in a fixed order, each known by the hash of its full config.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use anyhow::{bail, Context, Result};
use coinbench_report::Strategy;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

pub const SWEEP_SCHEMA: &str = "coinbench.sweep/1";

/// The grid as the file states it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SweepSpec {
    pub schema: String,
    /// The sweep's directory under `results/sweeps/`.
    pub name: String,
    #[serde(default)]
    pub about: String,
    pub preset: String,
    /// Task ids, or `["all"]` for every task under `envs/`.
    pub tasks: Vec<String>,
    /// Default: the preset's seeds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seeds: Option<Vec<u64>>,
    /// Named weight sources, e.g. `"mvp": "mvp:${COINBENCH_WEIGHTS}/mvp.pth"`; rows name them.
    #[serde(default)]
    pub weights: BTreeMap<String, String>,
    pub rows: Vec<RowSpec>,
    pub resources: Resources,
    /// A failed run is tried again up to this many times.
    #[serde(default = "default_retries")]
    pub retries: u32,
}

fn default_retries() -> u32 {
    2
}

fn no_weights() -> String {
    "none".into()
}

/// One model with its weights, under one or more strategies (one table row each).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RowSpec {
    /// A model id, e.g. `vit-b16+coin`.
    pub model: String,
    /// A name from the sweep's `weights`, or `none` (random initialisation).
    #[serde(default = "no_weights")]
    pub weights: String,
    pub strategies: Vec<Strategy>,
    /// This row's preset, where it is not the sweep's (the finetuning-strategy ablation).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preset: Option<String>,
}

/// What one run needs from the machine or the cluster.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Resources {
    /// GPUs per run (`--gres=gpu:N`); 0 for CPU runs.
    pub gpus: u32,
    /// `--cpus-per-task`; also the run's torch threads, under either launcher.
    pub cpus_per_task: u32,
    /// `--mem`, e.g. `64G`.
    pub mem: String,
    /// `--time`, e.g. `12:00:00`.
    pub time: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub partition: Option<String>,
    /// Replaces `gpu:N` as the `--gres` value, e.g. `gpu:a100:1`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gres: Option<String>,
    /// Array tasks running at once (`--array=…%N`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_parallel: Option<u32>,
    /// Further sbatch options, one per `#SBATCH` line, e.g. `--account=lab`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub sbatch: Vec<String>,
}

/// What the sweep needs to know from the rest of the harness (presets, models,
/// tasks); the command line supplies it, so this crate links no training code.
pub trait Catalogue {
    /// The preset's full settings, as JSON: part of every run's identity.
    fn preset(&self, name: &str) -> Result<serde_json::Value>;
    /// Fails with the reason when `model` cannot be built with `weights`.
    fn check_model(&self, model: &str, weights: &str) -> Result<()>;
    /// Fails with the reason when `task` is not a task.
    fn check_task(&self, task: &str) -> Result<()>;
    /// Every task id, in the order of the paper's tables.
    fn all_tasks(&self) -> Result<Vec<String>>;
}

/// Everything that defines one run; its hash is the run's id.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunConfig {
    pub task: String,
    pub model: String,
    /// The `--weights` argument, environment variables expanded.
    pub weights: String,
    pub strategy: Strategy,
    pub seed: u64,
    pub preset: String,
    /// The preset's settings as the trainer resolves them: a preset whose code or
    /// file changes gives new runs rather than reusing the old results.
    pub preset_settings: serde_json::Value,
}

impl RunConfig {
    /// The first 16 hex digits of the SHA-256 of the config as canonical JSON
    /// (object keys sorted, no whitespace).
    pub fn id(&self) -> String {
        let value = serde_json::to_value(self).expect("a run config serialises");
        let digest = Sha256::digest(canonical_json(&value).as_bytes());
        hex::encode(digest)[..16].to_string()
    }

    /// The `coinbench train` arguments that perform this run.
    pub fn train_args(&self) -> Vec<String> {
        [
            "train",
            &self.task,
            "--preset",
            &self.preset,
            "--model",
            &self.model,
            "--strategy",
            self.strategy.name(),
            "--weights",
            &self.weights,
            "--seed",
            &self.seed.to_string(),
            // The sweep's own record decides what is finished: a result left by a
            // run outside the sweep (other weights file, same row) is not adopted.
            "--force",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    }
}

/// One run of the sweep: its place in the expansion (the array index), id and config.
#[derive(Debug, Clone, PartialEq)]
pub struct Run {
    pub index: usize,
    pub id: String,
    /// The row's weights name in the sweep file (`mvp`, `none`), for display.
    pub weights_name: String,
    pub config: RunConfig,
}

impl Run {
    /// `task model weights strategy seed`, for listings.
    pub fn describe(&self) -> String {
        let c = &self.config;
        format!("{} {} {} {} seed {} [{}]", c.task, c.model, self.weights_name, c.strategy, c.seed, c.preset)
    }
}

impl SweepSpec {
    /// Reads and checks a sweep file; errors name the file and the field.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| {
            format!("cannot read the sweep file {} (the shipped ones are envs/sweeps/*.json)", path.display())
        })?;
        let spec: SweepSpec = serde_json::from_str(&text)
            .with_context(|| format!("{} is not a valid sweep file ({SWEEP_SCHEMA})", path.display()))?;
        spec.check().with_context(|| format!("in {}", path.display()))?;
        Ok(spec)
    }

    fn check(&self) -> Result<()> {
        if self.schema != SWEEP_SCHEMA {
            bail!("schema `{}`, this coinbench reads `{SWEEP_SCHEMA}`", self.schema);
        }
        let name_ok = !self.name.is_empty()
            && self.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
        if !name_ok {
            bail!("`name` must be letters, digits, `-` or `_` (it names a directory), not `{}`", self.name);
        }
        if self.tasks.is_empty() || self.rows.is_empty() {
            bail!("`tasks` and `rows` must each name at least one entry");
        }
        if self.seeds.as_ref().is_some_and(|s| s.is_empty()) {
            bail!("`seeds` is empty; leave it out to use the preset's seeds");
        }
        for (i, row) in self.rows.iter().enumerate() {
            if row.strategies.is_empty() {
                bail!("row {i} ({}) has no strategies", row.model);
            }
            if row.weights != "none" && !self.weights.contains_key(&row.weights) {
                bail!(
                    "row {i} ({}) uses weights `{}`, which `weights` does not name (it names: {}; or use `none`)",
                    row.model,
                    row.weights,
                    self.weights.keys().cloned().collect::<Vec<_>>().join(", ")
                );
            }
        }
        let r = &self.resources;
        if r.cpus_per_task == 0 {
            bail!("`resources.cpus_per_task` must be at least 1");
        }
        if r.mem.trim().is_empty() || r.time.trim().is_empty() {
            bail!("`resources.mem` and `resources.time` are needed (e.g. \"64G\", \"12:00:00\")");
        }
        Ok(())
    }

    /// The spec with every `${VAR}` in its weights replaced by the variable's value:
    /// what a submission freezes, so array tasks do not depend on their environment.
    pub fn with_env_expanded(&self) -> Result<SweepSpec> {
        let mut spec = self.clone();
        for (name, value) in spec.weights.iter_mut() {
            *value = expand_env(value).with_context(|| format!("weights `{name}`"))?;
        }
        Ok(spec)
    }

    /// Every run, in a fixed order: rows × strategies × tasks × seeds.
    pub fn expand(&self, catalogue: &dyn Catalogue) -> Result<Vec<Run>> {
        let spec = self.with_env_expanded()?;
        let tasks = if spec.tasks.iter().any(|t| t == "all") {
            anyhow::ensure!(spec.tasks.len() == 1, "`tasks`: `all` stands alone");
            catalogue.all_tasks()?
        } else {
            for task in &spec.tasks {
                catalogue.check_task(task).with_context(|| format!("`tasks`: {task}"))?;
            }
            spec.tasks.clone()
        };
        let mut presets: BTreeMap<String, serde_json::Value> = BTreeMap::new();
        let mut runs = Vec::new();
        let mut seen = BTreeSet::new();
        for (i, row) in spec.rows.iter().enumerate() {
            let preset = row.preset.clone().unwrap_or_else(|| spec.preset.clone());
            if !presets.contains_key(&preset) {
                let settings = catalogue.preset(&preset).with_context(|| format!("row {i}: preset `{preset}`"))?;
                presets.insert(preset.clone(), settings);
            }
            let settings = &presets[&preset];
            let weights = match row.weights.as_str() {
                "none" => "none".to_string(),
                name => spec.weights[name].clone(),
            };
            catalogue
                .check_model(&row.model, &weights)
                .with_context(|| format!("row {i}: model `{}` with weights `{}`", row.model, row.weights))?;
            let seeds = match &spec.seeds {
                Some(seeds) => seeds.clone(),
                None => serde_json::from_value(settings.get("seeds").cloned().unwrap_or_default())
                    .with_context(|| format!("preset `{preset}` names no seeds; give `seeds` in the sweep file"))?,
            };
            for &strategy in &row.strategies {
                for task in &tasks {
                    for &seed in &seeds {
                        let config = RunConfig {
                            task: task.clone(),
                            model: row.model.clone(),
                            weights: weights.clone(),
                            strategy,
                            seed,
                            preset: preset.clone(),
                            preset_settings: settings.clone(),
                        };
                        let id = config.id();
                        if !seen.insert(id.clone()) {
                            bail!("row {i} repeats a run of an earlier row: {task} {} {strategy} seed {seed}", row.model);
                        }
                        runs.push(Run { index: runs.len(), id, weights_name: row.weights.clone(), config });
                    }
                }
            }
        }
        Ok(runs)
    }
}

/// Replaces each `${NAME}` with the environment variable's value; an unset one is an error.
pub fn expand_env(text: &str) -> Result<String> {
    let mut out = String::new();
    let mut rest = text;
    while let Some(start) = rest.find("${") {
        out.push_str(&rest[..start]);
        let after = &rest[start + 2..];
        let end = after.find('}').with_context(|| format!("`{text}` has a `${{` without its `}}`"))?;
        let name = &after[..end];
        let value = std::env::var(name).map_err(|_| {
            anyhow::anyhow!(
                "`{text}` uses ${{{name}}}, which is not set: set it (e.g. to the directory holding the \
                 pretrained checkpoints) before running the sweep"
            )
        })?;
        out.push_str(&value);
        rest = &after[end + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// JSON with object keys sorted at every level and no whitespace: the same config
/// gives the same text whatever order its fields were written in.
pub fn canonical_json(value: &serde_json::Value) -> String {
    use serde_json::Value;
    match value {
        Value::Object(map) => {
            let sorted: BTreeMap<&String, &Value> = map.iter().collect();
            let fields: Vec<String> = sorted
                .into_iter()
                .map(|(k, v)| format!("{}:{}", Value::String(k.clone()), canonical_json(v)))
                .collect();
            format!("{{{}}}", fields.join(","))
        }
        Value::Array(items) => format!("[{}]", items.iter().map(canonical_json).collect::<Vec<_>>().join(",")),
        other => other.to_string(),
    }
}
