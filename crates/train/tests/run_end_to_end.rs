//! Whole runs on the real simulator and libtorch: demo generation through the
//! evaluation renderer, BC training with evaluation, checkpoints that reproduce
//! their score, and the errors a user meets.

use std::path::PathBuf;
use std::sync::OnceLock;

use coinbench_sim::protocol::{center_crop, CROP};
use coinbench_sim::{RenderSettings, TaskEnv, TaskSpec};
use coinbench_train::demos::DemoStore;
use coinbench_train::evaluate::{Actor, Evaluator};
use coinbench_train::preset::Preset;
use coinbench_train::run::{demos_dir, ensure_demos, eval_setup, evaluate_checkpoint, run_seed, RunRequest};
use coinbench_train::policy::Policy;
use coinbench_train::trainer::{bc_loss, Strategy};
use tch::{Device, Kind, Tensor};

/// All tests of this binary write under one temporary results directory.
fn results_root() -> &'static PathBuf {
    static ROOT: OnceLock<PathBuf> = OnceLock::new();
    ROOT.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap().keep();
        // SAFETY: set once, before any test reads it (every test calls this first).
        unsafe { std::env::set_var("COINBENCH_RESULTS", &dir) };
        dir
    })
}

/// A preset for drawer-open small enough for CI: the scripted expert opens the
/// drawer within ~100 steps, so 120-step episodes can succeed.
fn learning_preset() -> Preset {
    Preset {
        name: "test-learning".into(),
        seeds: vec![100],
        epochs: 20,
        eval_every: 20,
        batch_size: 32,
        demos: Some(8),
        eval_episodes: Some(8),
        horizon_cap: Some(120),
        ..Preset::smoke()
    }
}

fn request(preset: &Preset, strategy: Strategy) -> RunRequest {
    RunRequest {
        task: "metaworld-drawer-open".into(),
        preset: preset.clone(),
        model: "vit-ti16".into(),
        weights: "none".into(),
        strategy,
        seed: 100,
        device: Device::Cpu,
        force: true,
        resume: false,
        show_progress: false,
    }
}

/// Uniform random actions: the baseline a learned policy must beat.
struct RandomActor(usize);
impl Actor for RandomActor {
    fn reset(&mut self, _env: usize) {}
    fn act(&mut self, envs: &[usize], _frames: &Tensor, _proprio: &Tensor) -> anyhow::Result<Tensor> {
        Ok(Tensor::rand([envs.len() as i64, self.0 as i64], (Kind::Float, Device::Cpu)) * 2.0 - 1.0)
    }
}

#[test]
fn bc_fits_the_demos_evaluates_and_the_checkpoint_reproduces_its_score() {
    results_root();
    let preset = learning_preset();
    let spec = TaskSpec::load("metaworld-drawer-open").unwrap();
    let result = run_seed(&request(&preset, Strategy::Frozen)).unwrap();
    assert_eq!(result.status, coinbench_report::schema::Status::Complete);
    assert_eq!(result.evaluations.len(), 1, "one evaluation, after the last epoch");
    let best = result.best.unwrap();

    // The same episodes under uniform random actions, for the record: with a
    // random-init encoder (no pretrained weights can be had here) BC is not
    // expected to beat chance by much on pixels, so only the fit is asserted.
    let task = preset.task(&spec);
    let mut evaluator = Evaluator::new(eval_setup(&preset, &task, &spec, false)).unwrap();
    let random = evaluator.run(100, &mut RandomActor(spec.action_dim)).unwrap();
    drop(evaluator);
    eprintln!("BC success {:.1}% vs random {:.1}% over {} episodes", best.score, random.score, random.episode_scores.len());

    // The saved policy fits the demos far better than an untrained one.
    let dir = coinbench_train::run::checkpoint_dir_of(&result);
    let ckpt = coinbench_train::checkpoint::load(&dir, Device::Cpu).unwrap();
    let store = DemoStore::open(&ckpt.config.demo_store).unwrap();
    let trained = bc_loss(ckpt.encoder.as_ref(), &ckpt.policy, &store, CROP as i64, Device::Cpu, 64).unwrap();
    let fresh_vs = tch::nn::VarStore::new(Device::Cpu);
    let fresh = Policy::new(&(fresh_vs.root() / "policy"), ckpt.config.policy.clone());
    let untrained = bc_loss(ckpt.encoder.as_ref(), &fresh, &store, CROP as i64, Device::Cpu, 64).unwrap();
    eprintln!("BC loss on the demos: trained {trained:.4}, untrained {untrained:.4}");
    assert!(trained < 0.5 * untrained, "trained loss {trained} vs untrained {untrained}");
    drop(ckpt);

    // The saved checkpoint gives the recorded score on the same seeds.
    let (config, outcome) = evaluate_checkpoint(&dir, None, None, None, Device::Cpu, false).unwrap();
    assert_eq!(config.best_score, Some(best.score));
    assert_eq!(outcome.score, best.score, "re-evaluation {:?}", outcome.episode_scores);

    // A checkpoint whose action size does not fit the task is refused by name.
    let err = evaluate_checkpoint(&dir, Some("dmc-cheetah-run"), Some(1), None, Device::Cpu, false).err().unwrap().to_string();
    assert!(err.contains("outputs 4 actions but dmc-cheetah-run takes 6"), "{err}");
}
