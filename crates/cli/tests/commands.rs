//! Every user-facing command run as the built binary: a small real input that it must
//! handle (checked by its output and exit code), and a bad one it must refuse with a
//! message that names the problem.

use crate::common;

use common::{coinbench, ok, refused, skip};
use std::process::Command;
use tch::Tensor;

/// `info`'s counts are the module tree's: every trainable tensor of the built
/// ViT-Ti/16 + CoIn, and those of its added modules (the analytic counter is checked
/// against the paper's numbers in `analysis/tests/counts.rs`; MACs have no module tree
/// to count, so they are the counter's).
#[test]
fn info_counts_a_model_and_names_the_ids_for_a_typo() {
    let tmp = tempfile::tempdir().unwrap();
    let json: serde_json::Value =
        serde_json::from_str(&ok(coinbench(tmp.path()).args(["info", "vit-ti16+coin"]).output().unwrap(), "info"))
            .unwrap();
    let id = coinbench_models::ModelId::parse("vit-ti16+coin").unwrap();
    let vs = tch::nn::VarStore::new(tch::Device::Cpu);
    let encoder = coinbench_models::build_encoder(&id, vs.root() / "encoder").unwrap();
    let (mut params, mut added) = (0, 0);
    for (name, v) in vs.variables().into_iter().filter(|(_, v)| v.requires_grad()) {
        params += v.numel() as u64;
        if encoder.is_added(&name) {
            added += v.numel() as u64;
        }
    }
    assert!(added > 0 && added < params, "CoIn adds parameters beside the backbone: {added} of {params}");
    assert_eq!(json["params"], params, "{json}");
    assert_eq!(json["trainable_params"], params, "finetuning trains them all: {json}");
    assert_eq!(json["added_params"], added, "{json}");
    assert_eq!(json["macs"], coinbench_analysis::counts::count(&id).macs, "{json}");
    assert_eq!((&json["model"], &json["image_size"]), (&serde_json::json!("vit-ti16+coin"), &serde_json::json!(224)));
    let err = refused(coinbench(tmp.path()).args(["info", "vit-tiny16"]).output().unwrap(), "info typo");
    assert!(err.contains("unknown model id 'vit-tiny16'") && err.contains("vit-ti16"), "{err}");
}

#[test]
fn protocol_prints_the_preset_as_it_runs_the_task() {
    let tmp = tempfile::tempdir().unwrap();
    let out = coinbench(tmp.path()).args(["protocol", "adroit-relocate", "--preset", "smoke", "--json"]).output();
    let table: serde_json::Value = serde_json::from_str(ok(out.unwrap(), "protocol").trim()).unwrap();
    let horizon = table["rows"].as_array().unwrap().iter().find(|r| r["fact"] == "horizon").expect("a horizon row");
    assert_eq!(horizon["harness"], "200", "smoke's per-task setting for relocate: {horizon}");
    let err = refused(coinbench(tmp.path()).args(["protocol", "adroit-door"]).output().unwrap(), "protocol");
    assert!(err.contains("unknown task `adroit-door`") && err.contains("adroit-relocate"), "{err}");
}

#[test]
fn experts_eval_scores_a_scripted_expert_into_the_file_it_names() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("experts.json");
    let out = coinbench(tmp.path())
        .args(["experts", "eval", "dmc-reacher-easy", "--episodes", "2", "--out"])
        .arg(&file)
        .output()
        .unwrap();
    ok(out, "experts eval");
    let written: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&file).unwrap()).unwrap();
    let entry = &written["dmc-reacher-easy"];
    assert_eq!((&entry["task"], &entry["episodes"]), (&serde_json::json!("dmc-reacher-easy"), &serde_json::json!(2)));
    let scores: Vec<f64> = entry["scores"].as_array().unwrap().iter().map(|s| s.as_f64().unwrap()).collect();
    assert_eq!(scores.len(), 2, "one score per episode: {written}");
    let mean = entry["mean"].as_f64().unwrap();
    assert!(mean.is_finite() && (0.0..=100.0).contains(&mean), "a normalised score: {written}");
    assert!((mean - (scores[0] + scores[1]) / 2.0).abs() < 1e-9, "the mean is its episodes': {written}");
    let err = refused(coinbench(tmp.path()).args(["experts", "eval", "adroit-door"]).output().unwrap(), "experts");
    assert!(err.contains("unknown task `adroit-door`"), "{err}");
}

