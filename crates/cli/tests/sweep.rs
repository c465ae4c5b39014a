//! `coinbench sweep` end to end: the tiny sweep (2 DMC tasks × 2 seeds, real demos,
//! training and evaluation, 24-step episodes) through a real Slurm cluster and, on the
//! smallest grid that shows the same results and a pool of two, the local launcher. The Slurm tests need a cluster that answers `sinfo`:
//! `make test` and .ci/run bring up a single-node one (crates/sweep/slurm/cluster.sh).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;
use std::time::{Duration, Instant, SystemTime};

use coinbench_report::schema::{load_runs, parse_run};
use serde_json::Value;
use sha2::{Digest, Sha256};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").canonicalize().unwrap()
}

fn spec() -> PathBuf {
    root().join("envs/sweeps/test-tiny.json")
}

/// The sweep's first task: the one cancelled under Slurm, run by the local launcher and
/// failed on purpose.
pub(crate) const FIRST_TASK: &str = "dmc-walker-stand";

/// The result file of one of the sweep's runs under `results`.
fn result_file(results: &Path, task: &str, seed: u64) -> PathBuf {
    let slot = coinbench_core::paths::run_slot("tiny", task, "random-init-vit-ti-frozen", seed);
    results.join("runs").join(slot).with_extension("json")
}

/// `coinbench` writing under `results`.
fn coinbench(results: &Path) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_coinbench"));
    command.env("COINBENCH_RESULTS", results);
    command
}

fn ok(output: Output, what: &str) -> String {
    let stdout = String::from_utf8_lossy(&output.stdout).to_string();
    assert!(output.status.success(), "{what} failed:\n{stdout}\n{}", String::from_utf8_lossy(&output.stderr));
    stdout
}

/// A fresh results directory inside target/ (array tasks on a real cluster run on
/// other nodes; the target directory is where a shared filesystem is likeliest).
pub(crate) fn fresh_dir(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    if dir.exists() {
        std::fs::remove_dir_all(&dir).unwrap();
    }
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn status(results: &Path) -> Value {
    status_of(results, &spec())
}

/// `sweep status --json` of the sweep file `sweep` under `results`.
fn status_of(results: &Path, sweep: &Path) -> Value {
    let out = coinbench(results).args(["sweep", "status"]).arg(sweep).arg("--json").output().unwrap();
    serde_json::from_str(&ok(out, "sweep status")).unwrap()
}

fn states(status: &Value) -> Vec<String> {
    status["runs"].as_array().unwrap().iter().map(|r| r["state"].as_str().unwrap().to_string()).collect()
}

fn attempts(results: &Path, id: &str) -> Vec<Value> {
    let dir = results.join("sweeps/runs").join(id).join("attempts");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .map(|d| d.flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|x| x == "json")).collect())
        .unwrap_or_default();
    files.sort();
    files.iter().map(|p| serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()).collect()
}

fn slurm(program: &str, args: &[&str]) -> String {
    let out = Command::new(program).args(args).output().unwrap_or_else(|e| panic!("{program}: {e}"));
    ok(out, program)
}

pub(crate) fn require_slurm() {
    let answers = Command::new("sinfo").args(["-h", "-o", "%T"]).output().is_ok_and(|o| o.status.success());
    assert!(
        answers,
        "these tests run a sweep on a real Slurm cluster and none answers `sinfo`: `make slurm-up` starts a \
         single-node one on this machine (as root; installs slurm-wlm and munge on Debian), or point SLURM_CONF \
         at a cluster that shares this checkout's filesystem"
    );
}

fn wait_until(what: &str, limit: Duration, mut done: impl FnMut() -> bool) {
    let start = Instant::now();
    while !done() {
        assert!(start.elapsed() < limit, "timed out after {limit:?} waiting for {what}");
        std::thread::sleep(Duration::from_millis(500));
    }
}

fn wait_for_job(job: &str) {
    wait_until(&format!("job {job} to leave the queue"), Duration::from_secs(600), || {
        slurm("squeue", &["-h", "-j", job, "-o", "%i"]).trim().is_empty()
    });
}

fn submitted_job(stdout: &str) -> String {
    let rest = stdout.split("submitted job ").nth(1).unwrap_or_else(|| panic!("no job id in `{stdout}`"));
    rest.split(':').next().unwrap().to_string()
}

