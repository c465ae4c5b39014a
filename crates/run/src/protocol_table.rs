//! The protocol table: every protocol fact the harness uses for a task, next to
//! CortexBench's value and where that value was read (`envs/protocol/cortexbench.json`).
//!
//! Each row's harness value is computed from what a run actually uses (the task spec
//! and the preset), never written twice; CortexBench's comes from the reference file.
//! A row matches, or differs for a reason the file records (`choices`), or rests on a
//! fact no readable source settles (`unsettled`), or is changed by a preset other
//! than `paper`. Anything else is a silent difference, which [`ProtocolTable::undocumented`]
//! reports and a test refuses.

use anyhow::{Context, Result};
use coinbench_core::protocol::{evaluation_epochs, CROP, HISTORY};
use coinbench_core::{paths, DemoSet, EvalInitialStates, Metric, SuccessRule, TaskSpec};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

use coinbench_models::resnet::ResNet50;
use coinbench_models::{Flavour, Normalization, ViTConfig};

use crate::preset::Preset;
use coinbench_train::policy::{PolicyConfig, PolicyInit};

/// `envs/protocol/cortexbench.json`.
#[derive(Debug, Deserialize)]
pub struct CortexBench {
    pub sources: BTreeMap<String, String>,
    /// fact → {task id | domain | "all" → value (null: unsettled), "source", "unsettled"}.
    pub facts: BTreeMap<String, BTreeMap<String, Option<String>>>,
    pub encoders: BTreeMap<String, EncoderFact>,
    /// fact (or `encoder:KIND`) → why the harness differs.
    pub choices: BTreeMap<String, String>,
}

#[derive(Debug, Deserialize)]
pub struct EncoderFact {
    pub cortexbench: String,
    pub source: String,
}

impl CortexBench {
    pub fn load() -> Result<Self> {
        let path = paths::envs_dir().join("protocol").join("cortexbench.json");
        let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{}: not a CortexBench reference file", path.display()))
    }

    /// CortexBench's value of `fact` for `spec`: the task's own entry, else its domain's,
    /// else the one for all tasks. Outer None: the file has no entry; inner: unsettled.
    fn value(&self, fact: &str, spec: &TaskSpec) -> Option<Option<String>> {
        let entry = self.facts.get(fact)?;
        [spec.id.as_str(), spec.domain.name(), "all"].iter().find_map(|key| entry.get(*key).cloned())
    }

    fn note(&self, fact: &str, key: &str) -> String {
        self.facts.get(fact).and_then(|e| e.get(key).cloned().flatten()).unwrap_or_default()
    }
}

/// How a row stands.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "status", content = "why")]
pub enum Standing {
    Matches,
    /// The harness differs on purpose, for this reason.
    Choice(String),
    /// No readable source gives CortexBench's value; what is known.
    Unsettled(String),
    /// A preset other than `paper` changes it (what the preset is for).
    Preset(String),
    /// A difference nothing explains: a defect.
    Undocumented,
}

#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub fact: String,
    pub harness: String,
    pub cortexbench: Option<String>,
    pub source: String,
    pub standing: Standing,
}

#[derive(Debug, Clone, Serialize)]
pub struct ProtocolTable {
    pub task: String,
    pub preset: String,
    pub rows: Vec<Row>,
}

