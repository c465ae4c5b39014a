//! Presets: the protocol's knobs sized for a machine. `paper` is the full protocol
//! of ARCHITECTURE.md (Protocol, Training recipe); `smoke` (the default) fits one task's train-and-evaluate in
//! minutes on a 2-core CPU; `tiny` is for tests and sweep checks.
//!
//! A preset that lowers render quality, horizon or demo count changes what is
//! measured, so its name goes into every result, and tables never mix presets.
//!
//! Besides the built-in presets, `envs/presets/NAME.json` defines a preset as a
//! built-in one with some settings changed (`{"base": "paper", "set": {"cosine": false}}`):
//! the finetuning-strategy ablation and the sweep tests are such files.

use std::collections::BTreeMap;

use anyhow::{Context, Result};
use coinbench_core::paths;
use coinbench_core::protocol::{CROP, FRAME_SIZE, SEEDS};
use coinbench_core::{DemoSet, RenderSettings, TaskSpec};
use coinbench_sim::Placement;
use serde::{Deserialize, Serialize};

use coinbench_train::policy::PolicyInit;
use coinbench_train::trainer::{Strategy, TrainRecipe};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Preset {
    pub name: String,
    /// Model used when the command line names none.
    pub model: String,
    pub strategy: Strategy,
    pub seeds: Vec<u64>,
    /// Epochs, batch, schedule and optimiser: the trainer's recipe (flat in preset files).
    #[serde(flatten)]
    pub recipe: TrainRecipe,
    /// CLIP's encoder is finetuned at a tenth of the others' rate (paper appendix).
    pub clip_encoder_lr: f64,
    /// How the BC policy's parameters start: `mjrl` (CortexBench's BatchNormMLP: input
    /// BatchNorm γ = 0.01) or `torch` (PyTorch's defaults).
    #[serde(default)]
    pub policy_init: PolicyInit,
    /// Demos per task; None keeps the task's own count (100 or 25).
    pub demos: Option<usize>,
    /// Evaluation episodes; None keeps the task's own count (25 or 10).
    pub eval_episodes: Option<usize>,
    /// Caps every task's horizon (policy steps), for demos and evaluation alike.
    pub horizon_cap: Option<usize>,
    /// Simulator steps per policy step on tasks that repeat actions (DMC: 2 in the specs),
    /// keeping each episode's simulator steps: repeat 1 gives 1000 policy steps. No
    /// readable source gives CortexBench's DMC rate (its dmc2gym fork is not public).
    #[serde(default)]
    pub dmc_action_repeat: Option<usize>,
    pub render: RenderSettings,
    /// Episodes in flight during evaluation; None = all of them at once.
    pub eval_envs: Option<usize>,
    /// Which demos the runs train on: `generated` (the default: the harness's own, made on
    /// first use) or `cortexbench` (CortexBench's released sets, imported with `coinbench
    /// demos fetch cortexbench`; a run refuses to start without them). Left out of the
    /// preset's record when `generated`, so results made before it existed keep their identity.
    #[serde(default, skip_serializing_if = "DemoSet::is_generated")]
    pub demo_set: DemoSet,
    /// The preset whose demo store this one uses: a preset file that changes
    /// nothing the demos depend on shares its base's demos.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub demos_from: Option<String>,
    /// Settings that differ for some suites or tasks, keyed by domain name or task id
    /// (`{"adroit-relocate": {"horizon_cap": 200, "demos": 50}}`), in the form of a preset
    /// file's `set`; a task's own entry applies after its domain's. [`Preset::for_task`]
    /// applies them, and a run records the preset as applied.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub per_task: BTreeMap<String, Settings>,
}

/// Preset settings by name, as a preset file's `set` writes them.
pub type Settings = serde_json::Map<String, serde_json::Value>;

/// Settings a preset file or a per-task entry cannot change.
const FIXED_SETTINGS: [&str; 3] = ["name", "demos_from", "per_task"];

