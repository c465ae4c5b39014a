//! `coinbench demos fetch cortexbench` (from a mirror on 127.0.0.1, or `--from PATH`): CortexBench's zips, made here in their
//! layout (`<folder>/<env>.pickle`, real pickles), imported task by task; damaged
//! archives named with nothing lost; a paper-preset run with `demo_set: cortexbench`
//! training on the imported stores, and refusing to start without them.

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::common::cortexbench_pickles::{write_pickles, Pickle};
use crate::common::{coinbench, ok, refused};
use crate::server::{Route, Server};

/// (task, CortexBench env, action size, proprio key) of the suites the tests zip.
const ADROIT: [(&str, &str, usize, &str); 2] =
    [("adroit-pen", "pen-v0", 24, "proprio"), ("adroit-relocate", "relocate-v0", 30, "proprio")];
const DMC: [(&str, &str, usize, &str); 5] = [
    ("dmc-walker-stand", "dmc_walker_stand-v1", 6, "-"),
    ("dmc-walker-walk", "dmc_walker_walk-v1", 6, "-"),
    ("dmc-reacher-easy", "dmc_reacher_easy-v1", 2, "-"),
    ("dmc-cheetah-run", "dmc_cheetah_run-v1", 6, "-"),
    ("dmc-finger-spin", "dmc_finger_spin-v1", 2, "-"),
];
/// Paths in every pickle (the imports take the first 2), 256×256 frames as CortexBench renders.
const LENGTHS: [usize; 3] = [4, 3, 5];

/// `entries` (name → file) as a zip at `path`; `stored` keeps them uncompressed.
fn write_zip(path: &Path, entries: &[(String, PathBuf)], stored: bool) {
    let mut zip = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let method = if stored { zip::CompressionMethod::Stored } else { zip::CompressionMethod::Deflated };
    let options = zip::write::FileOptions::default().compression_method(method).large_file(false);
    zip.add_directory(path.file_stem().unwrap().to_string_lossy(), options).unwrap();
    for (name, file) in entries {
        zip.start_file(name, options).unwrap();
        zip.write_all(&std::fs::read(file).unwrap()).unwrap();
    }
    zip.finish().unwrap();
}

/// The pickles of both suites under `dir/pickles`, zipped as CortexBench ships them into
/// `dir/downloads/{adroit,dmc}-expert-v1.0.zip`; returns the downloads directory.
fn cortexbench_zips(dir: &Path) -> PathBuf {
    let pickles = dir.join("pickles");
    std::fs::create_dir_all(&pickles).unwrap();
    let jobs: Vec<Pickle> = ADROIT
        .iter()
        .chain(&DMC)
        .map(|(_, env, action_dim, key)| Pickle {
            path: pickles.join(format!("{env}.pickle")),
            lengths: LENGTHS.to_vec(),
            size: 256,
            env_infos_as_list: false,
            proprio_key: key.to_string(),
            action_dim: *action_dim,
        })
        .collect();
    write_pickles(&jobs);
    let downloads = dir.join("downloads");
    std::fs::create_dir_all(&downloads).unwrap();
    for (folder, suite) in [("adroit-expert-v1.0", &ADROIT[..]), ("dmc-expert-v1.0", &DMC[..])] {
        let entries = suite_entries(&pickles, folder, suite);
        write_zip(&downloads.join(format!("{folder}.zip")), &entries, false);
    }
    downloads
}

fn suite_entries(pickles: &Path, folder: &str, suite: &[(&str, &str, usize, &str)]) -> Vec<(String, PathBuf)> {
    suite.iter().map(|(_, env, ..)| (format!("{folder}/{env}.pickle"), pickles.join(format!("{env}.pickle")))).collect()
}