/// The harness's value of every fact for `spec` under `preset`, in the table's order.
pub fn harness_facts(spec: &TaskSpec, preset: &Preset) -> Vec<(&'static str, String)> {
    let task = preset.task(spec);
    let camera = if task.rotate_180 { format!("{} turned 180°", task.camera) } else { task.camera.to_string() };
    let policy = PolicyConfig::new(0, 0, 0);
    let hidden: Vec<String> = policy.hidden.iter().map(|h| h.to_string()).collect();
    vec![
        ("simulator", format!("{} {}", task.simulator, task.env_id)),
        ("camera", camera),
        ("frame_size", format!("{}×{}", preset.render.width, preset.render.height)),
        (
            "crop",
            match preset.render.crop_viewport {
                // The same pixel centres, rasterised directly (docs/speed.md).
                Some(c) => format!("centre {c}×{c}, drawn alone (render.crop_viewport)"),
                None => format!("centre {CROP}×{CROP}"),
            },
        ),
        ("proprio_dim", task.proprio.dim.to_string()),
        ("horizon", task.horizon.to_string()),
        ("action_repeat", task.action_repeat.to_string()),
        ("success_rule", success_rule(task.success_rule)),
        ("score", score(&task)),
        ("demos", preset.demos_for(spec).to_string()),
        ("demo_keep", format!("{:?}", task.demo_keep).to_lowercase()),
        ("expert", task.expert.clone()),
        ("eval_episodes", preset.eval_episodes_for(spec).to_string()),
        ("seeds", preset.seeds.iter().map(u64::to_string).collect::<Vec<_>>().join(", ")),
        ("eval_initial_states", initial_states(task.eval_initial_states)),
        ("epochs", preset.recipe.epochs.to_string()),
        ("eval_epochs", eval_epochs(preset)),
        ("best", "highest score over the evaluations (ties: the later)".into()),
        ("strategy", preset.strategy.name().into()),
        (
            "policy",
            format!(
                "BatchNorm1d → {} ReLU → linear, MSE, batch {}, Adam lr {}",
                hidden.join("-"),
                preset.recipe.batch_size,
                preset.recipe.optim.policy_lr
            ),
        ),
        ("policy_init", policy_init(preset.policy_init)),
        ("history", format!("{HISTORY} frames, Flare [e1−e0, e2−e1, e2], first frame repeated")),
    ]
}

/// The harness's encoder input and feature per weights kind, read off the model
/// configurations the encoders are built from (ViT-B/16 for the ViTs).
pub fn harness_encoders() -> Vec<(&'static str, String)> {
    let normalization = |n: Normalization| match n {
        n if n == Normalization::IMAGENET => "ImageNet mean/std",
        n if n == Normalization::CLIP => "CLIP mean/std",
        _ => "other mean/std",
    };
    let vit = |flavour: Flavour| {
        let cfg = ViTConfig::vit_base_patch16(flavour);
        let input = format!("centre {CROP} crop, {}", normalization(cfg.normalization()));
        match flavour {
            Flavour::Timm => format!("{input}, [CLS] after the final LayerNorm (eps {:e})", cfg.norm_eps),
            Flavour::Clip => format!(
                "{input}, ln_post(x[:, 0]) without proj ({}-d), {}, LayerNorm eps {:e}",
                cfg.width,
                if cfg.quick_gelu() { "QuickGELU" } else { "GELU" },
                cfg.norm_eps
            ),
        }
    };
    // R3M and VIP: torchvision's ResNet-50 on ImageNet-normalised pixels.
    let resnet = format!("centre {CROP} crop, ImageNet mean/std, {}-d average-pooled map", ResNet50::FEATURE_DIM);
    vec![
        ("mvp", vit(Flavour::Timm)),
        ("vc1", vit(Flavour::Timm)),
        ("clip", vit(Flavour::Clip)),
        ("r3m", resnet.clone()),
        ("vip", resnet),
    ]
}

fn success_rule(rule: SuccessRule) -> String {
    match rule {
        SuccessRule::GoalSteps { more_than } => format!("goal on > {more_than} steps"),
        SuccessRule::FinalStep => "success at the final step".into(),
        SuccessRule::None => "none (scored by return)".into(),
    }
}

fn score(task: &TaskSpec) -> String {
    match task.metric {
        Metric::Success => "success %".into(),
        Metric::NormalizedReturn => format!("return / {} × 100", task.max_return()),
    }
}

fn initial_states(states: EvalInitialStates) -> String {
    match states {
        EvalInitialStates::SameEachEvaluation => "same each evaluation (seed + k)".into(),
        EvalInitialStates::FreshEachEvaluation => "new each evaluation".into(),
    }
}

fn policy_init(init: PolicyInit) -> String {
    match init {
        PolicyInit::Mjrl => "mjrl: input BatchNorm γ = 0.01, β = 0".into(),
        PolicyInit::Torch => "torch: input BatchNorm γ = 1, β = 0".into(),
    }
}

/// "after 6, 11, …, 96, 100": the trained epochs after which the preset evaluates.
fn eval_epochs(preset: &Preset) -> String {
    let after: Vec<String> =
        evaluation_epochs(preset.recipe.epochs, preset.recipe.eval_every).iter().map(|e| e.to_string()).collect();
    if after.len() > 4 {
        format!("after {}, {}, …, {}, {}", after[0], after[1], after[after.len() - 2], after[after.len() - 1])
    } else {
        format!("after {}", after.join(", "))
    }
}