/// `envs/presets/NAME.json`: a built-in preset with some of its settings changed.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PresetFile {
    #[allow(dead_code)]
    #[serde(default)]
    about: String,
    base: String,
    set: Settings,
}

/// `setting` laid over `value`: tables merge key by key (`{"render": {"shadows": false}}`
/// changes one render setting), anything else replaces.
fn merge(value: &mut serde_json::Value, setting: &serde_json::Value) {
    match (value, setting) {
        (serde_json::Value::Object(old), serde_json::Value::Object(new)) => {
            for (key, v) in new {
                match old.get_mut(key) {
                    Some(slot) => merge(slot, v),
                    None => {
                        old.insert(key.clone(), v.clone());
                    }
                }
            }
        }
        (slot, v) => *slot = v.clone(),
    }
}

fn settable_fields(fields: &serde_json::Map<String, serde_json::Value>) -> Vec<String> {
    fields.keys().filter(|k| !FIXED_SETTINGS.contains(&k.as_str())).cloned().collect()
}

/// Settings the demo store is made with: changing one gives a preset its own demos.
const DEMO_SETTINGS: [&str; 5] = ["demos", "horizon_cap", "dmc_action_repeat", "render", "demo_set"];

impl Preset {
    pub fn paper() -> Self {
        Preset {
            name: "paper".into(),
            model: "vit-b16".into(),
            strategy: Strategy::Finetune,
            seeds: SEEDS.to_vec(),
            recipe: TrainRecipe::paper(),
            clip_encoder_lr: 1e-4,
            policy_init: PolicyInit::Mjrl,
            demos: None,
            eval_episodes: None,
            horizon_cap: None,
            dmc_action_repeat: None,
            render: RenderSettings::full(FRAME_SIZE),
            eval_envs: None,
            demo_set: DemoSet::Generated,
            demos_from: None,
            per_task: BTreeMap::new(),
        }
    }

    pub fn smoke() -> Self {
        Preset {
            name: "smoke".into(),
            model: "vit-ti16".into(),
            strategy: Strategy::Frozen,
            recipe: TrainRecipe { epochs: 10, batch_size: 32, warmup_epochs: 1, ..TrainRecipe::paper() },
            demos: Some(20),
            eval_episodes: Some(10),
            // MetaWorld's scripted experts succeed within 60–130 steps (measured over
            // 5 seeds of each task), so 150 leaves every MetaWorld task solvable.
            horizon_cap: Some(150),
            render: RenderSettings::fast(FRAME_SIZE),
            per_task: BTreeMap::from([(
                // Relocate's expert first reaches the goal at step 112 (median of 50 demos),
                // 132 at the latest, and success needs more than 25 steps there: at 150 a
                // policy a few steps slower than the expert cannot succeed. Its own 200.
                "adroit-relocate".to_string(),
                Settings::from_iter([("horizon_cap".to_string(), 200.into())]),
            )]),
            ..Preset::paper()
        }
    }

    pub fn tiny() -> Self {
        Preset {
            name: "tiny".into(),
            seeds: vec![100, 200],
            // Evaluated after epochs 2 and 3 (the protocol never evaluates after the
            // first): two evaluations, so that an interrupted run has something to resume from.
            recipe: TrainRecipe { epochs: 3, eval_every: 1, batch_size: 16, ..Preset::smoke().recipe },
            demos: Some(2),
            eval_episodes: Some(2),
            horizon_cap: Some(24),
            // The same small run for every task: the tests' sizes, not smoke's per-task ones.
            per_task: BTreeMap::new(),
            ..Preset::smoke()
        }
    }