/// An official-format checkpoint (MVP's `{'model': state_dict}` of a timm ViT-Ti/16, 12
/// blocks, random perturbed weights) converted, then used to embed: the reference's own
/// image, written as a PNG, gives the reference's feature (timm's), and a rendered frame
/// in the same batch gives another.
#[test]
fn convert_then_embed_a_rendered_frame() {
    let tmp = tempfile::tempdir().unwrap();
    let script = coinbench_core::paths::python_dir().join("tools").join("ref_models.py");
    let made = Command::new(coinbench_core::paths::venv_python())
        .arg(&script)
        .args(["mae"])
        .arg(tmp.path())
        .args(["--width", "192", "--depth", "12", "--heads", "3", "--sizes", "224", "--batch", "1"])
        .output()
        .unwrap();
    assert!(made.status.success(), "{}", String::from_utf8_lossy(&made.stderr));
    let converted = tmp.path().join("vit.safetensors");
    let out = coinbench(tmp.path())
        .args(["convert", "--from", "mvp"])
        .arg(tmp.path().join("checkpoint.pth"))
        .arg(&converted)
        .output()
        .unwrap();
    ok(out, "convert");
    let err = refused(
        coinbench(tmp.path()).args(["convert", "--from", "mvp", "/no/such.pth"]).arg(&converted).output().unwrap(),
        "convert of a missing file",
    );
    assert!(err.contains("/no/such.pth does not exist"), "{err}");

    let frame = tmp.path().join("frame.png");
    ok(
        coinbench(tmp.path())
            .args(["render", "metaworld-drawer-open", "--fast", "--out"])
            .arg(&frame)
            .output()
            .unwrap(),
        "render",
    );
    // The reference image (ImageNet-normalised) back to 8-bit RGB, 224×224 so that
    // `embed` takes it as it is. Rounding and clipping (3% of N(0, 1) pixels fall outside
    // the 8-bit range) move its feature by 5% relative; another model's weights (the
    // random initialisation) by 140%.
    let reference = common::tensors(&tmp.path().join("reference.safetensors"));
    let (mean, std) = (Tensor::from_slice(&[0.485f32, 0.456, 0.406]), Tensor::from_slice(&[0.229f32, 0.224, 0.225]));
    let image = &reference["images_224"].get(0) * std.view([3, 1, 1]) + mean.view([3, 1, 1]);
    let pixels = (image * 255.0).round().clamp(0.0, 255.0).to_kind(tch::Kind::Uint8).permute([1, 2, 0]);
    let reference_png = tmp.path().join("reference.png");
    common::write_png(&reference_png, &Vec::<u8>::try_from(pixels.flatten(0, -1)).unwrap(), 224, 224);
    let features = tmp.path().join("features.safetensors");
    let out = coinbench(tmp.path())
        .args(["embed", "vit-ti16", "--weights"])
        .arg(&converted)
        .arg("--image")
        .arg(&reference_png)
        .arg(&frame)
        .arg("--out")
        .arg(&features)
        .output();
    ok(out.unwrap(), "embed");
    let embedded = &common::tensors(&features)["features"];
    assert_eq!(embedded.size(), [2, 192]);
    crate::weights::fetched_weights_embed_as_converted_ones(
        tmp.path(),
        &tmp.path().join("checkpoint.pth"),
        &[&reference_png, &frame],
        &features,
    );
    let want = reference["features_224"].get(0);
    let relative = |a: &Tensor, b: &Tensor| (a - b).norm().double_value(&[]) / b.norm().double_value(&[]);
    let err = relative(&embedded.get(0), &want);
    assert!(err < 0.1, "the converted weights' feature of the reference image is {err:.3} off timm's");
    assert!(relative(&embedded.get(1), &want) > 0.1, "the rendered frame's feature is the reference image's");

    // The converted file is a ViT-Ti: a model of another width is refused.
    let err = refused(
        coinbench(tmp.path())
            .args(["embed", "vit-s16", "--weights"])
            .arg(&converted)
            .arg("--image")
            .arg(&frame)
            .output()
            .unwrap(),
        "embed with weights of another width",
    );
    assert!(err.contains("does not fit the model") && err.contains("width 192"), "{err}");
    let err = refused(
        coinbench(tmp.path()).args(["embed", "vit-ti16", "--image", "/no/such.png"]).output().unwrap(),
        "embed of a missing image",
    );
    assert!(err.contains("cannot open image /no/such.png"), "{err}");
}