fn mtime(path: &Path) -> SystemTime {
    std::fs::metadata(path).unwrap().modified().unwrap()
}

/// The tiny sweep sent through sbatch; one array task cancelled while it runs; then `sweep resume`.
struct SlurmSweep {
    results: PathBuf,
    cancelled_id: String,
    first_job: String,
    resume_job: String,
    resume_stdout: String,
    /// Before the resume: each complete run's result file and completion record, with their mtimes.
    finished_before_resume: BTreeMap<PathBuf, SystemTime>,
    /// The cancelled run's result file right after the cancellation, if it had one.
    cancelled_result_after_cancel: Option<Vec<u8>>,
    states_after_cancel: Vec<String>,
    wall_s: f64,
}

fn slurm_sweep() -> &'static SlurmSweep {
    static SWEEP: OnceLock<SlurmSweep> = OnceLock::new();
    SWEEP.get_or_init(|| {
        require_slurm();
        let started = Instant::now();
        let results = fresh_dir("sweep-slurm");
        let out = coinbench(&results).args(["sweep"]).arg(spec()).args(["--launcher", "slurm"]).output().unwrap();
        let first_job = submitted_job(&ok(out, "sweep --launcher slurm"));
        let script = std::fs::read_to_string(results.join("sweeps/test-tiny/submissions/001/array.sbatch")).unwrap();
        assert!(script.contains("#SBATCH --array=0-3\n") && script.contains("#SBATCH --cpus-per-task=1\n"), "{script}");
        // `gpus: 0`: the tasks hold no GPU and train on the CPU, not on `auto`'s cuda:0.
        assert!(!script.contains("#SBATCH --gres") && script.contains(" --device cpu sweep run-one "), "{script}");

        // Cancel run 0 while it trains: once its array task has started an attempt and the
        // run has written its first (`running`) result, so that the test knows which case
        // it checks: a result file that exists and must not read as complete.
        let initial = status(&results);
        let cancelled_id = initial["runs"][0]["id"].as_str().unwrap().to_string();
        wait_until("array task 0 to start", Duration::from_secs(120), || !attempts(&results, &cancelled_id).is_empty());
        wait_until("run 0 to write its running result", Duration::from_secs(120), || {
            result_file(&results, FIRST_TASK, 100).exists()
        });
        slurm("scancel", &[&format!("{first_job}_0")]);
        wait_for_job(&first_job);
        let after_cancel = status(&results);
        let cancelled_result_after_cancel = std::fs::read(result_file(&results, FIRST_TASK, 100)).ok();

        let mut finished_before_resume = BTreeMap::new();
        for run in after_cancel["runs"].as_array().unwrap().iter().filter(|r| r["state"] == "complete") {
            let dir = results.join("sweeps/runs").join(run["id"].as_str().unwrap());
            let completion: Value =
                serde_json::from_str(&std::fs::read_to_string(dir.join("complete.json")).unwrap()).unwrap();
            for path in [PathBuf::from(completion["result"].as_str().unwrap()), dir.join("complete.json")] {
                finished_before_resume.insert(path.clone(), mtime(&path));
            }
        }

        let out = coinbench(&results).args(["sweep", "resume"]).arg(spec()).output().unwrap();
        let resume_stdout = ok(out, "sweep resume");
        let resume_job = submitted_job(&resume_stdout);
        wait_for_job(&resume_job);
        SlurmSweep {
            results,
            cancelled_id,
            first_job,
            resume_job,
            resume_stdout,
            finished_before_resume,
            cancelled_result_after_cancel,
            states_after_cancel: states(&after_cancel),
            wall_s: started.elapsed().as_secs_f64(),
        }
    })
}