    pub const NAMES: [&'static str; 3] = ["paper", "smoke", "tiny"];

    /// A built-in preset, the preset file `envs/presets/NAME.json`, or a preset file at
    /// any path (`exp/lr.json`: a name ending in `.json` or holding a `/`).
    pub fn named(name: &str) -> Result<Self> {
        Preset::resolve(name, std::path::Path::new("."), &mut Vec::new())
    }

    /// [`Preset::named`], with a relative file path read from `dir` (a base named by a
    /// preset file is read beside it) and `chain` the files already on the way (a cycle
    /// is refused).
    fn resolve(name: &str, dir: &std::path::Path, chain: &mut Vec<std::path::PathBuf>) -> Result<Self> {
        match name {
            "paper" => return Ok(Preset::paper()),
            "smoke" => return Ok(Preset::smoke()),
            "tiny" => return Ok(Preset::tiny()),
            _ => {}
        }
        let (path, preset_name) = if name.ends_with(".json") || name.contains('/') {
            let path = dir.join(name);
            let stem = path.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
            (path, stem)
        } else {
            (paths::envs_dir().join("presets").join(format!("{name}.json")), name.to_string())
        };
        if !path.is_file() {
            anyhow::bail!(
                "unknown preset `{name}`; presets: {}, a file envs/presets/NAME.json, or a path to a preset file \
                 ({} not found)",
                Preset::NAMES.join(", "),
                path.display()
            );
        }
        let canonical = path.canonicalize().unwrap_or_else(|_| path.clone());
        if chain.contains(&canonical) {
            let names: Vec<String> = chain.iter().chain([&canonical]).map(|p| p.display().to_string()).collect();
            anyhow::bail!("preset files form a cycle of bases: {}", names.join(" → "));
        }
        chain.push(canonical);
        Preset::from_file(&preset_name, &path, chain)
    }

    fn from_file(name: &str, path: &std::path::Path, chain: &mut Vec<std::path::PathBuf>) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let file: PresetFile = serde_json::from_str(&text).with_context(|| {
            format!("{}: expected {{\"base\": PRESET, \"set\": {{SETTING: VALUE, ...}}}}", path.display())
        })?;
        let dir = path.parent().unwrap_or(std::path::Path::new("."));
        let base =
            Preset::resolve(&file.base, dir, chain).with_context(|| format!("the base of {}", path.display()))?;
        let mut set = file.set.clone();
        let per_task = set.remove("per_task");
        let mut preset = base.with_settings(&set, &path.display().to_string())?;
        preset.name = name.into();
        if let Some(per_task) = per_task {
            preset.per_task = serde_json::from_value(per_task)
                .with_context(|| format!("{}: `per_task` maps a domain or task id to settings", path.display()))?;
            preset.check_per_task().with_context(|| path.display().to_string())?;
        }
        // Per-task settings may change the demos: such a preset makes its own.
        if !file.set.keys().any(|k| DEMO_SETTINGS.contains(&k.as_str()) || k == "per_task") {
            preset.demos_from = Some(base.demos_name().to_string());
        }
        Ok(preset)
    }

    /// This preset with `--set key.path=value` overrides (a value is read as JSON, else
    /// as a string), under a name of its own (`<name>+<hash of the overrides>`) so that its
    /// results never share a slot with the plain preset's; its demos are the plain
    /// preset's unless an override changes what they are made with.
    pub fn with_overrides(&self, overrides: &[String]) -> Result<Preset> {
        if overrides.is_empty() {
            return Ok(self.clone());
        }
        let set: Settings = coinbench_core::overrides::to_table(overrides)?;
        let mut preset = self.with_settings(&set, "--set")?;
        let digest = coinbench_core::files::sha256_hex(serde_json::to_string(&set)?.as_bytes());
        preset.name = format!("{}+{}", self.name, &digest[..8]);
        if !set.keys().any(|k| DEMO_SETTINGS.contains(&k.as_str())) {
            preset.demos_from = Some(self.demos_name().to_string());
        }
        Ok(preset)
    }

