//! The Python loader (`python/coinbench`, `coinbench.load_checkpoint`) computes the
//! harness's actions: checkpoints of several model families are saved by the harness's
//! own writer, loaded back and run through its evaluation path (crop and normalise,
//! encoder, Flare fusion, the policy in eval mode), and the loader must give the same
//! actions on the same frames; bad checkpoints must be refused by name.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use coinbench_core::paths;
use coinbench_core::protocol::{CROP, FRAME_SIZE, HISTORY};
use coinbench_core::TaskSpec;
use coinbench_models::build_encoder;
use coinbench_run::checkpoint::{self, RunConfig, WeightsFile, CHECKPOINT_SCHEMA, ENCODER_FILE, POLICY_FILE};
use coinbench_run::preset::Preset;
use coinbench_train::policy::{Policy, PolicyConfig};
use coinbench_train::trainer::{act_on_features, encode_frames, Strategy};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

/// Relative error the loader's actions may have against the harness's.
const TOLERANCE: f64 = 1e-5;
/// Samples per family: each is a 3-frame history.
const SAMPLES: i64 = 2;

/// One checkpoint to compare: the run's model, weights argument, strategy and task.
struct Family {
    name: &'static str,
    model: &'static str,
    weights: &'static str,
    strategy: Strategy,
    task: &'static str,
}

const fn family(name: &'static str, model: &'static str, weights: &'static str, task: &'static str) -> Family {
    Family { name, model, weights, strategy: Strategy::Finetune, task }
}

/// Every encoder family at ViT-Ti size (the id grammar has no smaller one), and ResNet-50.
/// Tasks with and without proprio. CLIP weights switch a plain id to the CLIP layout, as
/// in a run (the file is never read: the random init stands in for it).
const FAMILIES: [Family; 10] = [
    family("vit-ti16", "vit-ti16", "none", "metaworld-drawer-open"),
    family("coin", "vit-ti16+coin", "none", "adroit-pen"),
    family("coin-f2", "vit-ti16+coin-f2", "none", "metaworld-drawer-open"),
    Family { strategy: Strategy::Peft, ..family("coin-peft", "vit-ti16+coin", "none", "metaworld-drawer-open") },
    family("adaptformer", "vit-ti16+adaptformer64", "none", "dmc-walker-walk"),
    family("roboadapter", "vit-ti16+roboadapter64", "none", "metaworld-drawer-open"),
    family("vitadapter", "vit-ti16+vitadapter", "none", "metaworld-drawer-open"),
    family("clip-proj", "vit-ti16@clip-proj", "none", "metaworld-drawer-open"),
    family("clip-weights", "vit-ti16", "clip:/pretrained/ViT-B-16.pt", "dmc-walker-walk"),
    family("resnet50", "resnet50", "none", "adroit-pen"),
];

/// The config a run of `f` records (its policy filled in once the encoder is built).
fn run_config(f: &Family, spec: &TaskSpec, preset: &Preset) -> RunConfig {
    RunConfig {
        schema: CHECKPOINT_SCHEMA.into(),
        task: spec.clone(),
        preset: preset.clone(),
        model: f.model.into(),
        weights: f.weights.into(),
        strategy: f.strategy,
        seed: 100,
        render: preset.render.clone(),
        eval_episodes: 1,
        demos: 0,
        demo_store: PathBuf::new(),
        demo_source: String::new(),
        demos_named: None,
        demo_frames_sha256: String::new(),
        policy: PolicyConfig::new(0, 0, 0),
        best_epoch: None,
        best_score: None,
        saved_epoch: None,
        provenance: Default::default(),
    }
}

/// A few train-mode forwards, so that the policy's BatchNorm has running statistics of
/// its own and eval mode differs from batch statistics.
fn settle_batch_norm(policy: &Policy) {
    let width = policy.config().input_dim();
    coinbench_models::no_grad(|| {
        for _ in 0..3 {
            let _ = policy.forward_t(&(Tensor::randn([16, width], (Kind::Float, Device::Cpu)) * 2.0 + 0.5), true);
        }
    });
}

