//! An interrupted run, killed for real: its result never reads as complete, and
//! `--resume` finishes it from its last evaluation without redoing that one, with the
//! optimiser's state (that this equals an unbroken run bit for bit is
//! `train/tests/trainer_strategies.rs::a_resumed_run_equals_an_unbroken_one_bit_for_bit`).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

fn coinbench(results: &Path) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_coinbench"));
    cmd.env("COINBENCH_RESULTS", results);
    cmd
}

const TRAIN: [&str; 7] = ["train", "dmc-reacher-easy", "--preset", "tiny", "--seed", "100", "--quiet"];

fn result_file(results: &Path) -> Option<PathBuf> {
    let dir = results.join("runs/tiny/dmc-reacher-easy");
    let row = std::fs::read_dir(dir).ok()?.next()?.ok()?.path();
    Some(row.join("seed100.json")).filter(|p| p.is_file())
}

fn read(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn a_killed_run_reads_as_unfinished_and_resume_completes_it() {
    let results = tempfile::tempdir().unwrap();
    // Demos first, so that the run to be killed spends its time training.
    let demos = coinbench(results.path())
        .args(["demos", "generate", "dmc-reacher-easy", "--preset", "tiny", "--quiet"])
        .output()
        .unwrap();
    assert!(demos.status.success(), "{}", String::from_utf8_lossy(&demos.stderr));

    let mut child = coinbench(results.path()).args(TRAIN).spawn().unwrap();
    let started = Instant::now();
    let first = loop {
        assert!(child.try_wait().unwrap().is_none(), "the run finished before it could be interrupted");
        assert!(started.elapsed() < Duration::from_secs(600), "no evaluation within 10 minutes");
        if let Some(path) = result_file(results.path()) {
            let r = read(&path);
            if r["evaluations"].as_array().is_some_and(|e| e.len() == 1) {
                child.kill().unwrap();
                break r;
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    child.wait().unwrap();
    let path = result_file(results.path()).unwrap();
    let killed = read(&path);
    assert_eq!(killed["status"], "running", "a killed run must not read as complete: {killed}");
    // The first evaluation is the best so far: the snapshot holds the best checkpoint's
    // weight files as hard links, not second copies.
    let best = walk(&results.path().join("checkpoints"))
        .into_iter()
        .find(|p| p.ends_with("seed100"))
        .expect("a best checkpoint");
    let snapshot = best.with_file_name("seed100-resume");
    for file in ["encoder.safetensors", "policy.safetensors"] {
        let inode = |dir: &Path| std::os::unix::fs::MetadataExt::ino(&std::fs::metadata(dir.join(file)).unwrap());
        assert_eq!(inode(&best), inode(&snapshot), "{file} of the snapshot is not the best checkpoint's");
    }
    assert!(snapshot.join("optimizer.safetensors").is_file(), "the snapshot keeps the optimiser's moments");

    let out = coinbench(results.path()).args(TRAIN).arg("--resume").output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("resuming after epoch 2 of 3 (1 evaluations kept)"), "{stderr}");
    assert!(!stderr.contains("moments restart"), "the optimiser state was not taken back: {stderr}");
    let done = read(&path);
    assert_eq!(done["status"], "complete", "{done}");
    let epochs: Vec<u64> =
        done["evaluations"].as_array().unwrap().iter().map(|e| e["epoch"].as_u64().unwrap()).collect();
    assert_eq!(epochs, [2, 3]);
    // The first evaluation is the interrupted run's, not a new one.
    assert_eq!(done["evaluations"][0], first["evaluations"][0]);
    // The metrics log: one line per trained epoch, none twice (a kill right after an
    // evaluation may lose that epoch's line), each with its loss, rates, time and memory.
    let log = std::fs::read_to_string(path.with_extension("metrics.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = log.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let logged: Vec<u64> = lines.iter().map(|l| l["epoch"].as_u64().unwrap()).collect();
    assert!(logged.windows(2).all(|w| w[0] < w[1]) && logged.last() == Some(&3), "{log}");
    let last = lines.last().unwrap();
    assert!(last["mean_loss"].as_f64().unwrap() > 0.0 && last["samples_per_s"].as_f64().unwrap() > 0.0, "{last}");
    assert_eq!(last["score"], done["evaluations"][1]["score"], "{last}");
    let resume_dirs: Vec<_> =
        walk(&results.path().join("checkpoints")).into_iter().filter(|p| p.ends_with("seed100-resume")).collect();
    assert!(resume_dirs.is_empty(), "the snapshot is removed once the run is complete: {resume_dirs:?}");

    // A complete run is not redone by --resume.
    let again = coinbench(results.path()).args(TRAIN).arg("--resume").output().unwrap();
    assert!(String::from_utf8_lossy(&again.stderr).contains("already complete"));
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                out.extend(walk(&p));
                out.push(p);
            }
        }
    }
    out
}
