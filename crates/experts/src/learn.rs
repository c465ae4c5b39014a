//! Training a task's expert with SAC on the state-only env, reproducibly from the
//! seed in its spec, keeping the snapshot that scores best on the selection seeds.

use std::time::Instant;

use anyhow::{Context, Result};
use coinbench_sim::progress;
use coinbench_sim::protocol::{EXPERT_SELECT_SEED_BASE, EXPERT_TRAIN_SEED_BASE};
use coinbench_sim::{StateEnv, TaskSpec};
use tch::Tensor;

use crate::expert::{ExpertCard, ExpertFiles, CARD_SCHEMA};
use crate::quality::score_episodes;
use crate::replay::ReplayBuffer;
use crate::sac::{Sac, SacConfig};

pub struct LearnConfig {
    pub sac: SacConfig,
    /// Policy steps (after action repeat).
    pub steps: usize,
    pub seed: u64,
    pub show_progress: bool,
}

impl LearnConfig {
    /// The recipe of the task's spec (`expert_training`): SAC's defaults with the
    /// spec's `sac` settings over them.
    pub fn of_spec(spec: &TaskSpec) -> Result<LearnConfig> {
        let t = spec.expert_training.as_ref().with_context(|| {
            format!("{}: its spec has no `expert_training` (steps, seed); only `sac` experts are trained", spec.id)
        })?;
        let sac = SacConfig::default()
            .with(&t.sac)
            .with_context(|| format!("{}: the `sac` settings of its spec's `expert_training`", spec.id))?;
        Ok(LearnConfig { sac, steps: t.steps, seed: t.seed, show_progress: true })
    }
}

/// Trains, then writes the best snapshot's weights and card to `files` (each atomically).
pub fn learn(spec: &TaskSpec, cfg: &LearnConfig, files: &ExpertFiles) -> Result<ExpertCard> {
    let started = Instant::now();
    // Small networks: one intra-op thread is fastest, and leaves the other core to the simulator.
    tch::set_num_threads(1);
    tch::manual_seed(cfg.seed as i64);
    let mut env = StateEnv::new(spec)?;
    let mut select_env = StateEnv::new(spec)?;
    let (state_dim, action_dim) = (env.state_dim(), spec.action_dim);
    let mut agent = Sac::new(state_dim as i64, action_dim as i64, &cfg.sac)?;
    let mut buffer = ReplayBuffer::new(cfg.steps, state_dim, action_dim, cfg.sac.n_step, cfg.sac.gamma);

    let mut card = ExpertCard {
        schema: CARD_SCHEMA.into(),
        task: spec.id.clone(),
        algorithm: "sac".into(),
        state_dim,
        action_dim,
        seed: cfg.seed,
        steps: cfg.steps,
        sac: cfg.sac.clone(),
        best_step: 0,
        best_select_score: f64::NEG_INFINITY,
        curve: Vec::new(),
        wall_s: 0.0,
    };
    // Snapshots go to a side file (safetensors: tch picks the format by extension) that
    // replaces the weights only once training has finished.
    let best_path = files.weights.with_file_name(format!("{}.partial.safetensors", spec.id));
    if let Some(dir) = best_path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let bar = progress::bar(cfg.show_progress, cfg.steps, &format!("expert {}", spec.id));

    let mut episode = 0u64;
    let mut state = env.reset(EXPERT_TRAIN_SEED_BASE)?;
    let mut episode_return = 0.0;
    let mut last_return = f64::NAN;
    let mut stats = Default::default();
    for step in 1..=cfg.steps {
        let action: Vec<f32> = if step <= cfg.sac.seed_steps {
            Vec::<f32>::try_from(Tensor::rand([action_dim as i64], (tch::Kind::Float, tch::Device::Cpu)) * 2.0 - 1.0)?
        } else {
            let x = Tensor::from_slice(&state.iter().map(|&v| v as f32).collect::<Vec<_>>()).unsqueeze(0);
            Vec::<f32>::try_from(tch::no_grad(|| agent.actor.sample(&x).0).flatten(0, -1))?
        };
        let out = env.step(&action)?;
        buffer.push(&state, &action, out.reward, &out.state, out.terminated, out.done);
        episode_return += out.reward;
        state = out.state;
        if out.done {
            episode += 1;
            last_return = episode_return;
            episode_return = 0.0;
            state = env.reset(EXPERT_TRAIN_SEED_BASE + episode)?;
        }
        if step > cfg.sac.seed_steps {
            stats = agent.update(&buffer.sample(cfg.sac.batch));
        }
        if step % cfg.sac.select_every == 0 || step == cfg.steps {
            let actor = &agent.actor;
            let scores =
                score_episodes(&mut select_env, |s, _| actor.act_one(s), EXPERT_SELECT_SEED_BASE, cfg.sac.select_episodes)?;
            let score = scores.iter().sum::<f64>() / scores.len() as f64;
            card.curve.push((step, score));
            if score > card.best_select_score {
                card.best_select_score = score;
                card.best_step = step;
                agent.actor.vs.save(&best_path)?;
            }
            // `suspend` rather than `println`: the line must reach logs too, where the bar is hidden.
            bar.suspend(|| eprintln!(
                "{} step {step}: selection score {score:.1} (best {:.1} at {}), last train return {last_return:.1}, \
                 critic loss {:.3}, mean Q {:.1}, entropy {:.2}, temperature {:.4}",
                spec.id, card.best_select_score, card.best_step, stats.critic_loss, stats.mean_q, stats.entropy, stats.temperature
            ));
        }
        if step % 1000 == 0 {
            bar.set_position(step as u64);
            bar.set_message(format!("return {last_return:.0}"));
        }
    }
    bar.finish_and_clear();
    card.wall_s = started.elapsed().as_secs_f64();
    std::fs::rename(&best_path, &files.weights)?;
    coinbench_report::schema::write_atomic(&files.card, serde_json::to_string_pretty(&card)?.as_bytes())?;
    Ok(card)
}
