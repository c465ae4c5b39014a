//! The nightly regression as a lab runs it: three nights of `coinbench regress` on two
//! real tiny checkpoints (the local sweep's walker-stand seeds, shared with the sweep
//! tests rather than trained again), the first night started by the committed crontab's
//! own command line in cron's bare environment. Before the third night one checkpoint's
//! policy is degraded in place and a mujoco version is planted where the evaluating
//! process reads its library versions (a dist-info on PYTHONPATH); the night must exit 3,
//! and its history, blame, JUnit XML and trend plots must say so. The same baseline then
//! goes through the real single-node Slurm as a two-task array, and the committed
//! systemd units and scrontab line are checked as far as this machine can.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use coinbench_report::history::{load_history, NightRecord};
use coinbench_report::regress::Outcome;
use serde_json::Value;

use crate::common::{coinbench, skip};
use crate::sweep::{fresh_dir, local_sweep, require_slurm, FIRST_TASK};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").canonicalize().unwrap()
}

fn scheduling_file(name: &str) -> PathBuf {
    root().join("envs/nightly").join(name)
}

/// The mujoco version the third night's evaluations read (the real one is 3.x).
const PLANTED_MUJOCO: &str = "99.0.0";

/// Runs `command` to its end or kills it after `limit`; its output went to files under `dir`.
fn run_with_limit(mut command: Command, dir: &Path, what: &str, limit: Duration) -> Output {
    let (out, err) = (dir.join(format!("{what}.stdout")), dir.join(format!("{what}.stderr")));
    command.stdout(std::fs::File::create(&out).unwrap()).stderr(std::fs::File::create(&err).unwrap());
    let mut child = command.stdin(Stdio::null()).spawn().unwrap_or_else(|e| panic!("{what}: {e}"));
    let started = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if started.elapsed() > limit {
            let _ = child.kill();
            panic!("{what} ran past {limit:?}: {}", std::fs::read_to_string(&err).unwrap_or_default());
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    eprintln!("{what}: {:.0} s, {status}", started.elapsed().as_secs_f64());
    Output { status, stdout: std::fs::read(&out).unwrap(), stderr: std::fs::read(&err).unwrap() }
}

fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// The crontab's variable lines (NAME=value) and its one job's command.
fn crontab() -> (Vec<(String, String)>, String) {
    let file = std::fs::read_to_string(scheduling_file("crontab")).unwrap();
    let lines = file.lines().map(str::trim).filter(|l| !l.is_empty() && !l.starts_with('#'));
    let (mut variables, mut jobs) = (Vec::new(), Vec::new());
    for line in lines {
        match line.split_once('=') {
            Some((name, value)) if name.chars().all(|c| c.is_ascii_uppercase() || c == '_') => {
                variables.push((name.to_string(), value.to_string()))
            }
            _ => jobs.push(line.splitn(6, ' ').nth(5).expect("five time fields, then the command").to_string()),
        }
    }
    assert_eq!(jobs.len(), 1, "one job in {file}");
    (variables, jobs.remove(0))
}

/// Runs the crontab's command as cron would (only PATH, HOME, SHELL and the crontab's
/// own variables), with its two paths pointing at this checkout and at `results`.
fn cron_night(results: &Path) -> Output {
    let (variables, command) = crontab();
    let names: Vec<&str> = variables.iter().map(|v| v.0.as_str()).collect();
    assert_eq!(names, ["COINBENCH_HOME", "COINBENCH_RESULTS"], "the test sets exactly these");
    let mut cron = Command::new("/bin/sh");
    cron.env_clear()
        .env("PATH", "/usr/bin:/bin")
        .env("HOME", results)
        .env("SHELL", "/bin/sh")
        .env("COINBENCH_HOME", root())
        .env("COINBENCH_RESULTS", results)
        .current_dir(results)
        .args(["-c", &command]);
    run_with_limit(cron, results, "night-1-cron", Duration::from_secs(300))
}

/// Pins every actuator of a walker policy at a limit (the last layer's biases pushed
/// far out): 29 → 18 on the baseline's episodes, a drop its noise does not explain.
fn degrade(checkpoint: &Path) {
    let file = checkpoint.join("policy.safetensors");
    let mut tensors = tch::Tensor::read_safetensors(&file).unwrap();
    let bias = tensors.iter_mut().find(|(name, _)| name == "policy.fc3.bias").expect("the policy's output layer");
    let push = tch::Tensor::from_slice(&[5.0f32, 5.0, -5.0, 5.0, 5.0, -5.0]);
    bias.1 = &bias.1 + push;
    tch::Tensor::write_safetensors(&tensors, &file).unwrap();
}

/// A directory that, first on PYTHONPATH, makes `importlib.metadata` report mujoco
/// `PLANTED_MUJOCO` (the real package still imports: a dist-info holds no code).
fn planted_mujoco(results: &Path) -> PathBuf {
    let dir = results.join("planted");
    let info = dir.join(format!("mujoco-{PLANTED_MUJOCO}.dist-info"));
    std::fs::create_dir_all(&info).unwrap();
    std::fs::write(info.join("METADATA"), format!("Metadata-Version: 2.1\nName: mujoco\nVersion: {PLANTED_MUJOCO}\n"))
        .unwrap();
    dir
}

struct Nights {
    results: PathBuf,
    baseline: PathBuf,
    /// The degraded one: night 3 regresses it.
    degraded: PathBuf,
    kept: PathBuf,
    outputs: Vec<Output>,
}

fn report_args(results: &Path) -> Vec<String> {
    let nightly = results.join("nightly");
    let junit = nightly.join("junit.xml");
    vec![
        "regress".into(),
        "--report".into(),
        nightly.display().to_string(),
        "--junit".into(),
        junit.display().to_string(),
    ]
}

fn nights() -> &'static Nights {
    static NIGHTS: OnceLock<Nights> = OnceLock::new();
    NIGHTS.get_or_init(|| {
        require_slurm();
        let (sweep, _) = local_sweep();
        let results = fresh_dir("nightly");
        let trained = sweep.join("checkpoints/tiny").join(FIRST_TASK).join("random-init-vit-ti-frozen");
        let (kept, degraded) = (results.join("checkpoints/walker-a"), results.join("checkpoints/walker-b"));
        for (from, to) in [(trained.join("seed100"), &kept), (trained.join("seed200"), &degraded)] {
            std::fs::create_dir_all(to).unwrap();
            for file in ["config.json", "encoder.safetensors", "policy.safetensors"] {
                std::fs::copy(from.join(file), to.join(file)).unwrap();
            }
        }
        let baseline = results.join("baselines/nightly.json");
        let mut add = coinbench(&results);
        add.args(["regress", "--baseline"]).arg(&baseline).arg("--add").arg(&kept).arg("--add").arg(&degraded);
        add.args(["--seeds", "100", "--episodes", "2", "--quiet"]);
        let added = run_with_limit(add, &results, "add", Duration::from_secs(300));
        assert!(added.status.success(), "regress --add: {}", text(&added.stderr));

        let mut outputs = vec![cron_night(&results)];
        // Night 2 on the cluster: each checkpoint an array task, the verdicts gathered here.
        let mut night = coinbench(&results);
        night.args(report_args(&results)).args(["--launcher", "slurm"]);
        outputs.push(run_with_limit(night, &results, "night-2-slurm", Duration::from_secs(400)));
        degrade(&degraded);
        let planted = planted_mujoco(&results);
        let mut night = coinbench(&results);
        night.args(report_args(&results)).env("PYTHONPATH", &planted);
        outputs.push(run_with_limit(night, &results, "night-3", Duration::from_secs(300)));
        Nights { results, baseline, degraded, kept, outputs }
    })
}