/// The daily loop on the tiny preset: `eval` (demos, training, evaluations, the scores),
/// `demos inspect`, `evaluate` of the checkpoint it kept, and `regress` against a
/// baseline recorded from it; each with a bad input.
#[test]
fn eval_inspect_evaluate_and_regress_a_tiny_run() {
    let tmp = tempfile::tempdir().unwrap();
    let results = tmp.path();
    let task = "dmc-reacher-easy";
    let out =
        coinbench(results).args(["eval", task, "--preset", "tiny", "--seeds", "100", "--quiet"]).output().unwrap();
    let said = String::from_utf8_lossy(&out.stderr).into_owned();
    let printed = ok(out, "eval");
    for info in ["demos kept", "training on", "epoch"] {
        assert!(!said.contains(info), "--quiet prints no `{info}` line: {said}");
    }
    assert!(printed.contains("seed 100: best normalized_return"), "{printed}");
    assert!(printed.contains("[tiny preset]") && printed.contains("over seeds [100]"), "{printed}");
    // A random-init encoder's score says what it proves and how to get the real one.
    assert!(
        printed.contains("this score proves the path, not the encoder")
            && printed
                .contains(&format!("coinbench weights fetch vc1-vit-b16 && make eval TASK={task} WEIGHTS=vc1-vit-b16")),
        "{printed}"
    );
    let err = refused(coinbench(results).args(["eval", "adroit-door", "--preset", "tiny"]).output().unwrap(), "eval");
    assert!(err.contains("unknown task `adroit-door`"), "{err}");
    // The complete seed is reused, so `--json` costs nothing: stdout is the JSON alone.
    let out = coinbench(results).args(["eval", task, "--preset", "tiny", "--seeds", "100", "--json"]).output();
    let job: serde_json::Value = serde_json::from_str(&ok(out.unwrap(), "eval --json")).unwrap();
    let seed = &job["seeds"][0];
    assert_eq!((job["seeds"].as_array().unwrap().len(), &seed["seed"]), (1, &serde_json::json!(100)), "{job}");
    assert!(seed["best_score"].is_number() && !seed["evaluations"].as_array().unwrap().is_empty(), "{job}");
    // Each episode's return beside its score: a normalised return is the return over
    // one scale for every episode of the task.
    for evaluation in seed["evaluations"].as_array().unwrap() {
        let values = |key: &str| -> Vec<f64> {
            evaluation[key].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect()
        };
        let (scores, returns) = (values("episode_scores"), values("episode_returns"));
        assert_eq!(scores.len(), returns.len(), "{evaluation}");
        assert!(scores.iter().zip(&returns).all(|(s, r)| (*r == 0.0) == (*s == 0.0)), "{evaluation}");
        let scale: Vec<f64> = scores.iter().zip(&returns).filter(|(_, r)| **r != 0.0).map(|(s, r)| s / r).collect();
        assert!(scale.iter().all(|k| *k > 0.0 && (k / scale[0] - 1.0).abs() < 1e-9), "{evaluation}");
    }
    assert_eq!((&job["preset"]["name"], &job["mean"]), (&serde_json::json!("tiny"), &seed["best_score"]), "{job}");

    let shown = ok(
        coinbench(results).args(["demos", "inspect", task, "--preset", "tiny", "--verify"]).output().unwrap(),
        "inspect",
    );
    assert!(shown.contains("demo store") && shown.contains("generated by the harness's expert"), "{shown}");
    let out = coinbench(results).args(["demos", "inspect", task, "--preset", "tiny", "--json"]).output().unwrap();
    let store: serde_json::Value = serde_json::from_str(&ok(out, "inspect --json")).unwrap();
    let episodes = store["episodes"].as_array().unwrap();
    assert!(!episodes.is_empty() && episodes.len() as u64 == store["num_episodes"].as_u64().unwrap(), "{store}");
    assert!(episodes.iter().all(|e| e["seed"].is_u64() && e["return"].is_number() && e["steps"].is_u64()), "{store}");
    assert_eq!(store["checksums"], "ok", "{store}");
    let err =
        refused(coinbench(results).args(["demos", "inspect", task, "--preset", "paper"]).output().unwrap(), "inspect");
    assert!(err.contains("no demo store") && err.contains("coinbench demos generate"), "{err}");
    let err = refused(
        coinbench(results).args(["demos", "import", task, "/no/such.pickle", "--preset", "paper"]).output().unwrap(),
        "import",
    );
    assert!(err.contains("/no/such.pickle not found"), "{err}");

    // The result records where its numbers came from.
    let runs = results.join("runs/tiny").join(task);
    let row = std::fs::read_dir(&runs).unwrap().next().unwrap().unwrap().path();
    let result: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(row.join("seed100.json")).unwrap()).unwrap();
    let provenance = &result["config"]["provenance"];
    assert!(provenance["command"].as_array().unwrap().iter().any(|a| a == "eval"), "{provenance}");
    for library in ["torch", "tch", "mujoco", "dm_control"] {
        assert!(provenance["libraries"][library].is_string(), "{library} missing: {provenance}");
    }
    assert_eq!(provenance["device"], "Cpu");
    assert!(result["config"]["demo_source"].as_str().unwrap().contains("generated by `reacher-scripted`"), "{result}");

    // A store named with --demos is used as it is; one of another task is refused.
    let store = results.join("demos/tiny").join(task);
    let named = coinbench(results)
        .args(["train", task, "--preset", "tiny", "--seed", "200", "--verbose", "--demos"])
        .arg(&store)
        .env("COINBENCH_PROGRESS_INTERVAL_S", "0")
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&named.stderr).into_owned();
    let trained: serde_json::Value = serde_json::from_str(&ok(named, "train --demos")).unwrap();
    // --verbose: a line per trained epoch and per evaluated episode, besides the result on stdout.
    let epochs = trained["config"]["preset"]["epochs"].as_u64().unwrap() as usize;
    let epoch_lines = said.lines().filter(|l| l.contains(": epoch ") && l.contains(" loss ")).count();
    assert_eq!(epoch_lines, epochs, "{said}");
    assert!(said.contains("epoch 1 loss") && said.contains("samples/s"), "{said}");
    // stderr is not a terminal here: the bars are written as plain lines (every redraw
    // at an interval of 0), where indicatif alone would hide them.
    assert!(said.lines().any(|l| l.starts_with("epochs ") && l.contains("/")), "no progress line: {said}");
    assert!(!said.contains("[====") && !said.contains('\r'), "a terminal's bar in a log: {said}");
    assert!(said.contains(&format!("{task} episode 0 seed ")) && said.contains(" steps"), "{said}");
    assert_eq!(trained["config"]["demos_named"], store.display().to_string(), "{trained}");
    let err = refused(
        coinbench(results)
            .args(["train", "dmc-walker-walk", "--preset", "tiny", "--demos"])
            .arg(&store)
            .output()
            .unwrap(),
        "train --demos of another task",
    );
    assert!(err.contains("the store is of `dmc-reacher-easy`, the run of `dmc-walker-walk`"), "{err}");

    let checkpoints = results.join("checkpoints/tiny").join(task);
    let row = std::fs::read_dir(&checkpoints).unwrap().next().unwrap().unwrap().path();
    let ckpt = row.join("seed100");
    let printed = ok(
        coinbench(results).arg("evaluate").arg(&ckpt).args(["--episodes", "1", "--quiet"]).output().unwrap(),
        "evaluate",
    );
    assert!(printed.contains("over 1 episodes (recorded at training:"), "{printed}");
    let out = coinbench(results).arg("evaluate").arg(&ckpt).args(["--episodes", "2", "--json"]).output().unwrap();
    let evaluation: serde_json::Value = serde_json::from_str(&ok(out, "evaluate --json")).unwrap();
    let episodes = evaluation["episodes"].as_array().unwrap();
    assert_eq!((episodes.len(), &evaluation["task"]), (2, &serde_json::json!(task)), "{evaluation}");
    for e in episodes {
        assert!(e["seed"].is_u64() && e["score"].is_number() && e["return"].is_number(), "{evaluation}");
        assert!(e["steps"].as_u64().unwrap() > 0 && e["success"].is_null(), "DMC is scored by return: {evaluation}");
    }
    let err =
        refused(coinbench(results).arg("evaluate").arg(&ckpt).args(["--episodes", "0"]).output().unwrap(), "evaluate");
    assert!(err.contains("0 episodes has no score"), "{err}");

    let baseline = results.join("baseline.json");
    let add = coinbench(results)
        .args(["regress", "--baseline"])
        .arg(&baseline)
        .arg("--add")
        .arg(&ckpt)
        .args(["--seeds", "100", "--episodes", "1", "--quiet"])
        .output()
        .unwrap();
    ok(add, "regress --add");
    let check = coinbench(results).args(["regress", "--baseline"]).arg(&baseline).arg("--quiet").output().unwrap();
    assert!(
        check.status.success(),
        "the same checkpoint against its own baseline: {}",
        String::from_utf8_lossy(&check.stderr)
    );
    assert!(results.join("baseline.report.json").is_file(), "the report is written beside the baseline");
    // A baseline entry that can no longer be evaluated fails the nightly with its own code.
    let mut broken: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&baseline).unwrap()).unwrap();
    broken["entries"][0]["checkpoint"] = "/no/such/checkpoint".into();
    let broken_path = results.join("broken.json");
    std::fs::write(&broken_path, serde_json::to_string(&broken).unwrap()).unwrap();
    let failed = coinbench(results).args(["regress", "--quiet", "--baseline"]).arg(&broken_path).output().unwrap();
    assert_eq!(failed.status.code(), Some(3), "{}", String::from_utf8_lossy(&failed.stdout));
    let usage = coinbench(results).args(["regress", "--no-such-flag"]).output().unwrap();
    assert_eq!(usage.status.code(), Some(2), "a bad command line is clap's 2");
    let err = refused(
        coinbench(results).args(["regress", "--baseline"]).arg(results.join("none.json")).output().unwrap(),
        "regress",
    );
    assert!(err.contains("there is no baseline") && err.contains("--add"), "{err}");
}

