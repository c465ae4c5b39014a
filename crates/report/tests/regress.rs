//! The statistics of the nightly regression: unchanged passes, a clear drop is
//! flagged, a drop within the episodes' noise passes; success rates and returns.

use coinbench_core::Metric;
use coinbench_report::regress::{compare, Baseline, BaselineEntry, Outcome, Report, Thresholds};
use std::path::PathBuf;

fn successes(k: usize, n: usize) -> Vec<f64> {
    (0..n).map(|i| if i < k { 100.0 } else { 0.0 }).collect()
}

fn success_entry(k: usize) -> BaselineEntry {
    BaselineEntry::new(
        PathBuf::from("results/checkpoints/hammer.safetensors"),
        "metaworld-hammer",
        Metric::Success,
        vec![1000],
        25,
        successes(k, 25),
    )
    .unwrap()
}

/// Ten normalised returns around `centre` with per-episode sample std ≈ 3.2.
fn returns(centre: f64) -> Vec<f64> {
    [-4.0, 3.0, -2.0, 5.0, 0.0, -3.0, 2.0, -5.0, 4.0, 0.0].iter().map(|d| centre + d).collect()
}

fn return_entry(scores: Vec<f64>) -> BaselineEntry {
    BaselineEntry::new(
        PathBuf::from("results/checkpoints/walker.safetensors"),
        "dmc-walker-walk",
        Metric::NormalizedReturn,
        vec![1000],
        10,
        scores,
    )
    .unwrap()
}

fn outcome(entry: &BaselineEntry, current: &[f64]) -> Outcome {
    compare(entry, current, &Thresholds::default()).unwrap().outcome
}

#[test]
fn success_rates() {
    let base = success_entry(24);
    assert_eq!(outcome(&base, &successes(24, 25)), Outcome::Pass, "unchanged");
    assert_eq!(outcome(&base, &successes(22, 25)), Outcome::Pass, "24 → 22 of 25 is within noise");
    assert_eq!(outcome(&base, &successes(12, 25)), Outcome::Regressed, "24 → 12 of 25");
    assert_eq!(outcome(&base, &successes(25, 25)), Outcome::Pass, "one more success");
    assert_eq!(outcome(&success_entry(12), &successes(24, 25)), Outcome::Improved);
    // A different number of episodes is compared as such (the interval widens with fewer).
    assert_eq!(outcome(&base, &successes(9, 10)), Outcome::Pass);
    assert_eq!(outcome(&base, &successes(40, 100)), Outcome::Regressed);

    let v = compare(&base, &successes(12, 25), &Thresholds::default()).unwrap();
    assert_eq!((v.baseline_successes, v.current_successes), (Some(24), Some(12)));
    assert!((v.delta + 48.0).abs() < 1e-9);
    assert!(v.delta_low < v.delta && v.delta < v.delta_high && v.delta_high < 0.0, "{v:?}");
}

#[test]
fn normalised_returns() {
    let base = return_entry(returns(80.0));
    assert_eq!(outcome(&base, &returns(80.0)), Outcome::Pass, "unchanged");
    // Band: 1.645 · √(2 · 10.0/10) ≈ 2.3 points.
    assert_eq!(outcome(&base, &returns(78.5)), Outcome::Pass, "1.5 points is within noise");
    assert_eq!(outcome(&base, &returns(70.0)), Outcome::Regressed, "10 points down");
    assert_eq!(outcome(&base, &returns(90.0)), Outcome::Improved);

    // A deterministic task (std 0): the minimum band of 1 point still absorbs numerical noise.
    let flat = return_entry(vec![50.0; 10]);
    assert_eq!(outcome(&flat, &[49.5; 10]), Outcome::Pass);
    assert_eq!(outcome(&flat, &[48.0; 10]), Outcome::Regressed);
}

#[test]
fn scores_that_cannot_be_compared_are_errors() {
    let base = success_entry(24);
    assert!(compare(&base, &[], &Thresholds::default()).is_err());
    assert!(compare(&base, &[100.0, 1.0], &Thresholds::default()).is_err(), "success scores are 0 or 100");
    assert!(BaselineEntry::new(PathBuf::from("x"), "t", Metric::Success, vec![1], 25, successes(3, 5)).is_err());
}