fn outcomes(night: &NightRecord) -> Vec<Outcome> {
    night.checkpoints.iter().map(|c| c.outcome).collect()
}

/// Pixels of `rgb` in an 8-bit RGB or RGBA PNG.
fn pixels_of(png_file: &Path, rgb: (u8, u8, u8)) -> usize {
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(png_file).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    let channels = info.color_type.samples();
    buf[..info.buffer_size()].chunks(channels).filter(|p| (p[0], p[1], p[2]) == rgb).count()
}

#[test]
fn three_nights_record_their_history_and_the_third_names_the_degraded_checkpoint_and_what_changed() {
    let nights = nights();
    let [one, two, three] = &nights.outputs[..] else { panic!("three nights") };
    for (n, out) in [one, two].iter().enumerate() {
        assert!(out.status.success(), "night {}: {}\n{}", n + 1, text(&out.stdout), text(&out.stderr));
    }
    assert_eq!(three.status.code(), Some(3), "a regression exits 3: {}\n{}", text(&three.stdout), text(&three.stderr));
    let stdout = text(&three.stdout);
    assert!(stdout.contains("1 passed, 0 improved, 1 regressed, 0 errors"), "{stdout}");

    let history = nights.baseline.with_extension("history.jsonl");
    let (records, warnings) = load_history(&history).unwrap();
    assert!(warnings.is_empty(), "{warnings:?}");
    let seen: Vec<Vec<Outcome>> = records.iter().map(outcomes).collect();
    assert_eq!(seen, [vec![Outcome::Pass; 2], vec![Outcome::Pass; 2], vec![Outcome::Pass, Outcome::Regressed]]);
    let mujoco = |night: &NightRecord| night.checkpoints[1].provenance.as_ref().unwrap().libraries["mujoco"].clone();
    let real_mujoco = mujoco(&records[1]);
    assert_eq!((mujoco(&records[0]), mujoco(&records[2])), (real_mujoco.clone(), PLANTED_MUJOCO.to_string()));

    // `--history` prints the three nights; a line torn by a killed writer is skipped, said.
    let table = text(
        &coinbench(&nights.results)
            .args(["regress", "--history", "--baseline"])
            .arg(&nights.baseline)
            .output()
            .unwrap()
            .stdout,
    );
    assert!(
        table.contains("3 nights")
            && table.contains("REGRESSED")
            && table.contains(&nights.degraded.display().to_string()),
        "{table}"
    );
    let torn = nights.results.join("torn/nightly.json");
    std::fs::create_dir_all(torn.parent().unwrap()).unwrap();
    let mut bytes = std::fs::read(&history).unwrap();
    bytes.extend_from_slice(b"{\"schema\":\"coinbench.nightly/1\",\"date\":\"2026-");
    std::fs::write(torn.with_extension("history.jsonl"), bytes).unwrap();
    let out = coinbench(&nights.results).args(["regress", "--history", "--baseline"]).arg(&torn).output().unwrap();
    assert!(out.status.success() && text(&out.stdout).contains("3 nights"), "{}", text(&out.stderr));
    assert!(text(&out.stderr).contains("line 4: not a night record"), "{}", text(&out.stderr));

    // A baseline recorded on another kind of device (a GPU's, here) is not compared unless
    // allowed; the check comes before the evaluation, so the refusal costs no episodes.
    let elsewhere = nights.results.join("elsewhere/nightly.json");
    std::fs::create_dir_all(elsewhere.parent().unwrap()).unwrap();
    let mut recorded: Value = serde_json::from_str(&std::fs::read_to_string(&nights.baseline).unwrap()).unwrap();
    let here = recorded["entries"][0]["device"].as_str().expect("--add records the device").to_string();
    let other = if here == "Cpu" { "Cuda(0)" } else { "Cpu" };
    recorded["entries"][0]["device"] = other.into();
    recorded["entries"].as_array_mut().unwrap().truncate(1);
    std::fs::write(&elsewhere, serde_json::to_string(&recorded).unwrap()).unwrap();
    let out = coinbench(&nights.results).args(["regress", "--quiet", "--baseline"]).arg(&elsewhere).output().unwrap();
    let said = text(&out.stdout);
    assert_eq!(out.status.code(), Some(3), "{said}");
    let refused = format!("evaluated on {here} but its baseline was recorded on {other}");
    assert!(said.contains(&refused) && said.contains("--allow-device-change"), "{said}");

    let report = std::fs::read_to_string(nights.results.join("nightly/report.md")).unwrap();
    let blamed = format!("### `{}` REGRESSED", nights.degraded.display());
    assert!(
        report.contains(&blamed) && !report.contains(&format!("### `{}` REGRESSED", nights.kept.display())),
        "{report}"
    );
    assert!(report.contains("Last passed on night 2"), "{report}");
    assert!(report.contains(&format!("- mujoco: `{real_mujoco}` → `{PLANTED_MUJOCO}`")), "{report}");
    assert!(!report.contains("- harness commit") && !report.contains("- demo set"), "only what changed: {report}");
    let (verdicts, trends) = (report.find("## Tonight's verdicts").unwrap(), report.find("## Trends").unwrap());
    assert!(verdicts < report.find(&blamed).unwrap() && report.find(&blamed).unwrap() < trends, "{report}");

    let xml = std::fs::read_to_string(nights.results.join("nightly/junit.xml")).unwrap();
    let doc = roxmltree::Document::parse(&xml).unwrap_or_else(|e| panic!("{e}: {xml}"));
    let cases: Vec<_> = doc.descendants().filter(|n| n.has_tag_name("testcase")).collect();
    assert_eq!(cases.len(), 2, "{xml}");
    let failed: Vec<_> = cases.iter().filter(|c| c.children().any(|n| n.has_tag_name("failure"))).collect();
    assert_eq!(failed.len(), 1, "{xml}");
    assert_eq!(failed[0].attribute("name"), Some(nights.degraded.display().to_string().as_str()), "{xml}");
    let failure = failed[0].children().find(|n| n.has_tag_name("failure")).unwrap();
    assert!(failure.attribute("message").unwrap().contains("with interval ["), "{xml}");
    let suite = doc.descendants().find(|n| n.has_tag_name("testsuite")).unwrap();
    assert_eq!((suite.attribute("tests"), suite.attribute("failures")), (Some("2"), Some("1")), "{xml}");

    // The degraded checkpoint's trend: its score line drawn in the score colour over three nights.
    let plot = nights.results.join("nightly/trend-2.png");
    assert!(report.contains("(trend-2.png)"), "{report}");
    let c = coinbench_report::trend::score_colour();
    let drawn = pixels_of(&plot, (c.0, c.1, c.2));
    assert!(drawn > 200, "{drawn} pixels of the score colour in {}", plot.display());
}