#[test]
fn experts_train_writes_weights_and_card_and_says_a_scripted_expert_has_nothing_to_train() {
    let tmp = tempfile::tempdir().unwrap();
    let out_dir = tmp.path().join("experts");
    let out = coinbench(tmp.path())
        .args(["experts", "train", "dmc-walker-stand", "--steps", "300", "--checkpoint-every", "100", "--out-dir"])
        .arg(&out_dir)
        .output()
        .unwrap();
    ok(out, "experts train");
    let card: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("dmc-walker-stand.json")).unwrap()).unwrap();
    assert!(out_dir.join("dmc-walker-stand.safetensors").is_file(), "{card}");
    assert_eq!((&card["task"], &card["steps"]), (&serde_json::json!("dmc-walker-stand"), &serde_json::json!(300)));
    let best_step = card["best_step"].as_u64().unwrap();
    assert!(best_step <= 300, "the best snapshot is one of the run's: {card}");
    // A scripted expert has nothing to train: said, and nothing written (`make experts` runs for any task).
    let said = ok(coinbench(tmp.path()).args(["experts", "train", "dmc-reacher-easy"]).output().unwrap(), "train");
    assert!(said.contains("`reacher-scripted` is scripted; there is nothing to train"), "{said}");
    let err = refused(coinbench(tmp.path()).args(["experts", "train", "adroit-door"]).output().unwrap(), "train");
    assert!(err.contains("unknown task `adroit-door`"), "{err}");
}