/// How a row about the demos reads when the preset trains on an imported set: its
/// `demos` count is that of the set's first paths, as CortexBench's `demo_paths[:num_demos]`;
/// its expert and what it keeps are the set's own, CortexBench's by construction.
type DemoSetRow = Box<dyn FnOnce(String, Option<String>, Standing) -> (String, Option<String>, Standing)>;

fn demo_set_row(fact: &str, preset: &Preset) -> Option<DemoSetRow> {
    let set = preset.demo_set;
    if set != DemoSet::Cortexbench {
        return None;
    }
    match fact {
        "demos" => Some(Box::new(|count, theirs, standing| (format!("{count}, CortexBench's set"), theirs, standing))),
        "expert" | "demo_keep" => {
            let set = || "CortexBench's set".to_string();
            Some(Box::new(move |_, _, _| (set(), Some(set()), Standing::Matches)))
        }
        _ => None,
    }
}

impl ProtocolTable {
    /// The table of `spec` under `preset` (as it runs the task: [`Preset::for_task`]).
    pub fn new(spec: &TaskSpec, preset: &Preset, reference: &CortexBench) -> Self {
        let paper: BTreeMap<&str, String> = harness_facts(spec, &Preset::paper()).into_iter().collect();
        let mut rows = Vec::new();
        for (fact, harness) in harness_facts(spec, preset) {
            let cortexbench = reference.value(fact, spec).flatten();
            let source = reference.note(fact, "source");
            let standing = if preset.name != "paper" && paper.get(fact) != Some(&harness) {
                Standing::Preset(format!("preset `{}`; the paper preset: {}", preset.name, paper[fact]))
            } else {
                match (&cortexbench, reference.choices.get(fact)) {
                    (Some(value), _) if *value == harness => Standing::Matches,
                    (Some(_), Some(why)) => Standing::Choice(why.clone()),
                    (Some(_), None) => Standing::Undocumented,
                    (None, _) => match reference.note(fact, "unsettled") {
                        note if note.is_empty() => Standing::Undocumented,
                        note => Standing::Unsettled(note),
                    },
                }
            };
            let (harness, cortexbench, standing) = match demo_set_row(fact, preset) {
                Some(row) => row(harness, cortexbench, standing),
                None => (harness, cortexbench, standing),
            };
            rows.push(Row { fact: fact.into(), harness, cortexbench, source, standing });
        }
        for (kind, harness) in harness_encoders() {
            let fact = format!("encoder:{kind}");
            let reference_fact = reference.encoders.get(kind);
            let cortexbench = reference_fact.map(|e| e.cortexbench.clone());
            let standing = match (&cortexbench, reference.choices.get(&fact)) {
                (Some(value), _) if *value == harness => Standing::Matches,
                (Some(_), Some(why)) => Standing::Choice(why.clone()),
                _ => Standing::Undocumented,
            };
            let source = reference_fact.map(|e| e.source.clone()).unwrap_or_default();
            rows.push(Row { fact, harness, cortexbench, source, standing });
        }
        ProtocolTable { task: spec.id.clone(), preset: preset.name.clone(), rows }
    }

    /// The rows that differ from CortexBench with nothing to say why.
    pub fn undocumented(&self) -> Vec<&Row> {
        self.rows.iter().filter(|r| r.standing == Standing::Undocumented).collect()
    }