#[test]
fn a_tiny_sweep_through_sbatch_produces_every_result_and_the_tables_include_them() {
    let sweep = slurm_sweep();
    eprintln!("slurm sweep with one cancellation and a resume: {:.0} s", sweep.wall_s);
    let (runs, warnings) = load_runs(&sweep.results.join("runs"));
    assert!(warnings.is_empty(), "{warnings:?}");
    let mut cells: Vec<(String, u64)> = runs.iter().map(|r| (r.task.clone(), r.seed)).collect();
    cells.sort();
    assert_eq!(
        cells,
        [
            ("dmc-reacher-easy".to_string(), 100),
            ("dmc-reacher-easy".to_string(), 200),
            ("dmc-walker-stand".to_string(), 100),
            ("dmc-walker-stand".to_string(), 200)
        ]
    );
    // tiny evaluates after epochs 2 and 3.
    assert!(runs.iter().all(|r| r.preset == "tiny" && r.evaluations.len() == 2 && r.best.is_some()));
    assert_eq!(states(&status(&sweep.results)), ["complete"; 4]);

    // Without --results/--out, tables read and write under COINBENCH_RESULTS like every command.
    let tables = sweep.results.join("tables");
    let out = coinbench(&sweep.results).arg("tables").args(["--no-plots", "--expected-seeds", "2"]).output().unwrap();
    ok(out, "tables");
    let per_task = std::fs::read_to_string(tables.join("tiny/per_task.md")).unwrap();
    assert!(per_task.contains("preset `tiny` (4 runs)"), "{per_task}");
    let row = per_task.lines().find(|l| l.starts_with("| Random-init ViT-Ti Frozen")).expect("the sweep's row");
    let filled: Vec<&str> = row.split('|').map(str::trim).filter(|c| c.contains('±')).collect();
    assert_eq!(filled.len(), 2, "one cell per task: {row}");
    assert!(!row.contains("seeds]"), "every cell has both seeds: {row}");
}

#[test]
fn a_cancelled_array_task_is_resumed_and_no_finished_run_is_repeated() {
    let sweep = slurm_sweep();
    // Cancelled mid-run: it reads as interrupted, the other three as complete.
    assert_eq!(sweep.states_after_cancel, ["interrupted", "complete", "complete", "complete"]);
    let bytes = sweep.cancelled_result_after_cancel.as_ref().expect("run 0 was cancelled after writing its result");
    let read = parse_run(bytes);
    assert!(
        matches!(read, Err(coinbench_report::schema::Problem::Partial { status: "running" })),
        "a cancelled run's result file must read as running, not complete: {:?}",
        read.map(|r| r.status)
    );
    // The resume submitted exactly the cancelled run.
    assert!(sweep.resume_stdout.contains(": 1 array tasks"), "{}", sweep.resume_stdout);
    let script = std::fs::read_to_string(sweep.results.join("sweeps/test-tiny/submissions/002/array.sbatch")).unwrap();
    assert!(script.contains("#SBATCH --array=0\n"), "{script}");

    let tries = attempts(&sweep.results, &sweep.cancelled_id);
    assert_eq!(tries.len(), 2, "{tries:?}");
    assert_eq!(tries[0]["slurm_task"], format!("{}_0", sweep.first_job));
    assert!(tries[0]["outcome"].is_null(), "the cancelled attempt never finished: {:?}", tries[0]);
    assert_eq!(tries[1]["slurm_task"], format!("{}_0", sweep.resume_job));
    assert_eq!(tries[1]["outcome"], "complete");
    assert_eq!(device_of(&tries[1]), "cpu", "a run of `gpus: 0` trains on the CPU: {:?}", tries[1]);

    let status = status(&sweep.results);
    for run in status["runs"].as_array().unwrap().iter().skip(1) {
        assert_eq!(attempts(&sweep.results, run["id"].as_str().unwrap()).len(), 1, "run {} ran again", run["index"]);
    }
    assert_eq!(sweep.finished_before_resume.len(), 6, "three finished runs, a result and a record each");
    for (path, before) in &sweep.finished_before_resume {
        assert_eq!(mtime(path), *before, "{} was rewritten by the resume", path.display());
    }
}

/// The `--device` an attempt's `coinbench train` was given.
fn device_of(attempt: &Value) -> String {
    let command: Vec<&str> = attempt["command"].as_array().unwrap().iter().map(|a| a.as_str().unwrap()).collect();
    let at = command.iter().position(|a| *a == "--device").expect("the sweep passes --device");
    command[at + 1].to_string()
}

fn sha256_file(path: &Path) -> String {
    hex::encode(Sha256::digest(std::fs::read(path).unwrap()))
}