#[test]
fn bench_sim_writes_its_report_and_bench_model_refuses_an_unknown_model() {
    let tmp = tempfile::tempdir().unwrap();
    let out = coinbench(tmp.path())
        .args(["bench", "sim", "--tasks", "dmc-reacher-easy", "--steps", "5", "--repeats", "1"])
        .output()
        .unwrap();
    let printed = ok(out, "bench sim");
    assert!(printed.contains("2-worker speed-up"), "{printed}");
    let sim: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tmp.path().join("bench/sim.json")).unwrap()).unwrap();
    let tasks = sim["tasks"].as_array().unwrap();
    assert_eq!((tasks.len(), &tasks[0]["task"]), (1, &serde_json::json!("dmc-reacher-easy")), "{sim}");
    assert_eq!(sim["steps"], 5, "{sim}");
    let speedup = sim["median_vector2_vs_vector1"].as_f64().unwrap();
    assert!(speedup.is_finite() && speedup > 0.0, "the 2-worker speed-up is a measured ratio: {sim}");
    assert_eq!(tasks[0]["vector2_vs_vector1"].as_f64(), Some(speedup), "the median of one task is its own: {sim}");
    let err = refused(coinbench(tmp.path()).args(["bench", "sim", "--tasks", "adroit-door"]).output().unwrap(), "sim");
    assert!(err.contains("unknown task `adroit-door`"), "{err}");

    // `bench model` itself runs in `make bench` (a minute even with --quick); its input is checked here.
    let err =
        refused(coinbench(tmp.path()).args(["bench", "model", "--models", "vit-tiny16"]).output().unwrap(), "model");
    assert!(err.contains("unknown model id 'vit-tiny16'"), "{err}");
}