fn meta(results: &Path, task: &str) -> serde_json::Value {
    let path = results.join("demo-sets/cortexbench").join(task).join("meta.json");
    serde_json::from_str(&std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

fn frames_sha(results: &Path, task: &str) -> String {
    meta(results, task)["files"]["frames.u8"]["sha256"].as_str().unwrap().to_string()
}

/// The paper preset on the imported set, made tiny: 2 demos, 1 epoch, ViT-Ti frozen, one
/// 4-step evaluation episode; `extra` settings after those.
fn tiny_paper_run(results: &Path, task: &str, extra: &[&str]) -> std::process::Output {
    let mut args = vec!["train", task, "--preset", "paper-cortexbench", "--model", "vit-ti16", "--strategy", "frozen"];
    for setting in ["demos=2", "epochs=1", "batch_size=8", "eval_episodes=1", "horizon_cap=4"] {
        args.extend(["--set", setting]);
    }
    for setting in extra {
        args.extend(["--set", setting]);
    }
    coinbench(results).args(args).arg("--quiet").output().unwrap()
}

/// Both suites' zips downloaded from a mirror on 127.0.0.1 and imported: every task, its
/// first 2 paths, the zip's sha256 recorded in each store and in the cache's lock file; a
/// second fetch downloads nothing; then a paper-preset run trains on the imported store (its
/// result names that store's frames), and one whose settings disagree with the store is refused.
#[test]
fn fetch_downloads_and_imports_every_task_and_a_paper_run_trains_on_them() {
    let tmp = tempfile::tempdir().unwrap();
    let downloads = cortexbench_zips(tmp.path());
    let results = &tmp.path().join("results");
    let cache = tmp.path().join("cache");
    let missing = refused(tiny_paper_run(results, "dmc-reacher-easy", &[]), "a run before the import");
    assert!(missing.contains("get it with `coinbench demos fetch cortexbench --suite dmc`"), "{missing}");

    let server = Server::start();
    let mirror_path = |suite: &str| {
        let dir = if suite == "adroit" { "" } else { "mujoco_vil_datasets/" };
        format!("/dl.fbaipublicfiles.com/eai-vc/{dir}{suite}-expert-v1.0.zip")
    };
    for suite in ["adroit", "dmc"] {
        let zip = std::fs::read(downloads.join(format!("{suite}-expert-v1.0.zip"))).unwrap();
        server.route(&mirror_path(suite), Route::File(zip));
    }
    let fetch = |suite: &str| {
        let mut cmd = coinbench(results);
        cmd.env("COINBENCH_CACHE", &cache).env("COINBENCH_MIRROR", server.url()).env("NO_PROXY", "127.0.0.1");
        cmd.env_remove("COINBENCH_OFFLINE").args(["demos", "fetch", "cortexbench", "--suite", suite, "--demos", "2"]);
        ok(cmd.output().unwrap(), "demos fetch")
    };
    let printed = fetch("adroit") + &fetch("dmc");
    assert!(
        printed.contains("cortexbench adroit: 2 tasks") && printed.contains("cortexbench dmc: 5 tasks"),
        "{printed}"
    );
    assert!(fetch("dmc").contains("kept"), "a second fetch keeps the imported tasks");
    let lock: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(cache.join("demo-sets/cortexbench/demo-sets.lock.json")).unwrap(),
    )
    .unwrap();
    for suite in ["adroit", "dmc"] {
        assert_eq!(server.count(&mirror_path(suite)), 1, "{suite}: downloaded once");
        let sha = coinbench_core::sha256_of_file(&downloads.join(format!("{suite}-expert-v1.0.zip"))).unwrap();
        assert_eq!(lock[format!("cortexbench/{suite}")]["sha256"], sha, "{lock}");
    }
    for (suite, tasks) in [("adroit", &ADROIT[..]), ("dmc", &DMC[..])] {
        let zip = cache.join("demo-sets/cortexbench").join(format!("{suite}-expert-v1.0.zip"));
        let zip_sha = coinbench_core::sha256_of_file(&zip).unwrap();
        for (task, env, action_dim, _) in tasks {
            let meta = meta(results, task);
            let lengths: Vec<u64> =
                meta["episodes"].as_array().unwrap().iter().map(|e| e["len"].as_u64().unwrap()).collect();
            assert_eq!(lengths, [4, 3], "{task}: the first 2 of the pickle's paths");
            assert_eq!(
                (meta["action_dim"].as_u64(), meta["frame_shape"][0].as_u64()),
                (Some(*action_dim as u64), Some(224))
            );
            let origin = &meta["source"]["set"];
            assert_eq!(origin["entry"], format!("{suite}-expert-v1.0/{env}.pickle"), "{meta}");
            assert_eq!(
                (origin["suite"].as_str(), origin["archive_sha256"].as_str()),
                (Some(suite), Some(zip_sha.as_str()))
            );
            assert_eq!(meta["render"]["shadows"], true, "CortexBench's frames: the simulators' own quality");
            assert_eq!(meta["source"]["from"], format!("{} ({suite}-expert-v1.0/{env}.pickle)", zip.display()));
        }
    }

    let trained: serde_json::Value =
        serde_json::from_str(&ok(tiny_paper_run(results, "dmc-reacher-easy", &[]), "a paper run on the set")).unwrap();
    let config = &trained["config"];
    assert_eq!(config["demo_frames_sha256"], frames_sha(results, "dmc-reacher-easy"), "{config}");
    assert_eq!(config["preset"]["demo_set"], "cortexbench");
    assert!(config["demo_source"].as_str().unwrap().contains("2 demos of CortexBench's dmc set"), "{config}");
    assert!(trained["best"]["score"].is_number(), "{trained}");

    let err = refused(tiny_paper_run(results, "dmc-reacher-easy", &["demos=3"]), "another demo count");
    assert!(err.contains("imported with its first 2 paths, the preset `paper-cortexbench+"), "{err}");
    assert!(
        err.contains(
            "asks for 3 demos: import 3 with `coinbench demos fetch cortexbench --suite dmc --demos 3 --force`"
        ),
        "{err}"
    );
    let err = refused(tiny_paper_run(results, "dmc-walker-walk", &["render.shadows=false"]), "another render");
    assert!(err.contains("the render settings differ") && err.contains("`shadows` (demos: true, now: false)"), "{err}");
    assert!(err.contains("CortexBench's frames were rendered by its own renderer"), "{err}");
    let err = refused(tiny_paper_run(results, "metaworld-drawer-open", &[]), "a suite not imported");
    assert!(err.contains("get it with `coinbench demos fetch cortexbench --suite metaworld`"), "{err}");
}

/// A truncated download, a zip without a task's pickle, a damaged entry and a corrupt
/// pickle: each is named with the command that fetches the set again, and the stores
/// imported before are as they were.
#[test]
fn damaged_archives_are_named_and_lose_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let downloads = cortexbench_zips(tmp.path());
    let results = &tmp.path().join("results");
    let fetch = |from: &Path, extra: &[&str]| {
        let mut cmd = coinbench(results);
        cmd.args(["demos", "fetch", "cortexbench", "--suite", "adroit", "--demos", "2"])
            .args(extra)
            .arg("--from")
            .arg(from);
        cmd.output().unwrap()
    };
    let good = downloads.join("adroit-expert-v1.0.zip");
    let bytes = std::fs::read(&good).unwrap();
    let truncated = tmp.path().join("truncated.zip");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let err = refused(fetch(&truncated, &[]), "a truncated zip");
    assert!(err.contains("truncated.zip is not a complete zip archive"), "{err}");
    assert!(err.contains("coinbench demos fetch cortexbench --suite adroit --force"), "{err}");
    assert!(!results.join("demo-sets/cortexbench/adroit-pen").exists(), "nothing imported");

    ok(fetch(&good, &[]), "the good zip");
    let before: Vec<String> = ADROIT.iter().map(|(task, ..)| frames_sha(results, task)).collect();
    let pickles = tmp.path().join("pickles");
    let pen_only = tmp.path().join("pen-only.zip");
    write_zip(&pen_only, &suite_entries(&pickles, "adroit-expert-v1.0", &ADROIT[..1]), false);
    let err = refused(fetch(&pen_only, &["--force"]), "a zip without relocate's pickle");
    assert!(
        err.contains("has no relocate-v0.pickle (adroit-relocate)") && err.contains("Nothing was imported"),
        "{err}"
    );

    // Stored uncompressed, a byte flipped inside relocate's pickle fails its CRC.
    let damaged = tmp.path().join("damaged.zip");
    write_zip(&damaged, &suite_entries(&pickles, "adroit-expert-v1.0", &ADROIT), true);
    let mut bytes = std::fs::read(&damaged).unwrap();
    let at = bytes.len() * 3 / 4;
    bytes[at] ^= 0xff;
    std::fs::write(&damaged, bytes).unwrap();
    let err = refused(fetch(&damaged, &["--force"]), "a damaged entry");
    assert!(err.contains("the entry adroit-expert-v1.0/relocate-v0.pickle is damaged"), "{err}");

    let garbage = tmp.path().join("relocate-v0.pickle");
    std::fs::write(&garbage, b"not a pickle at all").unwrap();
    let mut entries = suite_entries(&pickles, "adroit-expert-v1.0", &ADROIT[..1]);
    entries.push(("adroit-expert-v1.0/relocate-v0.pickle".into(), garbage));
    let corrupt = tmp.path().join("corrupt.zip");
    write_zip(&corrupt, &entries, false);
    let err = refused(fetch(&corrupt, &["--force"]), "a corrupt pickle");
    assert!(err.contains("importing adroit-relocate from adroit-expert-v1.0/relocate-v0.pickle"), "{err}");
    assert!(err.contains("--suite adroit --force"), "{err}");

    let after: Vec<String> = ADROIT.iter().map(|(task, ..)| frames_sha(results, task)).collect();
    assert_eq!(after, before, "every store as it was (pen re-imported from the same pickle)");
    let relocate = results.join("demo-sets/cortexbench/adroit-relocate");
    let verified = coinbench(results).args(["demos", "inspect", "--verify"]).arg(relocate).output();
    ok(verified.unwrap(), "inspect --verify");
    let left: Vec<String> = std::fs::read_dir(results.join("demo-sets/cortexbench"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
        .collect();
    assert!(
        left.iter().all(|n| !n.contains(".new") && !n.contains(".partial") && !n.starts_with(".unpack")),
        "{left:?}"
    );
}