/// Builds `f` as a run does (seeded, randomly initialised), saves it through the
/// harness's checkpoint writer into `dir` and returns its config.
fn save_checkpoint(f: &Family, dir: &Path) -> RunConfig {
    let spec = TaskSpec::load(f.task).unwrap();
    let preset = Preset::smoke();
    let mut config = run_config(f, &spec, &preset);
    let id = config.model_id().unwrap();
    tch::manual_seed(config.seed as i64);
    let encoder_vs = VarStore::new(Device::Cpu);
    let encoder = build_encoder(&id, encoder_vs.root() / "encoder").unwrap();
    let policy_vs = VarStore::new(Device::Cpu);
    config.policy = PolicyConfig::new(encoder.feature_dim(), spec.proprio.dim as i64, spec.action_dim as i64)
        .with_init(preset.policy_init);
    let policy = Policy::new(&(policy_vs.root() / "policy"), config.policy.clone());
    settle_batch_norm(&policy);
    coinbench_models::weights::perturb_constants(&encoder_vs);
    coinbench_models::weights::perturb_constants(&policy_vs);
    checkpoint::save(dir, &config, WeightsFile::Save(&encoder_vs), WeightsFile::Save(&policy_vs), None).unwrap();
    config
}

/// Loads the checkpoint in `dir` as the evaluator does and writes random frame
/// histories, proprio and the harness's actions on them to `io`: each frame encoded
/// as evaluation encodes its envs' newest frames, the histories' features fused and
/// acted on in eval mode (`evaluate::PolicyActor`).
fn record_actions(dir: &Path, io: &Path) {
    let ckpt = checkpoint::load(dir, Device::Cpu).unwrap();
    let size = FRAME_SIZE as i64;
    // Noise, each frame of a history brighter than the one before, so that the frames'
    // features differ as a moving scene's do (noise alone gives near-equal features).
    let brightness = Tensor::from_slice(&[0i64, 64, 127]).view([1, HISTORY as i64, 1, 1, 1]);
    let noise = Tensor::randint(128, [SAMPLES, HISTORY as i64, size, size, 3], (Kind::Int64, Device::Cpu));
    let frames = (noise + brightness).to_kind(Kind::Uint8);
    let p = ckpt.config.policy.proprio_dim;
    let proprio = (p > 0).then(|| Tensor::randn([SAMPLES, p], (Kind::Float, Device::Cpu)));
    let flat = frames.reshape([SAMPLES * HISTORY as i64, size, size, 3]);
    let features = coinbench_models::no_grad(|| encode_frames(&*ckpt.encoder, &flat, CROP as i64, false)).view([
        SAMPLES,
        HISTORY as i64,
        -1,
    ]);
    let actions = act_on_features(&ckpt.policy, &features, proprio.as_ref());
    // The histories with their two oldest frames swapped: what a wrong frame order gives.
    let swapped = features.index_select(1, &Tensor::from_slice(&[1i64, 0, 2]));
    let actions_swapped = act_on_features(&ckpt.policy, &swapped, proprio.as_ref());
    let mut named = vec![("frames", frames), ("actions", actions), ("actions_swapped", actions_swapped)];
    named.extend(proprio.map(|p| ("proprio", p)));
    Tensor::write_safetensors(&named, io).unwrap();
}

/// Copies the checkpoint `from` to `to`, with `edit` applied to its config.
fn copy_checkpoint(from: &Path, to: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), to.join(entry.file_name())).unwrap();
    }
    let mut config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(to.join("config.json")).unwrap()).unwrap();
    edit(&mut config);
    std::fs::write(to.join("config.json"), config.to_string()).unwrap();
}

/// Checkpoints the loader must refuse, each with what its message must name.
fn refusals(good: &Path, root: &Path) -> Vec<(&'static str, PathBuf, Vec<&'static str>)> {
    let renamed = root.join("renamed-key");
    copy_checkpoint(good, &renamed, |_| {});
    let policy: Vec<(String, Tensor)> = Tensor::read_safetensors(renamed.join(POLICY_FILE)).unwrap();
    let policy: Vec<(String, Tensor)> = policy
        .into_iter()
        .map(|(k, t)| (if k == "policy.fc0.weight" { "policy.fc_0.weight".into() } else { k }, t))
        .collect();
    Tensor::write_safetensors(&policy, renamed.join(POLICY_FILE)).unwrap();
    let other_model = root.join("other-model");
    copy_checkpoint(good, &other_model, |c| c["model"] = "vit-ti16+coin".into());
    let unknown = root.join("unknown-model");
    copy_checkpoint(good, &unknown, |c| c["model"] = "vit-tiny16".into());
    let incomplete = root.join("incomplete");
    copy_checkpoint(good, &incomplete, |_| {});
    std::fs::remove_file(incomplete.join(ENCODER_FILE)).unwrap();
    vec![
        ("renamed key", renamed, vec!["missing policy.fc0.weight", "unexpected policy.fc_0.weight"]),
        ("another model's config", other_model, vec!["does not fit vit-ti16+coin", "missing encoder.coin.level_embed"]),
        (
            "unknown model id",
            unknown,
            vec!["unknown model id 'vit-tiny16'; did you mean 'vit-ti16'?", "valid ids: vit-b16"],
        ),
        ("no checkpoint", root.join("nowhere"), vec!["is not a checkpoint (no config.json)"]),
        ("a missing file", incomplete, vec!["encoder.safetensors is missing"]),
    ]
}

