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
    /// Named weight sources, e.g. `"vc1": "vc1-vit-b16"` (a weights registry name) or
    /// `"mine": "mvp:${COINBENCH_WEIGHTS}/mvp.pth"`; rows name them.
    #[serde(default)]
    pub weights: BTreeMap<String, String>,
    pub rows: Vec<RowSpec>,
    /// Settings swept as axes of the grid: each key a preset setting as `--set` names it
    /// (`policy_lr`, `render.shadows`), each value the list of values to run, e.g.
    /// `{"policy_lr": [1e-3, 1e-4]}`. Every combination runs under the preset with those
    /// overrides, whose results are filed under `<preset>+<hash>` as `train --set` files them.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub set: BTreeMap<String, Vec<serde_json::Value>>,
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
    /// The preset's full settings with the `KEY=VALUE` overrides applied, as JSON: part of
    /// every run's identity. Its `name` is the one the run's results are filed under.
    fn preset(&self, name: &str, overrides: &[String]) -> Result<serde_json::Value>;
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
    /// `KEY=VALUE` overrides of the preset (one combination of the sweep's `set` axes).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub set: Vec<String>,
    /// The preset's settings as the trainer resolves them (overrides applied): a preset
    /// whose code or file changes gives new runs rather than reusing the old results.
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
        let slot = coinbench_core::paths::run_slot(self.results_preset(), &self.task, &row.slug(), self.seed);
        slot.with_extension("json").to_string_lossy().into_owned()
    }

    /// The preset name the run's results are filed under: the preset's own, or with
    /// overrides `<preset>+<hash>`, as the catalogue resolved it.
    pub fn results_preset(&self) -> &str {
        self.preset_settings.get("name").and_then(|n| n.as_str()).unwrap_or(&self.preset)
    }

    /// The `coinbench train` arguments that perform this run on `device` (`cpu`, or
    /// `cuda:0` of the GPUs its launcher gave it: [`crate::device::SweepDevice::run_device`]).
    pub fn train_args(&self, device: &str) -> Vec<String> {
        let overrides = self.set.iter().flat_map(|item| ["--set".to_string(), item.clone()]);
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
            // The sweep's registry decides what is finished: a result left in the slot
            // by a run outside the sweep (another weights file, same row) is redone, and
            // only results that cannot differ are adopted (`Registry::adopted`).
            "--force",
            "--device",
            device,
        ]
        .iter()
        .map(|s| s.to_string())
        .chain(overrides)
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
        let set = if c.set.is_empty() { String::new() } else { format!(" --set {}", c.set.join(" --set ")) };
        format!("{} {} {} {} seed {} [{}{set}]", c.task, c.model, self.weights_name, c.strategy, c.seed, c.preset)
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
        if let Some((key, _)) = self.set.iter().find(|(_, values)| values.is_empty()) {
            bail!("`set.{key}` lists no values; give at least one, or leave the key out");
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

    /// The spec with `--set KEY=VALUE` overrides for every run: each becomes an axis of
    /// one value (replacing an axis of that key), and the sweep's name gains the
    /// overrides' hash (`<name>+<hash>`) so that its record is its own.
    pub fn with_overrides(&self, overrides: &[String]) -> Result<SweepSpec> {
        if overrides.is_empty() {
            return Ok(self.clone());
        }
        let mut spec = self.clone();
        for item in overrides {
            let (key, value) = coinbench_core::overrides::parse(item)?;
            spec.set.insert(key, vec![value]);
        }
        let digest = coinbench_core::files::sha256_hex(overrides.join("\n").as_bytes());
        spec.name = format!("{}+{}", self.name, &digest[..8]);
        Ok(spec)
    }

    /// Every combination of the `set` axes as `KEY=VALUE` overrides, in key order and
    /// then value order; one empty combination where nothing is swept.
    fn set_combinations(&self) -> Vec<Vec<String>> {
        let mut combinations = vec![Vec::new()];
        for (key, values) in &self.set {
            combinations = combinations
                .iter()
                .flat_map(|done| {
                    values.iter().map(move |value| {
                        let mut next = done.clone();
                        next.push(coinbench_core::overrides::format(key, value));
                        next
                    })
                })
                .collect();
        }
        combinations
    }

    fn tasks(&self, catalogue: &dyn Catalogue) -> Result<Vec<String>> {
        if self.tasks.iter().any(|t| t == "all") {
            anyhow::ensure!(self.tasks.len() == 1, "`tasks`: `all` stands alone");
            return catalogue.all_tasks();
        }
        for task in &self.tasks {
            catalogue.check_task(task).with_context(|| format!("`tasks`: {task}"))?;
        }
        Ok(self.tasks.clone())
    }

    /// Every run, in a fixed order: rows × strategies × `set` combinations × tasks × seeds.
    pub fn expand(&self, catalogue: &dyn Catalogue) -> Result<Vec<Run>> {
        let spec = self.with_env_expanded()?;
        let tasks = spec.tasks(catalogue)?;
        let combinations = spec.set_combinations();
        let mut presets: BTreeMap<(String, Vec<String>), serde_json::Value> = BTreeMap::new();
        let mut grid = Vec::new();
        for (i, row) in spec.rows.iter().enumerate() {
            let preset = row.preset.clone().unwrap_or_else(|| spec.preset.clone());
            let weights = match row.weights.as_str() {
                "none" => "none".to_string(),
                name => spec.weights[name].clone(),
            };
            catalogue
                .check_model(&row.model, &weights)
                .with_context(|| format!("row {i}: model `{}` with weights `{}`", row.model, row.weights))?;
            for &strategy in &row.strategies {
                for set in &combinations {
                    let key = (preset.clone(), set.clone());
                    if !presets.contains_key(&key) {
                        let settings = catalogue
                            .preset(&preset, set)
                            .with_context(|| format!("row {i}: preset `{preset}` {}", set.join(" ")))?;
                        presets.insert(key.clone(), settings);
                    }
                    let settings = &presets[&key];
                    let seeds = spec.seeds_of(&preset, settings)?;
                    for task in &tasks {
                        for &seed in &seeds {
                            let config = GridRun {
                                task: task.clone(),
                                model: row.model.clone(),
                                weights: weights.clone(),
                                strategy,
                                seed,
                                preset: preset.clone(),
                                set: set.clone(),
                                preset_settings: settings.clone(),
                            };
                            grid.push((i, row.weights.clone(), config));
                        }
                    }
                }
            }
        }
        number_runs(grid)
    }

    fn seeds_of(&self, preset: &str, settings: &serde_json::Value) -> Result<Vec<u64>> {
        match &self.seeds {
            Some(seeds) => Ok(seeds.clone()),
            None => serde_json::from_value(settings.get("seeds").cloned().unwrap_or_default())
                .with_context(|| format!("preset `{preset}` names no seeds; give `seeds` in the sweep file")),
        }
    }
}