#[test]
fn the_nightly_on_slurm_checks_two_checkpoints_as_an_array_and_gives_the_local_verdicts() {
    let nights = nights();
    let stderr = text(&nights.outputs[1].stderr);
    assert!(stderr.contains("2 array tasks, one per checkpoint"), "{stderr}");
    let dirs: Vec<PathBuf> = std::fs::read_dir(nights.baseline.with_extension("evaluations"))
        .unwrap()
        .map(|d| d.unwrap().path())
        .filter(|d| d.join("array.sbatch").is_file())
        .collect();
    assert_eq!(dirs.len(), 1, "one night went through sbatch: {dirs:?}");
    let script = std::fs::read_to_string(dirs[0].join("array.sbatch")).unwrap();
    assert!(
        script.contains("#SBATCH --array=0-1\n") && script.contains("--entry \"$SLURM_ARRAY_TASK_ID\""),
        "{script}"
    );
    // Night 1 ran in the local pool and night 2 on Slurm, on the same checkpoints: the
    // same verdicts and, to the bit, the same scores, each in its baseline entry's place.
    let (records, _) = load_history(&nights.baseline.with_extension("history.jsonl")).unwrap();
    let launchers: Vec<&str> = records.iter().map(|r| r.launcher.as_str()).collect();
    assert_eq!(launchers, ["local", "slurm", "local"]);
    let verdicts = |night: &NightRecord| -> Vec<(PathBuf, Outcome, Option<f64>)> {
        night.checkpoints.iter().map(|c| (c.checkpoint.clone(), c.outcome, c.score)).collect()
    };
    assert_eq!(verdicts(&records[1]), verdicts(&records[0]), "Slurm's verdicts are the local pool's");
    let scores: Vec<Option<f64>> = records[0].checkpoints.iter().map(|c| c.score).collect();
    assert_ne!(scores[0], scores[1], "two checkpoints that score apart: a swap would show");
}

