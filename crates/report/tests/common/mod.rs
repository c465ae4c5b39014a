//! A results directory written the way the trainer writes it, with the bad files
//! a real one collects: corrupt, partial, older-schema, another preset, a missing seed.

#![allow(dead_code)]

use coinbench_core::{Domain, Metric, Strategy};
use coinbench_report::{Evaluation, RunResult, Status, WeightsRecord};
use std::path::{Path, PathBuf};

pub struct Spec<'a> {
    pub task: &'a str,
    pub domain: Domain,
    pub metric: Metric,
    pub model: &'a str,
    pub weights: Option<&'a str>,
    pub strategy: Strategy,
    pub preset: &'a str,
}

/// A complete run whose evaluations at epochs 5, 10, 15 end with `best` as the best score.
pub fn run(spec: &Spec, seed: u64, best: f64) -> RunResult {
    let weights = spec.weights.map(|kind| WeightsRecord {
        kind: kind.to_string(),
        path: format!("/weights/{kind}.pth"),
        sha256: None,
    });
    let mut r = RunResult::new(
        spec.task,
        spec.domain,
        spec.metric,
        spec.model,
        weights,
        spec.strategy,
        spec.preset,
        seed,
        serde_json::json!({"epochs": 15}),
    );
    // A rising curve that peaks at epoch 10 with `best`, to check that the best and not the last counts.
    for (epoch, score) in [(5, best * 0.5), (10, best), (15, best * 0.9)] {
        r.push_evaluation(Evaluation {
            epoch,
            score,
            episodes: 25,
            episode_scores: vec![],
            episode_seeds: vec![],
            episode_returns: vec![],
            wall_s: 1.0,
        });
    }
    r.finish(Status::Complete, 3.0);
    r
}

pub const MVP_FT: Spec = Spec {
    task: "adroit-pen",
    domain: Domain::Adroit,
    metric: Metric::Success,
    model: "vit-b16",
    weights: Some("mvp"),
    strategy: Strategy::Finetune,
    preset: "paper",
};

pub fn with_task<'a>(spec: &Spec<'a>, task: &'a str, domain: Domain, metric: Metric) -> Spec<'a> {
    Spec { task, domain, metric, ..*spec }
}

/// Writes the fixture under `root` and returns the paths of the files that must be skipped.
pub fn write_fixture(root: &Path) -> Vec<PathBuf> {
    let save = |r: RunResult| r.save(root).unwrap();
    // MVP Finetuned: pen complete, relocate missing seed 300.
    for (seed, s) in [(100, 76.0), (200, 80.0), (300, 84.0)] {
        save(run(&MVP_FT, seed, s));
    }
    let relocate = with_task(&MVP_FT, "adroit-relocate", Domain::Adroit, Metric::Success);
    for (seed, s) in [(100, 80.0), (200, 88.0)] {
        save(run(&relocate, seed, s));
    }
    // MVP Finetuned + CoIn: pen, relocate and walker stand complete.
    let coin = Spec { model: "vit-b16+coin", ..MVP_FT };
    for (seed, s) in [(100, 80.0), (200, 80.0), (300, 76.0)] {
        save(run(&coin, seed, s));
    }
    for (seed, s) in [(100, 88.0), (200, 92.0), (300, 84.0)] {
        save(run(&with_task(&coin, "adroit-relocate", Domain::Adroit, Metric::Success), seed, s));
    }
    for (seed, s) in [(100, 96.1), (200, 96.5), (300, 96.3)] {
        save(run(&with_task(&coin, "dmc-walker-stand", Domain::Dmc, Metric::NormalizedReturn), seed, s));
    }
    // A row the paper does not have.
    let random = Spec { model: "vit-ti16", weights: None, ..MVP_FT };
    for (seed, s) in [(100, 0.0), (200, 4.0), (300, 8.0)] {
        save(run(&random, seed, s));
    }
    // Another preset: never in the same cell as the paper preset's pen runs.
    save(run(&Spec { preset: "smoke", ..MVP_FT }, 100, 40.0));

    let row_dir = root.join("paper").join("adroit-pen").join("mvp-finetuned");
    let corrupt = row_dir.join("seed400.json");
    let full = serde_json::to_string(&run(&MVP_FT, 400, 100.0)).unwrap();
    std::fs::write(&corrupt, &full[..full.len() / 2]).unwrap();

    let older = row_dir.join("seed500.json");
    let mut old: serde_json::Value = serde_json::from_str(&full).unwrap();
    old["schema"] = "coinbench.run/0".into();
    old["seed"] = 500.into();
    std::fs::write(&older, old.to_string()).unwrap();

    let partial = row_dir.join("seed600.json");
    let mut running = run(&MVP_FT, 600, 100.0);
    running.status = Status::Running;
    std::fs::write(&partial, serde_json::to_string(&running).unwrap()).unwrap();

    vec![corrupt, older, partial]
}
