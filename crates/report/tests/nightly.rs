//! The nightly's records without evaluating anything: the history file survives a torn
//! line, the blame names only what changed since the last pass, and the JUnit XML of
//! awkward names parses back to them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use coinbench_core::Metric;
use coinbench_report::blame::{blame, Change};
use coinbench_report::history::{
    append_night, load_history, CheckpointEvaluation, EvalProvenance, NightRecord, HISTORY_SCHEMA,
};
use coinbench_report::junit::junit_xml;
use coinbench_report::regress::{device_kind, Baseline, BaselineEntry, Outcome, Report, Thresholds};

fn entry(checkpoint: &str, scores: Vec<f64>) -> BaselineEntry {
    BaselineEntry::new(PathBuf::from(checkpoint), "dmc-walker-stand", Metric::NormalizedReturn, vec![100], 4, scores)
        .unwrap()
}

fn provenance(torch: &str) -> EvalProvenance {
    let libraries: BTreeMap<String, String> =
        [("torch", torch), ("mujoco", "3.3.0")].iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
    EvalProvenance {
        harness_commit: Some("abc".into()),
        git_dirty: Some(false),
        libraries,
        device: "Cpu".into(),
        renderer: Some("llvmpipe".into()),
        host: "vm".into(),
    }
}

/// A night of the baseline's two entries scoring `current`, evaluated with torch `torch` on demo set `demos`.
fn night(baseline: &Baseline, current: [Vec<f64>; 2], torch: &str, demos: &str) -> NightRecord {
    let scores: Vec<Result<Vec<f64>, String>> = current.iter().cloned().map(Ok).collect();
    let report = Report::build(Path::new("b.json"), baseline, &scores, Thresholds::default()).unwrap();
    let evaluation = CheckpointEvaluation {
        demo_set: Some(demos.into()),
        provenance: Some(provenance(torch)),
        ..CheckpointEvaluation::default()
    };
    NightRecord::new(&report, &[evaluation.clone(), evaluation], Some("abc".into()), "local")
}

#[test]
fn a_torn_history_line_is_skipped_with_a_warning_and_kept() {
    let baseline = Baseline::new(vec![entry("a", vec![50.0, 52.0, 48.0, 50.0]), entry("b", vec![30.0; 4])]);
    let same = || [vec![50.0, 52.0, 48.0, 50.0], vec![30.0; 4]];
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("nightly.history.jsonl");
    append_night(&path, &night(&baseline, same(), "2.5.1", "d1")).unwrap();
    // A writer killed half-way through its line (not ours: ours rewrite the file whole).
    let mut bytes = std::fs::read(&path).unwrap();
    bytes.extend_from_slice(format!("{{\"schema\":\"{HISTORY_SCHEMA}\",\"date\":\"20").as_bytes());
    std::fs::write(&path, &bytes).unwrap();
    append_night(&path, &night(&baseline, same(), "2.5.1", "d1")).unwrap();
    let (nights, warnings) = load_history(&path).unwrap();
    assert_eq!(nights.len(), 2);
    assert_eq!(warnings.len(), 1, "{warnings:?}");
    assert!(warnings[0].contains("line 2: not a night record"), "{warnings:?}");
    assert!(std::fs::read_to_string(&path).unwrap().lines().nth(1).unwrap().ends_with("\"date\":\"20"), "kept");
    assert_eq!(load_history(&dir.path().join("none.jsonl")).unwrap().0, Vec::new(), "no history yet");
}

#[test]
fn the_blame_names_what_changed_since_the_last_pass() {
    let baseline = Baseline::new(vec![entry("a", vec![50.0, 52.0, 48.0, 50.0]), entry("b", vec![30.0; 4])]);
    let passing = night(&baseline, [vec![50.0, 52.0, 48.0, 50.0], vec![30.0; 4]], "2.5.1", "d1");
    let dropped = [vec![20.0, 22.0, 18.0, 20.0], vec![30.0; 4]];
    let tonight = night(&baseline, dropped.clone(), "2.6.0", "d2");
    assert_eq!(tonight.checkpoints[0].outcome, Outcome::Regressed);
    let history = vec![passing.clone(), night(&baseline, dropped, "2.5.1", "d1")];
    let b = blame(&history, &tonight, Path::new("a")).unwrap();
    assert_eq!(b.last_pass, Some((passing.date.clone(), 1)), "night 2 regressed too: night 1 is the last pass");
    let change = |what: &str, then: &str, now: &str| Change { what: what.into(), then: then.into(), now: now.into() };
    assert_eq!(b.changes, [change("demo set", "d1", "d2"), change("torch", "2.5.1", "2.6.0")]);
    assert_eq!(blame(&history, &tonight, Path::new("b")), None, "b passed tonight");
    assert_eq!(blame(&[], &tonight, Path::new("a")).unwrap().last_pass, None, "no earlier night");
    assert_eq!((device_kind("Cuda(1)"), device_kind("Cpu")), ("Cuda", "Cpu"));
}

#[test]
fn junit_xml_escapes_names_and_marks_a_regression_as_a_failure() {
    let odd = "ckpt/<a&b> \"q\"";
    let baseline = Baseline::new(vec![entry(odd, vec![50.0, 52.0, 48.0, 50.0]), entry("b", vec![30.0; 4])]);
    let scores = vec![Ok(vec![20.0, 22.0, 18.0, 20.0]), Err("checkpoint not found".to_string())];
    let report = Report::build(Path::new("b.json"), &baseline, &scores, Thresholds::default()).unwrap();
    let xml = junit_xml(&report).unwrap();
    let doc = roxmltree::Document::parse(&xml).unwrap_or_else(|e| panic!("{e}: {xml}"));
    let names: Vec<&str> =
        doc.descendants().filter(|n| n.has_tag_name("testcase")).filter_map(|n| n.attribute("name")).collect();
    let failures: Vec<&str> =
        doc.descendants().filter(|n| n.has_tag_name("failure")).filter_map(|n| n.attribute("message")).collect();
    let errors = doc.descendants().filter(|n| n.has_tag_name("error")).count();
    assert_eq!(names, [odd, "b"], "{xml}");
    assert_eq!((failures.len(), errors), (1, 1), "{xml}");
    assert!(failures[0].contains("Δ -30.0 with interval ["), "{}", failures[0]);
}