#[test]
fn the_systemd_units_verify_and_the_scrontab_line_is_a_valid_job() {
    let checkout = root().display().to_string();
    let tmp = tempfile::tempdir().unwrap();
    let mut units = Vec::new();
    for unit in ["coinbench-nightly.service", "coinbench-nightly.timer"] {
        let text = std::fs::read_to_string(scheduling_file(unit)).unwrap();
        let path = tmp.path().join(unit);
        std::fs::write(&path, text.replace("/srv/coinbench", &checkout)).unwrap();
        units.push(path);
    }
    // The service runs what the crontab runs.
    let (_, cron_command) = crontab();
    let service = std::fs::read_to_string(&units[0]).unwrap();
    let exec = service.lines().find_map(|l| l.strip_prefix("ExecStart=")).expect("an ExecStart line");
    let words =
        |command: &str| command.replace(['"', '{', '}'], "").split_once("coinbench regress").unwrap().1.to_string();
    assert_eq!(words(exec), words(&cron_command), "the service and the crontab run the same regress");
    match Command::new("systemd-analyze").arg("verify").args(&units).output() {
        Ok(out) => assert!(out.status.success() && out.stderr.is_empty(), "{}", text(&out.stderr)),
        Err(e) => skip::skipped(&format!("no systemd-analyze here ({e}); on Debian: apt-get install systemd")),
    }

    let scron = std::fs::read_to_string(scheduling_file("scrontab")).unwrap();
    let options = scron.lines().find_map(|l| l.strip_prefix("#SCRON ")).expect("an #SCRON line");
    let job = scron.lines().find(|l| !l.starts_with('#') && !l.trim().is_empty()).unwrap();
    assert_eq!(job.split_whitespace().take(5).collect::<Vec<_>>(), ["30", "2", "*", "*", "*"], "{job}");
    let command = job.splitn(6, ' ').nth(5).unwrap().replace("/srv/coinbench", &checkout);
    assert!(command.contains("--launcher slurm"), "{command}");
    let answers = Command::new("sinfo").args(["-h"]).output().is_ok_and(|o| o.status.success());
    if !answers {
        return skip::skipped("no Slurm cluster answers sinfo: the scrontab job is not test-submitted");
    }
    let mut sbatch = Command::new("sbatch");
    sbatch.arg("--test-only").args(options.split_whitespace()).args(["--wrap", &command]);
    let out = sbatch.output().unwrap();
    assert!(out.status.success(), "sbatch --test-only {options}: {}", text(&out.stderr));
}