    /// A Markdown table: fact | harness | CortexBench | source or reason.
    pub fn to_markdown(&self) -> String {
        let mut out = format!("Protocol of `{}` under preset `{}`\n\n", self.task, self.preset);
        out.push_str("| fact | harness | CortexBench | standing | source |\n|---|---|---|---|---|\n");
        for row in &self.rows {
            let standing = match &row.standing {
                Standing::Matches => "matches".to_string(),
                Standing::Choice(why) => format!("harness choice: {why}"),
                Standing::Unsettled(what) => format!("not settled: {what}"),
                Standing::Preset(what) => what.clone(),
                Standing::Undocumented => "**DIFFERS, undocumented**".into(),
            };
            let cortexbench = row.cortexbench.as_deref().unwrap_or("?");
            out.push_str(&format!(
                "| {} | {} | {} | {} | {} |\n",
                row.fact, row.harness, cortexbench, standing, row.source
            ));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every task under the paper preset: each protocol fact matches CortexBench's, or
    /// the reference file says why it differs or why it cannot be settled.
    #[test]
    fn every_task_spec_is_held_to_cortexbenchs_protocol() {
        let reference = CortexBench::load().unwrap();
        for spec in coinbench_core::all_tasks().unwrap() {
            let table = ProtocolTable::new(&spec, &Preset::paper(), &reference);
            let silent: Vec<String> = table
                .undocumented()
                .iter()
                .map(|r| {
                    format!(
                        "{}: harness `{}`, CortexBench `{}`",
                        r.fact,
                        r.harness,
                        r.cortexbench.as_deref().unwrap_or("?")
                    )
                })
                .collect();
            assert!(silent.is_empty(), "{}: silent differences from CortexBench: {silent:#?}", spec.id);
            let matched = table.rows.iter().filter(|r| r.standing == Standing::Matches).count();
            assert!(matched >= 15, "{}: only {matched} facts match", spec.id);
        }
    }

    /// The check can fail: a spec edited away from CortexBench's value is caught.
    #[test]
    fn a_spec_that_drifts_from_cortexbench_is_caught() {
        let reference = CortexBench::load().unwrap();
        let spec = TaskSpec::load("metaworld-drawer-open").unwrap();
        let drifted =
            TaskSpec { eval_episodes: 10, camera: coinbench_core::spec::Camera::Name("corner".into()), ..spec };
        let table = ProtocolTable::new(&drifted, &Preset::paper(), &reference);
        let facts: Vec<&str> = table.undocumented().iter().map(|r| r.fact.as_str()).collect();
        assert_eq!(facts, ["camera", "eval_episodes"]);
        // The smoke preset's changes are its own, not silent ones.
        let smoke = ProtocolTable::new(&TaskSpec::load("metaworld-drawer-open").unwrap(), &Preset::smoke(), &reference);
        assert!(smoke.undocumented().is_empty());
        assert!(smoke.rows.iter().any(|r| r.fact == "demos" && matches!(r.standing, Standing::Preset(_))));
        // Drawing only the crop is the preset's choice, and the table says so.
        let viewport = Preset::smoke().with_overrides(&["render.crop_viewport=224".into()]).unwrap();
        let table = ProtocolTable::new(&TaskSpec::load("metaworld-drawer-open").unwrap(), &viewport, &reference);
        let crop = table.rows.iter().find(|r| r.fact == "crop").unwrap();
        assert!(crop.harness.contains("drawn alone") && !matches!(crop.standing, Standing::Matches), "{crop:?}");
    }

    /// On CortexBench's set, the demos, their expert and what they keep are CortexBench's:
    /// the rows say so and match; a count other than CortexBench's is still the preset's.
    #[test]
    fn the_demo_rows_name_cortexbenchs_set_when_a_preset_trains_on_it() {
        let reference = CortexBench::load().unwrap();
        let spec = TaskSpec::load("adroit-relocate").unwrap();
        let on_set = Preset::paper().with_overrides(&["demo_set=cortexbench".into()]).unwrap();
        let table = ProtocolTable::new(&spec, &on_set, &reference);
        let row = |table: &ProtocolTable, fact: &str| table.rows.iter().find(|r| r.fact == fact).unwrap().clone();
        assert_eq!(
            (row(&table, "demos").harness, row(&table, "demos").standing),
            ("100, CortexBench's set".into(), Standing::Matches)
        );
        for fact in ["expert", "demo_keep"] {
            let row = row(&table, fact);
            assert_eq!((row.harness.as_str(), &row.standing), ("CortexBench's set", &Standing::Matches), "{fact}");
        }
        assert!(table.undocumented().is_empty(), "{:?}", table.undocumented());
        let generated = ProtocolTable::new(&spec, &Preset::paper(), &reference);
        assert_eq!(row(&generated, "expert").harness, "relocate-scripted", "the harness's own demos name their expert");
        let fewer = on_set.with_overrides(&["demos=2".into()]).unwrap();
        let demos = row(&ProtocolTable::new(&spec, &fewer, &reference), "demos");
        assert!(demos.harness == "2, CortexBench's set" && matches!(demos.standing, Standing::Preset(_)), "{demos:?}");
    }
}