    /// This preset with `set` applied (`origin` names where the settings come from, for errors).
    fn with_settings(&self, set: &Settings, origin: &str) -> Result<Preset> {
        let mut value = self.settings_value()?;
        let fields = value.as_object_mut().context("a preset serialises to an object")?;
        for (key, setting) in set {
            anyhow::ensure!(
                !FIXED_SETTINGS.contains(&key.as_str()) && fields.contains_key(key),
                "{origin}: `{key}` is not a preset setting; settings: {}",
                settable_fields(fields).join(", ")
            );
            merge(fields.get_mut(key).expect("checked above"), setting);
        }
        let preset: Preset = serde_path_to_error::deserialize(value).map_err(|e| {
            // Through the flattened recipe the path is lost: find the setting by trying each alone.
            let path = e.path().to_string();
            let key = if path != "." { path } else { self.first_mistyped(set).unwrap_or(path) };
            anyhow::anyhow!("{origin}: the setting `{key}` has the wrong type: {}", e.inner())
        })?;
        preset.check().with_context(|| origin.to_string())?;
        Ok(preset)
    }

    /// Every setting by name, as `set` reaches them: the record, with the settings it
    /// leaves out at their defaults (`demo_set`) put back.
    fn settings_value(&self) -> Result<serde_json::Value> {
        let mut value = serde_json::to_value(self)?;
        let fields = value.as_object_mut().context("a preset serialises to an object")?;
        fields.entry("demo_set").or_insert_with(|| DemoSet::Generated.name().into());
        Ok(value)
    }

    /// The first of `set`'s settings that does not deserialise on its own.
    fn first_mistyped(&self, set: &Settings) -> Option<String> {
        set.iter().find_map(|(key, setting)| {
            let mut value = self.settings_value().ok()?;
            merge(value.as_object_mut()?.get_mut(key)?, setting);
            serde_json::from_value::<Preset>(value).is_err().then(|| key.clone())
        })
    }

    /// Refuses settings no run can use, naming the fix.
    fn check(&self) -> Result<()> {
        let RenderSettings { width, height, .. } = self.render;
        anyhow::ensure!(
            width >= CROP && height >= CROP,
            "render {width}×{height} is smaller than the {CROP}×{CROP} centre crop the encoders take: render at \
             least {CROP} (the protocol renders {FRAME_SIZE})"
        );
        if let Some(crop) = self.render.crop_viewport {
            // An odd margin has no pixel-exact centre; the renderer refuses it too.
            let centred = |size: usize| (size - crop).is_multiple_of(2);
            anyhow::ensure!(
                (CROP..=width.min(height)).contains(&crop) && centred(width) && centred(height),
                "render.crop_viewport {crop} is not a centred crop of the {width}×{height} frame at least {CROP} \
                 wide: {CROP} draws exactly the centre the encoders take"
            );
        }
        anyhow::ensure!(self.demos != Some(0), "`demos` is 0: a run needs at least one demo");
        anyhow::ensure!(
            self.eval_episodes != Some(0),
            "`eval_episodes` is 0: an evaluation needs at least one episode"
        );
        anyhow::ensure!(!self.seeds.is_empty(), "`seeds` is empty: give at least one seed");
        Ok(())
    }

    /// Refuses per-task entries for tasks or suites that do not exist.
    fn check_per_task(&self) -> Result<()> {
        let tasks: Vec<String> = coinbench_core::spec::all_tasks()?.into_iter().map(|t| t.id).collect();
        for key in self.per_task.keys() {
            anyhow::ensure!(
                coinbench_core::Domain::parse(key).is_some() || tasks.contains(key),
                "preset `{}`: per-task settings for `{key}`, which is neither a suite ({}) nor a task ({})",
                self.name,
                coinbench_core::Domain::ALL.map(|d| d.name()).join(", "),
                tasks.join(", ")
            );
        }
        Ok(())
    }

    /// The preset as it runs `spec`'s task: its suite's and then its own per-task settings
    /// applied (none left over, so applying it again changes nothing).
    pub fn for_task(&self, spec: &TaskSpec) -> Result<Preset> {
        let mut preset = Preset { per_task: BTreeMap::new(), ..self.clone() };
        for key in [spec.domain.name(), spec.id.as_str()] {
            if let Some(set) = self.per_task.get(key) {
                preset = preset.with_settings(set, &format!("preset `{}`, settings for `{key}`", self.name))?;
            }
        }
        Ok(preset)
    }