/// The local launcher on the sweep's first task (both seeds: a pool of two runs at a
/// time, the smallest grid that shows both launchers give the same runs), after the
/// Slurm sweep (not beside it: 2 cores). Returns the results directory and the spec.
pub(crate) fn local_sweep() -> &'static (PathBuf, PathBuf) {
    static LOCAL: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    LOCAL.get_or_init(|| {
        slurm_sweep();
        let local = fresh_dir("sweep-local");
        let mut one_task: Value = serde_json::from_str(&std::fs::read_to_string(spec()).unwrap()).unwrap();
        one_task["tasks"] = serde_json::json!([FIRST_TASK]);
        let path = local.join("test-tiny-one-task.json");
        std::fs::write(&path, serde_json::to_string(&one_task).unwrap()).unwrap();
        let started = Instant::now();
        let out = coinbench(&local).arg("sweep").arg(&path).args(["--launcher", "local"]).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr).to_string();
        ok(out, "sweep --launcher local");
        // One CPU a run (test-tiny's resources): as many at a time as the machine has cores.
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let expected = format!("local launcher: 2 runs, {} at a time", cores.min(2));
        assert!(stderr.contains(&expected), "{cores} cores, 1 CPU a run: expected `{expected}` in\n{stderr}");
        eprintln!("local sweep: {:.0} s", started.elapsed().as_secs_f64());
        (local, path)
    })
}

#[test]
fn the_local_launcher_gives_the_same_results_as_slurm() {
    let sweep = slurm_sweep();
    let (local, local_spec) = local_sweep();
    let local_status = status_of(local, local_spec);
    assert_eq!(states(&local_status), ["complete"; 2]);
    // The pool gave each `gpus: 0` run `--device cpu`, and its run-one passed it on to train.
    for run in local_status["runs"].as_array().unwrap() {
        let tries = attempts(local, run["id"].as_str().unwrap());
        assert_eq!(device_of(&tries[0]), "cpu", "{tries:?}");
    }

    let (local_runs, warnings) = load_runs(&local.join("runs"));
    assert!(warnings.is_empty(), "{warnings:?}");
    assert_eq!(local_runs.len(), 2);
    for l in &local_runs {
        let bytes = std::fs::read(result_file(&sweep.results, &l.task, l.seed)).unwrap();
        let s = parse_run(&bytes).unwrap();
        assert_eq!((&s.task, s.seed), (&l.task, l.seed));
        assert_eq!(
            s.config["demo_frames_sha256"], l.config["demo_frames_sha256"],
            "{} {}: other demos",
            s.task, s.seed
        );
        let scores = |r: &coinbench_report::RunResult| {
            r.evaluations.iter().map(|e| (e.epoch, e.score, e.episode_scores.clone())).collect::<Vec<_>>()
        };
        assert_eq!(scores(&s), scores(l), "{} seed {}", s.task, s.seed);
        // The trained policy itself, bit for bit: same thread count under both launchers.
        let policy = |root: &Path| {
            let slot = coinbench_core::paths::run_slot("tiny", &s.task, "random-init-vit-ti-frozen", s.seed);
            root.join("checkpoints").join(slot).join("policy.safetensors")
        };
        assert_eq!(sha256_file(&policy(&sweep.results)), sha256_file(&policy(local)), "{} seed {}", s.task, s.seed);
    }

    // Launching again finds nothing to do.
    let out = coinbench(local).arg("sweep").arg(local_spec).output().unwrap();
    assert!(out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("2 complete, 0 queued or running, 0 out of retries; 0 to launch")
    );
}

/// Copies every run file (`*.json`, `*.metrics.jsonl`) under `from` to the same place under `to`.
fn copy_run_files(from: &Path, to: &Path) {
    for entry in std::fs::read_dir(from).unwrap().flatten() {
        let (path, target) = (entry.path(), to.join(entry.file_name()));
        if path.is_dir() {
            copy_run_files(&path, &target);
        } else if path.extension().is_some_and(|x| x == "json" || x == "jsonl") {
            std::fs::create_dir_all(to).unwrap();
            std::fs::copy(&path, &target).unwrap();
        }
    }
}