#[test]
fn baseline_round_trip_update_and_report() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("baselines").join("nightly.json");
    let baseline = Baseline::new(vec![success_entry(24), return_entry(returns(80.0))]);
    baseline.save(&path).unwrap();
    let loaded = Baseline::load(&path).unwrap();
    assert_eq!(loaded, baseline);

    // A degraded checkpoint, an unchanged one, and one that could not be evaluated.
    let current = vec![Ok(successes(12, 25)), Ok(returns(80.0))];
    let report = Report::build(&path, &loaded, &current, Thresholds::default()).unwrap();
    assert!(report.failed());
    assert_eq!(report.rows[0].outcome(), Outcome::Regressed);
    assert_eq!(report.rows[1].outcome(), Outcome::Pass);
    let text = report.to_string();
    assert!(text.contains("REGRESSED") && text.contains("96.0 (24/25)") && text.contains("48.0 (12/25)"), "{text}");
    assert!(text.ends_with("1 passed, 0 improved, 1 regressed, 0 errors\n"), "{text}");
    let json: serde_json::Value = serde_json::from_str(&report.to_json()).unwrap();
    assert_eq!(json["schema"], "coinbench.regress/1");
    assert_eq!(json["rows"][0]["verdict"]["outcome"], "regressed");

    let unchanged = vec![Ok(successes(24, 25)), Ok(returns(80.0))];
    assert!(!Report::build(&path, &loaded, &unchanged, Thresholds::default()).unwrap().failed());

    let missing = vec![Err("checkpoint not found".to_string()), Ok(returns(80.0))];
    let report = Report::build(&path, &loaded, &missing, Thresholds::default()).unwrap();
    assert!(report.failed());
    assert!(report.to_string().contains("ERROR: checkpoint not found"));

    // --update records the new scores for the same checkpoints, seeds and episodes, and
    // the device each was measured on (kept where the evaluation did not say).
    let updated = loaded.updated(&[(successes(20, 25), Some("Cuda(0)".into())), (returns(75.0), None)]).unwrap();
    assert_eq!(updated.entries[0].score, 80.0);
    assert_eq!(
        (updated.entries[0].device.as_deref(), &updated.entries[1].device),
        (Some("Cuda(0)"), &loaded.entries[1].device)
    );
    assert_eq!(updated.entries[0].seeds, loaded.entries[0].seeds);
    updated.save(&path).unwrap();
    assert_eq!(Baseline::load(&path).unwrap().entries[1].score, 75.0);
}

#[test]
fn a_baseline_with_another_schema_is_refused_with_its_name() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("old.json");
    std::fs::write(&path, r#"{"schema": "coinbench.baseline/0", "created": "", "entries": []}"#).unwrap();
    let err = format!("{:#}", Baseline::load(&path).unwrap_err());
    assert!(err.contains("old.json") && err.contains("coinbench.baseline/0"), "{err}");
}

/// The example shipped in results/baselines documents the format; it must stay loadable.
#[test]
fn the_shipped_example_baseline_loads() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../results/baselines/example.json");
    let baseline = Baseline::load(&path).unwrap();
    assert_eq!(baseline.entries.len(), 2);
    assert_eq!(baseline.entries[0].total_episodes(), 25);
    // A checkpoint is a directory (config.json, encoder and policy safetensors), named as runs name it.
    for entry in &baseline.entries {
        let slot = entry.checkpoint.strip_prefix("results/checkpoints").expect("under results/checkpoints/");
        assert!(slot.extension().is_none() && slot.ends_with("seed100"), "{}", entry.checkpoint.display());
    }
}

#[test]
fn a_missing_baseline_says_how_to_record_one() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("nightly.json");
    let err = format!("{:#}", Baseline::load(&path).unwrap_err());
    assert!(err.contains("there is no baseline") && err.contains("--add results/checkpoints/"), "{err}");
}