#[test]
fn set_overrides_a_setting_and_print_config_shows_the_run_s_preset() {
    let tmp = tempfile::tempdir().unwrap();
    let out = coinbench(tmp.path())
        .args(["train", "adroit-relocate", "--set", "epochs=7", "--set", "render.shadows=true", "--print-config"])
        .output()
        .unwrap();
    let preset: serde_json::Value = serde_json::from_str(&ok(out, "--print-config")).unwrap();
    assert_eq!(preset["epochs"], 7);
    assert_eq!(preset["render"]["shadows"], true);
    assert_eq!(preset["horizon_cap"], 200, "the per-task setting is applied: {preset}");
    assert!(preset["name"].as_str().unwrap().starts_with("smoke+"), "{preset}");
    assert!(!tmp.path().join("runs").exists(), "--print-config runs nothing");
    let err = refused(
        coinbench(tmp.path())
            .args(["eval", "adroit-relocate", "--set", "epochs=many", "--print-config"])
            .output()
            .unwrap(),
        "a mistyped override",
    );
    assert!(err.contains("the setting `epochs` has the wrong type"), "{err}");
}

#[test]
fn a_reader_that_closes_the_pipe_ends_a_listing_quietly() {
    use std::process::Stdio;
    let tmp = tempfile::tempdir().unwrap();
    // `coinbench tasks --json | head -0`: the reading end is closed before anything is written.
    let mut child =
        coinbench(tmp.path()).args(["tasks", "--json"]).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(out.status.code(), Some(141), "the status a shell gives a tool ended by SIGPIPE: {stderr}");
}

#[test]
fn doctor_checks_every_part_and_a_missing_venv_is_a_problem_with_its_fix() {
    let tmp = tempfile::tempdir().unwrap();
    let out = coinbench(tmp.path()).args(["doctor", "--json"]).output().unwrap();
    let checks: serde_json::Value = serde_json::from_str(&ok(out, "doctor")).unwrap();
    let names: Vec<&str> = checks.as_array().unwrap().iter().map(|c| c["name"].as_str().unwrap()).collect();
    for name in ["versions", "cuda", "renderer", "threads", "env adroit-pen", "env metaworld-drawer-open"] {
        assert!(names.contains(&name), "{name} missing: {names:?}");
    }
    let renderer = checks.as_array().unwrap().iter().find(|c| c["name"] == "renderer").unwrap();
    assert!(renderer["detail"].as_str().unwrap().contains("egl"), "MuJoCo renders with EGL here: {renderer}");
    assert!(checks.as_array().unwrap().iter().all(|c| c["ok"] == true), "this machine is set up: {checks}");

    // Without the venv every Python-backed line is a problem naming `make setup`, and the status says so.
    let out = coinbench(tmp.path())
        .env_remove("COINBENCH_SITE_PACKAGES")
        .env("COINBENCH_VENV", tmp.path().join("no-venv"))
        .arg("doctor")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let printed = String::from_utf8_lossy(&out.stdout);
    assert!(printed.contains("PROBLEM versions") && printed.contains("fix: run `make setup`"), "{printed}");
}