/// The grid's runs (row index, weights name, config) numbered in order, refusing two
/// runs of one config or two runs writing one result file.
fn number_runs(grid: Vec<(usize, String, GridRun)>) -> Result<Vec<Run>> {
    let mut seen = BTreeSet::new();
    let mut slots: BTreeMap<String, usize> = BTreeMap::new();
    let mut runs = Vec::new();
    for (i, weights_name, config) in grid {
        let id = config.id();
        let (task, seed, strategy) = (&config.task, config.seed, config.strategy);
        if !seen.insert(id.clone()) {
            bail!("row {i} repeats a run of an earlier row: {task} {} {strategy} seed {seed}", config.model);
        }
        // Two runs with one result file would overwrite each other's results.
        let slot = config.result_slot();
        if let Some(other) = slots.insert(slot.clone(), i) {
            bail!(
                "rows {other} and {i} both write {slot}: weights of one kind ({}) for one model \
                 and strategy make one table row; run them under different presets or sweeps",
                weights_kind(&config.weights).unwrap_or("none")
            );
        }
        runs.push(Run { index: runs.len(), id, weights_name, config });
    }
    Ok(runs)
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
        fn preset(&self, name: &str, overrides: &[String]) -> Result<serde_json::Value> {
            // Named as the harness names a preset with overrides: its own name where there are none.
            let name = if overrides.is_empty() { name.to_string() } else { format!("{name}+{}", overrides.join(",")) };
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

        // A golden id: `sweep resume` and run adoption find earlier runs by id, so a change
        // of the fields, their serialisation, the canonical form or the hash orphans every
        // registry. The text below is the canonical form written out by hand; the id is the
        // first 16 hex digits of its SHA-256, computed once with Python's hashlib (and equal
        // to what this code gave when the pin was set). Change them only on purpose.
        let golden = GridRun {
            task: "adroit-pen".into(),
            model: "vit-b16+coin".into(),
            weights: "mvp:/w/mvp.pth".into(),
            strategy: Strategy::Finetune,
            seed: 200,
            preset: "paper".into(),
            set: vec!["policy_lr=0.001".into()],
            preset_settings: serde_json::json!({
                "name": "paper+1a2b3c4d", "render": {"width": 256, "shadows": true}, "epochs": 100, "policy_lr": 0.001
            }),
        };
        let sorted = concat!(
            r#"{"model":"vit-b16+coin","preset":"paper","#,
            r#""preset_settings":{"epochs":100,"name":"paper+1a2b3c4d","policy_lr":0.001,"#,
            r#""render":{"shadows":true,"width":256}},"#,
            r#""seed":200,"set":["policy_lr=0.001"],"strategy":"finetune","#,
            r#""task":"adroit-pen","weights":"mvp:/w/mvp.pth"}"#
        );
        assert_eq!(canonical_json(&serde_json::to_value(&golden).unwrap()), sorted);
        assert_eq!(golden.id(), "39d7bcb0293ead5f", "run ids changed: earlier sweeps would not be found");
        // The same config written with its keys out of order, at every level and with
        // whitespace, gives the same text and id. (serde_json's map sorts keys as it is built
        // unless its `preserve_order` feature is on, so this guards the day it is.)
        let unsorted = r#"{ "weights": "mvp:/w/mvp.pth", "task": "adroit-pen", "strategy": "finetune",
            "set": ["policy_lr=0.001"], "seed": 200,
            "preset_settings": {"render": {"width": 256, "shadows": true}, "policy_lr": 0.001,
                                "name": "paper+1a2b3c4d", "epochs": 100},
            "preset": "paper", "model": "vit-b16+coin" }"#;
        let unsorted: serde_json::Value = serde_json::from_str(unsorted).unwrap();
        assert_eq!(canonical_json(&unsorted), sorted);
        assert_eq!(serde_json::from_value::<GridRun>(unsorted).unwrap().id(), golden.id());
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
                set: vec![],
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
    fn set_axes_multiply_the_grid_and_each_combination_files_its_own_results() {
        let text = GRID
            .replace(r#""resources""#, r#""set": {"policy_lr": [1e-3, 1e-4], "render.shadows": [false]}, "resources""#);
        let runs = spec(&text).expand(&Known).unwrap();
        assert_eq!(runs.len(), 2 * 3 * 12 * 3, "two learning rates × one shadows value");
        let first = &runs[0].config;
        assert_eq!(first.set, ["policy_lr=0.001", "render.shadows=false"], "keys in order, values as JSON");
        assert_eq!(runs[36].config.set[0], "policy_lr=0.0001", "the second value after all tasks × seeds of the first");
        let args = first.train_args("cpu");
        assert_eq!(
            &args[args.len() - 6..],
            ["--device", "cpu", "--set", "policy_lr=0.001", "--set", "render.shadows=false"]
        );
        assert_ne!(runs[0].config.result_slot(), runs[36].config.result_slot(), "each combination, its own slot");
        assert!(runs[0].config.result_slot().starts_with("paper+policy_lr=0.001"), "{}", runs[0].config.result_slot());
        let ids: BTreeSet<&str> = runs.iter().map(|r| r.id.as_str()).collect();
        assert_eq!(ids.len(), runs.len());
        // Without axes nothing changes: the ids of an existing sweep stay the same.
        let plain = spec(GRID).expand(&Known).unwrap();
        assert!(
            plain[0].config.set.is_empty() && !serde_json::to_string(&plain[0].config).unwrap().contains("\"set\"")
        );

        // `--set` on the command line: an axis of one value, under a sweep name of its own.
        let overridden = spec(&text).with_overrides(&["policy_lr=3e-4".into()]).unwrap();
        assert_eq!(overridden.set["policy_lr"], [serde_json::json!(3e-4)]);
        assert!(overridden.name.starts_with("grid+") && overridden.name.len() == "grid+".len() + 8);
        assert_eq!(overridden.expand(&Known).unwrap().len(), 3 * 12 * 3);
        let empty = text.replace("[1e-3, 1e-4]", "[]");
        let spec: SweepSpec = serde_json::from_str(&empty).unwrap();
        assert!(spec.check().unwrap_err().to_string().contains("`set.policy_lr` lists no values"));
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