/// Runs python/tools/loader_parity.py with the venv's interpreter on `cases`, with
/// python/ on the path as the simulator bridge puts it (no install needed).
fn run_loader(cases: &Path) -> serde_json::Value {
    let python_dir = paths::python_dir();
    let out = Command::new(paths::venv_python())
        .arg(python_dir.join("tools").join("loader_parity.py"))
        .arg(cases)
        .env("PYTHONPATH", &python_dir)
        .output()
        .expect("cannot start the venv's python: run make setup");
    assert!(out.status.success(), "loader_parity.py failed:\n{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("loader_parity.py prints one JSON object")
}

#[test]
fn the_python_loader_reproduces_the_harness_actions_and_refuses_bad_checkpoints() {
    let _rng = crate::torch_rng();
    let started = Instant::now();
    tch::set_num_threads(2);
    let tmp = tempfile::tempdir().unwrap();
    let mut cases = Vec::new();
    for f in &FAMILIES {
        let dir = tmp.path().join(f.name).join("seed100");
        save_checkpoint(f, &dir);
        let io = tmp.path().join(format!("{}.io.safetensors", f.name));
        record_actions(&dir, &io);
        cases.push(serde_json::json!({"name": f.name, "checkpoint": dir, "io": io}));
    }
    let expected_refusals = refusals(&tmp.path().join(FAMILIES[0].name).join("seed100"), tmp.path());
    let refusal_cases: Vec<_> =
        expected_refusals.iter().map(|(name, dir, _)| serde_json::json!({"name": name, "checkpoint": dir})).collect();
    let cases_file = tmp.path().join("cases.json");
    std::fs::write(&cases_file, serde_json::json!({"cases": cases, "refusals": refusal_cases}).to_string()).unwrap();
    let harness_s = started.elapsed().as_secs_f64();
    let report = run_loader(&cases_file);

    for case in report["cases"].as_array().unwrap() {
        let number = |key: &str| case[key].as_f64().unwrap_or_else(|| panic!("{key} missing in {case}"));
        let (name, rel, swapped) = (&case["name"], number("rel_err"), number("swapped_rel_err"));
        eprintln!(
            "{name} ({}): relative error {rel:.2e}, max |Δ| {:.2e}; {swapped:.3} from the swapped history's actions",
            case["model"],
            number("max_abs")
        );
        assert!(rel <= TOLERANCE, "{name}: the loader's actions differ from the harness's by {rel:.2e} (relative)");
        // The comparison can fail: a wrong frame order would move the actions far beyond the tolerance.
        assert!(swapped > 100.0 * TOLERANCE, "{name}: the actions do not depend on the frame order");
    }
    assert_eq!(report["cases"].as_array().unwrap().len(), FAMILIES.len());
    // One answer per bad checkpoint, in order: the zip below would pass over missing ones.
    let answers = report["refusals"].as_array().unwrap();
    assert_eq!(answers.len(), expected_refusals.len(), "refusals reported: {answers:?}");
    for ((name, _, parts), got) in expected_refusals.iter().zip(answers) {
        assert_eq!(got["name"].as_str(), Some(*name), "the loader's answers are out of order");
        let error = got["error"].as_str().unwrap_or_else(|| panic!("{name}: the loader accepted it"));
        for part in parts {
            assert!(error.contains(part), "{name}: the loader's error does not name `{part}`: {error}");
        }
    }
    eprintln!("harness side {harness_s:.1} s, whole test {:.1} s", started.elapsed().as_secs_f64());
}