/// The renamed flags are taken and their old spellings refused as a bad command line
/// (clap's exit code 2); a mistyped model id names the nearest valid one.
#[test]
fn one_spelling_per_flag_and_a_nearest_match_for_a_mistyped_model() {
    let tmp = tempfile::tempdir().unwrap();
    let tables = tmp.path().join("tables");
    let args = ["tables", "--no-plots", "--out-dir"];
    ok(coinbench(tmp.path()).args(args).arg(&tables).output().unwrap(), "tables --out-dir");
    for old in [
        &["tables", "--out", "x"][..],
        &["tables", "--plots-out", "x"],
        &["analyze", "compute", "vit-ti16", "--out", "x"],
    ] {
        let out = coinbench(tmp.path()).args(old).output().unwrap();
        assert_eq!(out.status.code(), Some(2), "{old:?}: {}", String::from_utf8_lossy(&out.stderr));
    }
    let old = coinbench(tmp.path()).args(["analyze", "fourier", "vit-ti16", "--task", "dmc-reacher-easy"]).output();
    assert_eq!(old.unwrap().status.code(), Some(2), "analyze --task is now --tasks");
    let err = refused(
        coinbench(tmp.path()).args(["analyze", "fourier", "vit-ti16", "--tasks", "dmc-reacher-easy"]).output().unwrap(),
        "analyze --tasks without a store",
    );
    assert!(err.contains("coinbench demos generate dmc-reacher-easy"), "--tasks is taken: {err}");
    let err = refused(
        coinbench(tmp.path())
            .args(["train", "dmc-reacher-easy", "--model", "vit-tiny16", "--print-config"])
            .output()
            .unwrap(),
        "a mistyped model",
    );
    assert!(err.contains("unknown model id 'vit-tiny16'; did you mean 'vit-ti16'?"), "{err}");
    assert!(!tmp.path().join("runs").exists(), "nothing ran");
}

/// `bench gpu` with no GPU in sight (`CUDA_VISIBLE_DEVICES=""` hides one that is there)
/// says so and writes nothing; with a GPU it writes gpu.json, every encoder's fp32 CUDA
/// output within the tolerance of its CPU output and every add-on large enough to be
/// seen. Without a GPU the second half is reported `SKIPPED` (a failure under
/// `COINBENCH_REQUIRE_CUDA=1`).
#[test]
fn the_gpu_check_writes_its_report_on_a_gpu_and_nothing_without_one() {
    let tmp = tempfile::tempdir().unwrap();
    let hidden = coinbench(tmp.path()).env("CUDA_VISIBLE_DEVICES", "").args(["bench", "gpu"]).output().unwrap();
    let printed = ok(hidden, "bench gpu without a GPU");
    assert!(printed.contains("no CUDA device is visible") && printed.contains("nothing was measured"), "{printed}");
    assert!(!tmp.path().join("bench").exists(), "no gpu.json without a GPU");
    // Asked for the CPU, it refuses rather than report a check it did not make.
    let on_cpu = coinbench(tmp.path()).args(["bench", "gpu", "--device", "cpu"]).output().unwrap();
    let err = refused(on_cpu, "bench gpu --device cpu");
    assert!(err.contains("--device cpu is not one") && err.contains("--device cuda:1"), "{err}");

    if !skip::cuda_or_skip("`bench gpu` writing gpu.json") {
        return;
    }
    let file = tmp.path().join("gpu.json");
    let out = coinbench(tmp.path()).args(["bench", "gpu", "--out"]).arg(&file).output().unwrap();
    // Its exit status also counts tch's speed against PyTorch's: the file is the check here.
    let said = String::from_utf8_lossy(&out.stderr).into_owned();
    let report: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&file)
            .unwrap_or_else(|e| panic!("bench gpu wrote no {}: {e}\n{said}", file.display())),
    )
    .unwrap();
    let tolerance = report["parity"]["tolerance"].as_f64().unwrap();
    let models = report["parity"]["models"].as_array().unwrap();
    assert!(models.iter().any(|m| m["model"] == "vit-b16+coin"), "{report}");
    for m in models {
        let fp32 = m["rel_err_fp32"].as_f64().unwrap_or(f64::NAN);
        assert!(fp32 <= tolerance, "{}: CUDA fp32 is {fp32:.2e} off the CPU: {m}", m["model"]);
        if m["model"].as_str().unwrap().contains('+') {
            let effect = m["addon_effect"].as_f64().unwrap_or(f64::NAN);
            assert!(effect > 100.0 * tolerance, "{}: the add-on changes the output by {effect:.2e}: {m}", m["model"]);
        }
    }
    // Every step on the GPU measured (the default cuda:0), named with its model; TF32 as it was.
    assert_eq!(report["device"], "cuda:0", "{report}");
    assert!(report["gpu"].as_str().is_some_and(|g| !g.is_empty()), "{report}");
    assert_eq!(report["bench_model"]["device"], "cuda:0", "{report}");
    for t in report["training"].as_array().unwrap() {
        assert_eq!(t["device"], "Cuda(0)", "{t}");
    }
    let precision = &report["precision"];
    assert_eq!(precision["certified"], "ieee", "every fp32 output is within tolerance: {report}");
    assert!(precision["in_force"]["matmul"].is_string() && precision["in_force_certified"].is_boolean(), "{report}");
}

