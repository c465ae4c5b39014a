//! The sweep file (`envs/sweeps/*.json`, schema `coinbench.sweep/1`): a grid of
//! rows (model, weights, strategies) × tasks × seeds under a preset, the resources
//! each run needs, and how often a failed run is tried again. Expanding it gives
//! the runs in a fixed order, each known by the hash of its full config.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use anyhow::{bail, Context, Result};
use coinbench_core::Strategy;
/// The kind a `--weights` argument records (`None`: random init or not parseable; the
/// check of each row's model and weights reports the latter).
fn weights_kind(arg: &str) -> Option<&'static str> {
    coinbench_core::Weights::parse(arg).ok().and_then(|w| w.kind())
}
use coinbench_report::RowKey;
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

/// One run of a sweep grid: what `coinbench train` is given; its hash is the run's id in the registry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GridRun {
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

impl GridRun {
    /// The first 16 hex digits of the SHA-256 of the config as canonical JSON
    /// (object keys sorted, no whitespace).
    pub fn id(&self) -> String {
        let value = serde_json::to_value(self).expect("a run config serialises");
        let digest = Sha256::digest(canonical_json(&value).as_bytes());
        hex::encode(digest)[..16].to_string()
    }

    /// Where the trainer writes this run's result, relative to `results/runs/`
    /// (`RunResult::path_in`): preset, task, table row and seed.
    pub fn result_slot(&self) -> String {
        let row = RowKey::new(weights_kind(&self.weights), &self.model, self.strategy);
        let slot = coinbench_core::paths::run_slot(&self.preset, &self.task, &row.slug(), self.seed);
        slot.with_extension("json").to_string_lossy().into_owned()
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
    pub config: GridRun,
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
        let name_ok =
            !self.name.is_empty() && self.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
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
        let mut slots: BTreeMap<String, usize> = BTreeMap::new();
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
                        let config = GridRun {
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
                            bail!(
                                "row {i} repeats a run of an earlier row: {task} {} {strategy} seed {seed}",
                                row.model
                            );
                        }
                        // Two runs with one result file would overwrite each other's results.
                        let slot = config.result_slot();
                        if let Some(other) = slots.insert(slot.clone(), i) {
                            bail!(
                                "rows {other} and {i} both write {slot}: weights of one kind ({}) for one model \
                                 and strategy make one table row; run them under different presets or sweeps",
                                weights_kind(&weights).unwrap_or("none")
                            );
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

#[cfg(test)]
mod tests {
    use super::*;
    use coinbench_report::tasks::{known_task, known_tasks};

    /// The protocol's tasks and presets that are plain JSON, for checking the grid logic.
    struct Known;
    impl Catalogue for Known {
        fn preset(&self, name: &str) -> Result<serde_json::Value> {
            Ok(serde_json::json!({ "name": name, "seeds": [100, 200, 300], "epochs": 100 }))
        }
        fn check_model(&self, _model: &str, _weights: &str) -> Result<()> {
            Ok(())
        }
        fn check_task(&self, task: &str) -> Result<()> {
            known_task(task).map(|_| ()).with_context(|| format!("unknown task `{task}`"))
        }
        fn all_tasks(&self) -> Result<Vec<String>> {
            Ok(known_tasks().iter().map(|t| t.id.clone()).collect())
        }
    }

    fn spec(text: &str) -> SweepSpec {
        let spec: SweepSpec = serde_json::from_str(text).unwrap();
        spec.check().unwrap();
        spec
    }

    const GRID: &str = r#"{
        "schema": "coinbench.sweep/1", "name": "grid", "preset": "paper", "tasks": ["all"],
        "weights": {"mvp": "mvp:/w/mvp.pth"},
        "rows": [
            {"model": "vit-b16", "weights": "mvp", "strategies": ["frozen", "finetune"]},
            {"model": "vit-b16+coin", "weights": "mvp", "strategies": ["finetune"], "preset": "paper-ft-wd"}
        ],
        "resources": {"gpus": 1, "cpus_per_task": 8, "mem": "64G", "time": "24:00:00"}
    }"#;

    #[test]
    fn the_grid_expands_rows_strategies_tasks_seeds_in_order() {
        let runs = spec(GRID).expand(&Known).unwrap();
        assert_eq!(runs.len(), 3 * 12 * 3, "seeds default to the preset's");
        assert_eq!(runs.iter().map(|r| r.index).collect::<Vec<_>>(), (0..runs.len()).collect::<Vec<_>>());
        let first = &runs[0].config;
        assert_eq!((first.task.as_str(), first.strategy, first.seed), ("adroit-pen", Strategy::Frozen, 100));
        assert_eq!(runs[1].config.seed, 200);
        assert_eq!(runs[3].config.task, "adroit-relocate");
        assert_eq!(runs[36].config.strategy, Strategy::Finetune);
        assert_eq!(runs[72].config.preset, "paper-ft-wd");
        assert_eq!(first.weights, "mvp:/w/mvp.pth");
        let ids: BTreeSet<&str> = runs.iter().map(|r| r.id.as_str()).collect();
        assert_eq!(ids.len(), runs.len(), "every run has its own id");
    }

    #[test]
    fn a_run_id_is_the_hash_of_its_config_and_nothing_else() {
        let runs = spec(GRID).expand(&Known).unwrap();
        let config = runs[0].config.clone();
        assert_eq!(config.id(), runs[0].id);
        assert_eq!(config.id().len(), 16);
        // The same config written in another key order hashes the same.
        let value = serde_json::to_value(&config).unwrap();
        let mut reversed = serde_json::Map::new();
        for (k, v) in value.as_object().unwrap().iter().rev() {
            reversed.insert(k.clone(), v.clone());
        }
        assert_eq!(canonical_json(&value), canonical_json(&serde_json::Value::Object(reversed)));
        // Any field, the preset's settings included, changes it.
        let mut other = config.clone();
        other.seed = 101;
        assert_ne!(other.id(), config.id());
        let mut other = config.clone();
        other.preset_settings["epochs"] = 99.into();
        assert_ne!(other.id(), config.id());
        let mut other = config.clone();
        other.weights = "mvp:/elsewhere/mvp.pth".into();
        assert_ne!(other.id(), config.id());
    }

    #[test]
    fn the_result_slot_is_where_the_trainer_writes_the_result() {
        use coinbench_core::Metric;
        use coinbench_report::{RunResult, WeightsRecord};
        for (model, weights, strategy) in [
            ("vit-b16+coin", "mvp:/w/mvp.pth", Strategy::Finetune),
            ("resnet50", "vip:/w/vip.pt", Strategy::Frozen),
            ("vit-ti16", "none", Strategy::Frozen),
            ("vit-b16", "/w/own.safetensors", Strategy::Peft),
        ] {
            let config = GridRun {
                task: "adroit-pen".into(),
                model: model.into(),
                weights: weights.into(),
                strategy,
                seed: 200,
                preset: "paper".into(),
                preset_settings: serde_json::Value::Null,
            };
            let recorded =
                weights_kind(weights).map(|kind| WeightsRecord { kind: kind.into(), path: "p".into(), sha256: None });
            let result = RunResult::new(
                "adroit-pen",
                coinbench_core::Domain::Adroit,
                Metric::Success,
                model,
                recorded,
                strategy,
                "paper",
                200,
                serde_json::Value::Null,
            );
            assert_eq!(Path::new(&config.result_slot()), result.path_in(Path::new("")), "{model} {weights}");
        }
    }

    #[test]
    fn bad_grids_name_the_problem() {
        let err = |text: &str| {
            let spec: SweepSpec = serde_json::from_str(text).unwrap();
            format!("{:#}", spec.check().and_then(|_| spec.expand(&Known).map(|_| ())).unwrap_err())
        };
        let repeated =
            GRID.replace(r#""preset": "paper-ft-wd""#, r#""preset": "paper""#).replace("vit-b16+coin", "vit-b16");
        assert!(err(&repeated).contains("repeats a run of an earlier row"), "{}", err(&repeated));
        let unnamed = GRID.replace(
            r#""weights": "mvp", "strategies": ["finetune"]"#,
            r#""weights": "vc1", "strategies": ["finetune"]"#,
        );
        assert!(err(&unnamed).contains("uses weights `vc1`, which `weights` does not name"), "{}", err(&unnamed));
        let task = GRID.replace(r#"["all"]"#, r#"["adroit-door"]"#);
        assert!(err(&task).contains("unknown task `adroit-door`"), "{}", err(&task));
        // Two files of one kind (mvp) for one model and strategy: one table row, one result file.
        let same_row = r#"{
            "schema": "coinbench.sweep/1", "name": "grid", "preset": "paper", "tasks": ["adroit-pen"], "seeds": [100],
            "weights": {"mvp": "mvp:/w/mvp.pth", "mvp-other": "mvp:/v/mvp.pth"},
            "rows": [
                {"model": "vit-b16", "weights": "mvp", "strategies": ["finetune"]},
                {"model": "vit-b16", "weights": "mvp-other", "strategies": ["finetune"]}
            ],
            "resources": {"gpus": 0, "cpus_per_task": 1, "mem": "1G", "time": "1:00:00"}
        }"#;
        assert!(
            err(same_row).contains("rows 0 and 1 both write paper/adroit-pen/mvp-finetuned/seed100.json"),
            "{}",
            err(same_row)
        );
        let name = GRID.replace(r#""name": "grid""#, r#""name": "a/b""#);
        assert!(err(&name).contains("names a directory"), "{}", err(&name));
    }

    #[test]
    fn environment_variables_expand_and_an_unset_one_is_named() {
        // SAFETY: only this test reads or writes these variables.
        unsafe { std::env::set_var("COINBENCH_SWEEP_TEST_DIR", "/ckpt") };
        assert_eq!(expand_env("mvp:${COINBENCH_SWEEP_TEST_DIR}/mvp.pth").unwrap(), "mvp:/ckpt/mvp.pth");
        assert_eq!(expand_env("none").unwrap(), "none");
        let err = expand_env("vc1:${COINBENCH_SWEEP_TEST_UNSET}/vc1.pth").unwrap_err().to_string();
        assert!(err.contains("${COINBENCH_SWEEP_TEST_UNSET}, which is not set"), "{err}");
        assert!(expand_env("${OPEN").is_err());
    }
}