/// A sweep's run files copied into another results directory (another machine, a
/// clone) are its runs there: nothing is launched again, and a copied result whose
/// preset settings differ from the sweep's is not taken for its run.
#[test]
fn copied_run_files_are_adopted_and_a_result_of_other_settings_is_not() {
    let sweep = slurm_sweep();
    let copy = fresh_dir("sweep-adopted");
    copy_run_files(&sweep.results.join("runs"), &copy.join("runs"));
    assert_eq!(states(&status(&copy)), ["complete"; 4]);
    let out = coinbench(&copy).args(["sweep", "--dry-run"]).arg(spec()).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    ok(out, "sweep --dry-run");
    assert!(stderr.contains("4 complete, 0 queued or running, 0 out of retries; 0 to launch"), "{stderr}");

    let changed = result_file(&copy, FIRST_TASK, 100);
    let mut result: Value = serde_json::from_str(&std::fs::read_to_string(&changed).unwrap()).unwrap();
    let epochs = result["config"]["preset"]["epochs"].as_u64().expect("the result records its preset's epochs");
    result["config"]["preset"]["epochs"] = (epochs + 1).into();
    std::fs::write(&changed, serde_json::to_vec(&result).unwrap()).unwrap();
    let after = states(&status(&copy));
    assert_eq!(after.iter().filter(|s| *s == "complete").count(), 3, "{after:?}");
}

#[test]
fn the_shipped_sweeps_expand_to_the_papers_grids_and_a_dry_run_writes_nothing() {
    let results = fresh_dir("sweep-dry-run");
    // (sweep, runs: rows × 12 tasks × 3 seeds, a line of its sbatch script)
    let expected = [
        ("main", 13 * 36, "#SBATCH --time=24:00:00"),
        ("adapters-finetune", 10 * 36, "#SBATCH --gres=gpu:1"),
        ("adapters-peft", 10 * 36, "#SBATCH --mem=64G"),
        ("feature-pyramid", 6 * 36, "#SBATCH --cpus-per-task=8"),
        ("scaling", 4 * 36, "#SBATCH --time=48:00:00"),
        ("finetuning-strategy", 5 * 36, "#SBATCH --gres=gpu:1"),
    ];
    for (name, runs, line) in expected {
        let out = coinbench(&results)
            .env("COINBENCH_WEIGHTS", "/checkpoints")
            .arg("sweep")
            .arg(root().join(format!("envs/sweeps/{name}.json")))
            .args(["--dry-run", "--launcher", "slurm"])
            .output()
            .unwrap();
        let stdout = ok(out, name);
        let listed = stdout.lines().filter(|l| l.contains(" seed ")).count();
        assert_eq!(listed, runs, "{name}");
        assert!(
            stdout.contains(&format!("#SBATCH --array=0-{}\n", runs - 1)) && stdout.contains(line),
            "{name}:\n{stdout}"
        );
    }
    // The parent's --device cpu reaches the runs: GPU sweeps then ask Slurm for no GPU.
    let on_cpu = coinbench(&results)
        .env("COINBENCH_WEIGHTS", "/checkpoints")
        .args(["sweep", "--device", "cpu"])
        .arg(root().join("envs/sweeps/adapters-finetune.json"))
        .args(["--dry-run", "--launcher", "slurm"])
        .output()
        .unwrap();
    let stdout = ok(on_cpu, "--device cpu");
    assert!(!stdout.contains("#SBATCH --gres") && stdout.contains(" --device cpu sweep run-one "), "{stdout}");
    let ablation = coinbench(&results)
        .env("COINBENCH_WEIGHTS", "/checkpoints")
        .arg("sweep")
        .arg(root().join("envs/sweeps/finetuning-strategy.json"))
        .arg("--dry-run")
        .output()
        .unwrap();
    let stdout = ok(ablation, "finetuning-strategy");
    for preset in ["[paper]", "[paper-ft-plain]", "[paper-ft-wd]", "[paper-ft-wd-cosine]"] {
        assert!(stdout.lines().filter(|l| l.ends_with(preset)).count() >= 36, "{preset}:\n{stdout}");
    }
    // A learning-rate sweep is one file: the `set` axis, each value passed to `train --set`;
    // `--set` on the command line changes every run and names the sweep's record apart.
    let lr = root().join("envs/sweeps/smoke-policy-lr.json");
    let stdout = ok(coinbench(&results).arg("sweep").arg(&lr).arg("--dry-run").output().unwrap(), "lr");
    for rate in ["0.003", "0.001", "0.0003"] {
        let with_rate = format!("[smoke --set policy_lr={rate}]");
        assert_eq!(stdout.lines().filter(|l| l.ends_with(&with_rate)).count(), 3, "{rate}:\n{stdout}");
    }
    let args = ["sweep", "status", lr.to_str().unwrap(), "--set", "epochs=5", "--json"];
    let status: Value = serde_json::from_str(&ok(coinbench(&results).args(args).output().unwrap(), "--set")).unwrap();
    let runs = status["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 9);
    assert!(runs.iter().all(|r| r["run"].as_str().unwrap().contains("--set epochs=5 --set policy_lr=")), "{status}");
    assert!(!results.join("sweeps").exists(), "a dry run writes nothing");
}

#[test]
fn bad_sweep_files_are_refused_with_the_reason_and_nothing_is_written() {
    let results = fresh_dir("sweep-bad");
    let good: Value = serde_json::from_str(&std::fs::read_to_string(spec()).unwrap()).unwrap();
    type Edit = Box<dyn Fn(&mut Value)>;
    let cases: [(&str, Edit); 5] = [
        ("unknown task `metaworld-door`", Box::new(|s| s["tasks"][0] = "metaworld-door".into())),
        ("which `weights` does not name", Box::new(|s| s["rows"][0]["weights"] = "mvp".into())),
        (
            "${NO_SUCH_WEIGHTS_DIR}, which is not set",
            Box::new(|s| {
                s["weights"] = serde_json::json!({"mvp": "mvp:${NO_SUCH_WEIGHTS_DIR}/mvp.pth"});
                s["rows"][0]["weights"] = "mvp".into();
            }),
        ),
        ("unknown preset `tiny-typo`", Box::new(|s| s["preset"] = "tiny-typo".into())),
        ("unknown field `seed`", Box::new(|s| s["seed"] = 100.into())),
    ];
    for (message, edit) in cases {
        let mut bad = good.clone();
        edit(&mut bad);
        let path = results.join("bad.json");
        std::fs::write(&path, serde_json::to_string(&bad).unwrap()).unwrap();
        let out = coinbench(&results).env_remove("NO_SUCH_WEIGHTS_DIR").arg("sweep").arg(&path).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && stderr.contains(message), "expected `{message}`:\n{stderr}");
    }
    assert!(!results.join("sweeps").exists() && !results.join("runs").exists());
}