#[test]
fn device_is_chosen_once_for_every_command_and_a_missing_gpu_is_refused_up_front() {
    let tmp = tempfile::tempdir().unwrap();
    let info = ok(coinbench(tmp.path()).args(["--device", "cpu", "info", "vit-ti16"]).output().unwrap(), "cpu");
    assert!(info.contains("params"), "{info}");
    let err = refused(coinbench(tmp.path()).args(["info", "vit-ti16", "--device", "tpu"]).output().unwrap(), "tpu");
    assert!(err.contains("--device tpu: unknown device `tpu`") && err.contains("auto, cpu, cuda or cuda:N"), "{err}");
    let visible = tch::Cuda::device_count();
    let past_the_last = format!("cuda:{visible}");
    let err = refused(
        coinbench(tmp.path()).args(["train", "dmc-reacher-easy", "--device", &past_the_last]).output().unwrap(),
        "a CUDA device that is not there",
    );
    assert!(err.contains(&format!("libtorch sees {visible} CUDA device(s)")) && err.contains("--device cpu"), "{err}");
    assert!(!tmp.path().join("demos").exists(), "refused before any work");
}

/// The Python package's `make_env` renders the frames `coinbench render` does (byte for
/// byte, seeds 100 and 101 of relocate), and a kept observation's frame is not
/// overwritten by the next reset (the adapters render into one buffer per env).
#[test]
fn the_python_make_env_renders_the_harness_frames_and_they_stay_the_callers() {
    let tmp = tempfile::tempdir().unwrap();
    let decode = |path: &std::path::Path| {
        let mut reader =
            png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap())).read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size().unwrap()];
        let info = reader.next_frame(&mut buf).unwrap();
        buf.truncate(info.buffer_size());
        buf
    };
    let mut harness = Vec::new();
    for seed in ["100", "101"] {
        let png = tmp.path().join(format!("{seed}.png"));
        let args = ["render", "adroit-relocate", "--seed", seed, "--full", "--out", png.to_str().unwrap()];
        ok(coinbench(tmp.path()).args(args).output().unwrap(), "render");
        harness.push(decode(&png));
    }
    let script = "import sys, coinbench\n\
        env = coinbench.make_env('adroit-relocate')\n\
        kept = env.reset(100)['pixels']\n\
        second = env.reset(101)['pixels']\n\
        sys.stdout.buffer.write(kept.tobytes() + second.tobytes())\n";
    let out = Command::new(coinbench_core::paths::venv_python()).args(["-c", script]).output().unwrap();
    assert!(out.status.success(), "make_env: {}", String::from_utf8_lossy(&out.stderr));
    let (kept, second) = out.stdout.split_at(out.stdout.len() / 2);
    assert_eq!(kept.len(), 256 * 256 * 3);
    assert!(kept == harness[0].as_slice(), "make_env's seed-100 frame differs from `coinbench render`'s");
    assert!(second == harness[1].as_slice(), "make_env's seed-101 frame differs from `coinbench render`'s");
    assert!(kept != second, "the two seeds' scenes must differ");
}
