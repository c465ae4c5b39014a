//! Expert training is reproducible from its seed, and the recipe's settings reach it:
//! short SAC runs on the real finger-spin task, compared by their weights files.

use coinbench_experts::{learn, ExpertFiles, LearnConfig};
use coinbench_sim::TaskSpec;

/// The weights of a 300-step run (200 updates) with `settings` over a quick recipe.
fn train(dir: &std::path::Path, seed: u64, settings: &str) -> Vec<u8> {
    let spec = TaskSpec::load("dmc-finger-spin").unwrap();
    let mut cfg = LearnConfig::of_spec(&spec).unwrap();
    let quick = r#"{"seed_steps": 100, "select_every": 150, "select_episodes": 1, "batch": 32}"#;
    for s in [quick, settings] {
        cfg.sac = cfg.sac.with(&serde_json::from_str(s).unwrap()).unwrap();
    }
    (cfg.steps, cfg.seed, cfg.show_progress) = (300, seed, false);
    let files = ExpertFiles::in_dir(dir, &spec.id);
    let card = learn(&spec, &cfg, &files).unwrap();
    assert_eq!(card.curve.len(), 2, "selection at steps 150 and 300");
    std::fs::read(&files.weights).unwrap()
}

#[test]
fn the_same_seed_gives_the_same_expert_and_n_step_returns_change_it() {
    let dirs: Vec<_> = (0..4).map(|_| tempfile::tempdir().unwrap()).collect();
    let first = train(dirs[0].path(), 1, "{}");
    assert_eq!(first, train(dirs[1].path(), 1, "{}"), "two runs from seed 1 differ");
    assert_ne!(first, train(dirs[2].path(), 2, "{}"), "another seed gives the same weights");
    assert_ne!(first, train(dirs[3].path(), 1, r#"{"n_step": 3}"#), "n_step did not reach the training");
}