#[test]
fn a_failing_run_is_tried_retries_plus_one_times_and_then_left_alone() {
    // The local sweep's results hold the task's demos, so each attempt fails fast, at the weights.
    let (results, _) = local_sweep();
    let mut failing: Value = serde_json::from_str(&std::fs::read_to_string(spec()).unwrap()).unwrap();
    failing["name"] = "test-tiny-failing".into();
    failing["tasks"] = serde_json::json!([FIRST_TASK]);
    failing["seeds"] = serde_json::json!([100]);
    failing["weights"] = serde_json::json!({"missing": "/nonexistent/vit-ti16.safetensors"});
    failing["rows"][0]["weights"] = "missing".into();
    failing["retries"] = 1.into();
    let path = results.join("failing.json");
    std::fs::write(&path, serde_json::to_string(&failing).unwrap()).unwrap();

    let out = coinbench(results).arg("sweep").arg(&path).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("1 of 1 runs did not complete"), "{stderr}");
    let run = status_of(results, &path)["runs"][0].clone();
    assert_eq!(
        (run["state"].as_str(), run["failures"].as_u64(), run["exhausted"].as_bool()),
        (Some("failed"), Some(2), Some(true))
    );
    let id = run["id"].as_str().unwrap();
    let tries = attempts(results, id);
    assert_eq!(tries.len(), 2, "one try and one retry: {tries:?}");
    assert!(tries.iter().all(|a| a["outcome"] == "failed" && a["exit_code"] == 1));
    let log = std::fs::read_to_string(results.join("sweeps/runs").join(id).join("attempts/002.log")).unwrap();
    assert!(log.contains("/nonexistent/vit-ti16.safetensors"), "the trainer's error is in the log:\n{log}");

    // Out of retries: launching again leaves it; more retries give it one more try.
    let out = coinbench(results).arg("sweep").arg(&path).output().unwrap();
    assert!(out.status.success() && String::from_utf8_lossy(&out.stderr).contains("1 out of retries"));
    assert_eq!(attempts(results, id).len(), 2);
    let out = coinbench(results).arg("sweep").arg(&path).args(["--retries", "2"]).output().unwrap();
    assert!(!out.status.success());
    assert_eq!(attempts(results, id).len(), 3);
}