    /// The name of the demo store this preset trains and evaluates with.
    pub fn demos_name(&self) -> &str {
        self.demos_from.as_deref().unwrap_or(&self.name)
    }

    /// The task as this preset runs it (action repeat and horizon as the preset says).
    pub fn task(&self, spec: &TaskSpec) -> TaskSpec {
        let mut spec = spec.clone();
        if let Some(repeat) = self.dmc_action_repeat.filter(|_| spec.domain == coinbench_core::Domain::Dmc) {
            let sim_steps = spec.horizon * spec.action_repeat;
            spec.action_repeat = repeat.max(1);
            spec.horizon = sim_steps.div_ceil(spec.action_repeat);
        }
        if let Some(cap) = self.horizon_cap {
            spec.horizon = spec.horizon.min(cap);
        }
        spec
    }

    pub fn demos_for(&self, spec: &TaskSpec) -> usize {
        self.demos.unwrap_or(spec.demos)
    }

    pub fn eval_episodes_for(&self, spec: &TaskSpec) -> usize {
        self.eval_episodes.unwrap_or(spec.eval_episodes)
    }

    /// Episodes in flight: all of them by default, one worker process each.
    pub fn eval_envs_for(&self, spec: &TaskSpec) -> (usize, Placement) {
        let envs = self.eval_envs.unwrap_or_else(|| self.eval_episodes_for(spec)).max(1);
        let placement = if envs > 1 { Placement::Workers } else { Placement::InProcess };
        (envs, placement)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Preset files, result files and the sweep's run ids see one flat object of settings,
    /// whatever structs hold them; the old checkpoint configs read back.
    #[test]
    fn presets_serialise_flat_and_read_back() {
        let value = serde_json::to_value(Preset::smoke()).unwrap();
        let keys: Vec<&str> = value.as_object().unwrap().keys().map(|k| k.as_str()).collect();
        for key in ["epochs", "eval_every", "batch_size", "warmup_epochs", "cosine", "encoder_lr", "policy_lr"] {
            assert!(keys.contains(&key), "{key} missing from {keys:?}");
        }
        assert!(!keys.contains(&"recipe") && !keys.contains(&"optim"), "{keys:?}");
        assert_eq!(serde_json::from_value::<Preset>(value).unwrap(), Preset::smoke());
    }

    /// A pin of the setting as result files, the protocol table and sweep run ids record it
    /// (`"policy_init": "mjrl"`); what `mjrl` does to the policy is checked in train's
    /// `policy_flare` tests. A preset file that says nothing keeps mjrl, and `torch` is
    /// read as the other init, so the setting is a real choice.
    #[test]
    fn the_paper_preset_starts_the_policy_as_mjrl() {
        assert_eq!(Preset::paper().policy_init, PolicyInit::Mjrl);
        let recorded = serde_json::to_value(Preset::paper()).unwrap();
        assert_eq!(recorded["policy_init"], "mjrl", "the name results record");
        let mut unset = recorded.clone();
        unset.as_object_mut().unwrap().remove("policy_init");
        assert_eq!(serde_json::from_value::<Preset>(unset).unwrap().policy_init, PolicyInit::Mjrl);
        let mut torch = recorded;
        torch["policy_init"] = "torch".into();
        assert_eq!(serde_json::from_value::<Preset>(torch).unwrap().policy_init, PolicyInit::Torch);
    }

    #[test]
    fn preset_files_change_a_built_in_preset_and_share_its_demos_where_they_can() {
        let plain = Preset::named("paper-ft-plain").unwrap();
        let paper = Preset::paper();
        let r = &plain.recipe;
        assert_eq!((r.optim.weight_decay, r.cosine, r.optim.layer_decay), (0.0, false, 1.0));
        assert_eq!(plain.name, "paper-ft-plain");
        assert_eq!(
            Preset { name: "paper".into(), recipe: TrainRecipe::paper(), demos_from: None, ..plain.clone() },
            paper
        );
        assert_eq!(plain.demos_name(), "paper", "optimiser settings leave the demos as they are");
        let sweep = Preset::named("tiny-sweep").unwrap();
        assert_eq!(sweep.horizon_cap, Some(110));
        assert_eq!(sweep.demos_name(), "tiny-sweep", "a longer horizon needs its own demos");
    }

    #[test]
    fn a_preset_can_change_dmcs_control_rate_keeping_the_simulator_steps() {
        let spec = TaskSpec::load("dmc-walker-walk").unwrap();
        let every_step = Preset { dmc_action_repeat: Some(1), ..Preset::paper() };
        let task = every_step.task(&spec);
        assert_eq!((task.horizon, task.action_repeat, task.max_return()), (1000, 1, 1000.0));
        let adroit = TaskSpec::load("adroit-pen").unwrap();
        assert_eq!(every_step.task(&adroit), adroit, "only DMC repeats actions");
    }

    #[test]
    fn a_bad_preset_file_is_named_with_the_settings_there_are() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("typo.json");
        std::fs::write(&path, r#"{"base": "paper", "set": {"weigth_decay": 0}}"#).unwrap();
        let err = format!("{:#}", Preset::named(path.to_str().unwrap()).unwrap_err());
        assert!(err.contains("`weigth_decay` is not a preset setting") && err.contains("weight_decay"), "{err}");
        std::fs::write(
            &path,
            r#"{"base": "paper", "set": {"render": {"width": 128, "height": 128,
            "shadows": true, "reflections": true, "shadow_size": null, "offsamples": null}}}"#,
        )
        .unwrap();
        let err = format!("{:#}", Preset::named(path.to_str().unwrap()).unwrap_err());
        assert!(err.contains("render 128×128 is smaller than the 224×224 centre crop"), "{err}");
        std::fs::write(&path, r#"{"base": "paper", "set": {"cosine": 3}}"#).unwrap();
        assert!(format!("{:#}", Preset::named(path.to_str().unwrap()).unwrap_err()).contains("wrong type"));
        let err = Preset::named("no-such-preset").unwrap_err().to_string();
        assert!(err.contains("unknown preset `no-such-preset`") && err.contains("paper, smoke, tiny"), "{err}");
        std::fs::write(&path, r#"{"base": "smoke", "set": {"per_task": {"adroit-relocat": {"demos": 5}}}}"#).unwrap();
        let err = format!("{:#}", Preset::named(path.to_str().unwrap()).unwrap_err());
        assert!(err.contains("`adroit-relocat`, which is neither a suite") && err.contains("adroit-relocate"), "{err}");
    }

    #[test]
    fn preset_files_anywhere_chain_their_bases_and_merge_tables() {
        let dir = tempfile::tempdir().unwrap();
        let exp = dir.path().join("exp");
        std::fs::create_dir_all(&exp).unwrap();
        std::fs::write(exp.join("shadowless.json"), r#"{"base": "paper", "set": {"render": {"shadows": false}}}"#)
            .unwrap();
        std::fs::write(exp.join("lr.json"), r#"{"base": "shadowless.json", "set": {"policy_lr": 3e-4}}"#).unwrap();
        let lr = Preset::named(exp.join("lr.json").to_str().unwrap()).unwrap();
        assert_eq!(lr.name, "lr");
        assert_eq!(lr.recipe.optim.policy_lr, 3e-4);
        assert!(!lr.render.shadows && lr.render.reflections && lr.render.width == 256, "one render key changed");
        assert_eq!(lr.demos_name(), "shadowless", "the optimiser leaves the demos of its base");

        std::fs::write(exp.join("a.json"), r#"{"base": "b.json", "set": {}}"#).unwrap();
        std::fs::write(exp.join("b.json"), r#"{"base": "a.json", "set": {}}"#).unwrap();
        let err = format!("{:#}", Preset::named(exp.join("a.json").to_str().unwrap()).unwrap_err());
        assert!(err.contains("preset files form a cycle of bases"), "{err}");
        std::fs::write(exp.join("typed.json"), r#"{"base": "paper", "set": {"render": {"width": "wide"}}}"#).unwrap();
        let err = format!("{:#}", Preset::named(exp.join("typed.json").to_str().unwrap()).unwrap_err());
        assert!(err.contains("the setting `render.width` has the wrong type"), "{err}");
    }

    #[test]
    fn overrides_change_settings_under_a_name_of_their_own() {
        let smoke = Preset::smoke();
        let set = |items: &[&str]| smoke.with_overrides(&items.iter().map(|s| s.to_string()).collect::<Vec<_>>());
        let run = set(&["epochs=20", "policy_lr=3e-4", "render.shadows=true"]).unwrap();
        assert_eq!((run.recipe.epochs, run.recipe.optim.policy_lr, run.render.shadows), (20, 3e-4, true));
        assert!(run.name.starts_with("smoke+") && run.name.len() == "smoke+".len() + 8, "{}", run.name);
        assert_eq!(run.demos_name(), run.name, "a render override makes its own demos");
        let lr = set(&["policy_lr=3e-4"]).unwrap();
        assert_ne!(lr.name, run.name);
        assert_eq!(lr.demos_name(), "smoke", "an optimiser override keeps the preset's demos");
        assert_eq!(set(&["policy_lr=3e-4"]).unwrap().name, lr.name, "the same overrides, the same name");
        assert_eq!(set(&[]).unwrap(), smoke);
        let viewport = set(&["render.crop_viewport=224"]).unwrap();
        assert_eq!((viewport.render.crop_viewport, viewport.render.frame_size()), (Some(224), (224, 224)));
        assert_eq!(viewport.demos_name(), viewport.name, "drawing only the crop makes demos of its own");
        let err = format!("{:#}", set(&["render.crop_viewport=200"]).unwrap_err());
        assert!(err.contains("render.crop_viewport 200 is not a centred crop of the 256×256 frame"), "{err}");
        let err = format!("{:#}", set(&["epochs"]).unwrap_err());
        assert!(err.contains("expected KEY=VALUE"), "{err}");
        let err = format!("{:#}", set(&["epocs=3"]).unwrap_err());
        assert!(err.contains("`epocs` is not a preset setting"), "{err}");
    }

    #[test]
    fn per_task_settings_apply_the_suites_then_the_tasks_own_once() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("mixed.json");
        let file = r#"{"base": "smoke", "set": {"demos": 7, "per_task": {
            "adroit": {"demos": 30, "epochs": 4}, "adroit-relocate": {"demos": 50}}}}"#;
        std::fs::write(&path, file).unwrap();
        let preset = Preset::named(path.to_str().unwrap()).unwrap();
        assert_eq!(preset.demos_name(), "mixed", "per-task settings may change the demos");
        let relocate = TaskSpec::load("adroit-relocate").unwrap();
        let pen = TaskSpec::load("adroit-pen").unwrap();
        let drawer = TaskSpec::load("metaworld-drawer-open").unwrap();
        let for_relocate = preset.for_task(&relocate).unwrap();
        assert_eq!((for_relocate.demos, for_relocate.recipe.epochs), (Some(50), 4), "the task's own entry wins");
        assert_eq!(for_relocate.name, "mixed", "results still name the preset");
        assert!(for_relocate.per_task.is_empty());
        assert_eq!(for_relocate.for_task(&relocate).unwrap(), for_relocate, "applying it again changes nothing");
        assert_eq!(preset.for_task(&pen).unwrap().demos, Some(30));
        assert_eq!(preset.for_task(&drawer).unwrap().demos, Some(7));
        let bad = Preset {
            per_task: [("adroit".into(), Settings::from_iter([("epocs".into(), 3.into())]))].into(),
            ..preset
        };
        let err = format!("{:#}", bad.for_task(&pen).unwrap_err());
        assert!(err.contains("settings for `adroit`: `epocs` is not a preset setting"), "{err}");
    }
}
