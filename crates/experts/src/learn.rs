//! Training a task's expert with SAC on the state-only env, reproducibly from the
//! seed in its spec, keeping the snapshot that scores best on the selection seeds.
//!
//! A run can stop and go on: at episode ends it writes a checkpoint, and a later run
//! of the same recipe resumes from it (also to train for more steps than first
//! planned). Each episode's randomness is drawn from a generator seeded by (seed,
//! episode), so a resumed run makes the same expert as one that never stopped.

use std::time::Instant;

use anyhow::{Context, Result};
use coinbench_core::progress;
use coinbench_core::protocol::{EXPERT_SELECT_SEED_BASE, EXPERT_TRAIN_SEED_BASE};
use coinbench_core::TaskSpec;
use coinbench_sim::StateEnv;
use tch::Tensor;

use crate::checkpoint::{self, Progress, CHECKPOINT_SCHEMA};
use crate::expert::{ExpertCard, ExpertFiles, CARD_SCHEMA, TRAINER};
use crate::quality::score_episodes;
use crate::replay::ReplayBuffer;
use crate::sac::{Sac, SacConfig};

/// Policy steps between checkpoints (about a minute of writing per hour of training
/// at a million steps' buffer; less for shorter runs).
pub const CHECKPOINT_EVERY: usize = 50_000;

pub struct LearnConfig {
    pub sac: SacConfig,
    /// Policy steps (after action repeat).
    pub steps: usize,
    pub seed: u64,
    pub show_progress: bool,
    /// A checkpoint is written at the first episode end this many steps after the
    /// last one, and at the run's last episode end.
    pub checkpoint_every: usize,
    /// Start over even where a checkpoint of this training exists (it is replaced).
    pub fresh: bool,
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
        Ok(LearnConfig {
            sac,
            steps: t.steps,
            seed: t.seed,
            show_progress: true,
            checkpoint_every: CHECKPOINT_EVERY,
            fresh: false,
        })
    }
}

/// The generator's seed for an episode's exploration and minibatches.
fn episode_seed(seed: u64, episode: u64) -> i64 {
    // splitmix64's finaliser: nearby (seed, episode) pairs give unrelated streams.
    let mut z = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ episode.wrapping_add(0xD1B5_4A32_D192_ED03);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ((z ^ (z >> 31)) >> 1) as i64
}

/// Why a checkpoint cannot be resumed by this run, if it cannot.
fn mismatch(card: &ExpertCard, spec: &TaskSpec, cfg: &LearnConfig, state_dim: usize, step: usize) -> Option<String> {
    if card.task != spec.id || (card.state_dim, card.action_dim) != (state_dim, spec.action_dim) {
        return Some(format!(
            "it is of task {} with {}-d states and {}-d actions",
            card.task, card.state_dim, card.action_dim
        ));
    }
    if card.seed != cfg.seed {
        return Some(format!("it was trained from seed {}, not {}", card.seed, cfg.seed));
    }
    if card.sac != cfg.sac {
        let fields = |c: &SacConfig| match serde_json::to_value(c) {
            Ok(serde_json::Value::Object(m)) => m,
            _ => Default::default(),
        };
        let (theirs, ours) = (fields(&card.sac), fields(&cfg.sac));
        let differ: Vec<String> = theirs
            .iter()
            .filter(|(k, v)| ours.get(*k) != Some(*v))
            .map(|(k, v)| format!("{k} {v} there, {} here", ours.get(k).map_or("unset".into(), |o| o.to_string())))
            .collect();
        return Some(format!("its SAC settings differ ({})", differ.join("; ")));
    }
    if step > cfg.steps {
        return Some(format!("it is at step {step}, past the {} steps asked for", cfg.steps));
    }
    None
}

/// Named tensors in name order (the order the weights file is written in).
fn sorted(vars: impl IntoIterator<Item = (String, Tensor)>) -> Vec<(String, Tensor)> {
    let mut out: Vec<_> = vars.into_iter().collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// Where training starts: a fresh card, or what the resume checkpoint holds.
struct Resumed {
    card: ExpertCard,
    /// The best snapshot's actor variables, written out when training ends.
    best_actor: Vec<(String, Tensor)>,
    step: usize,
    episode: u64,
    last_return: f64,
}

/// Restores the agent and replay buffer from `files.resume` when it holds a checkpoint
/// of this recipe (and `--fresh` was not given); refuses one of another recipe.
fn resume(
    spec: &TaskSpec,
    cfg: &LearnConfig,
    files: &ExpertFiles,
    state_dim: usize,
    agent: &mut Sac,
    buffer: &mut ReplayBuffer,
) -> Result<Resumed> {
    let card = ExpertCard {
        schema: CARD_SCHEMA.into(),
        task: spec.id.clone(),
        algorithm: "sac".into(),
        trainer: TRAINER.into(),
        state_dim,
        action_dim: spec.action_dim,
        seed: cfg.seed,
        steps: cfg.steps,
        sac: cfg.sac.clone(),
        best_step: 0,
        best_select_score: f64::NEG_INFINITY,
        curve: Vec::new(),
        wall_s: 0.0,
    };
    let fresh = Resumed { card, best_actor: Vec::new(), step: 0, episode: 0, last_return: f64::NAN };
    let Some(ck) = (if cfg.fresh { None } else { checkpoint::read(&files.resume)? }) else { return Ok(fresh) };
    let p = ck.progress;
    if let Some(why) = mismatch(&p.card, spec, cfg, state_dim, p.step) {
        anyhow::bail!(
            "{} holds a checkpoint this training cannot resume: {why}. Pass --fresh to start over (the checkpoint \
             is replaced), train into another --out-dir, or ask for the checkpoint's settings",
            files.resume.display()
        );
    }
    agent.restore(&ck.tensors)?;
    buffer.restore(&ck.tensors)?;
    let best_actor = sorted(
        ck.tensors.iter().filter_map(|(k, t)| Some((k.strip_prefix("best_actor/")?.to_string(), t.shallow_clone()))),
    );
    if cfg.show_progress || p.step < cfg.steps {
        eprintln!("{}: resuming from the checkpoint of step {} ({})", spec.id, p.step, files.resume.display());
    }
    // Checkpoints exist since trainer /2 (a trainer whose results differ must bump
    // CHECKPOINT_SCHEMA); the first ones did not name it.
    let card = ExpertCard { steps: cfg.steps, trainer: TRAINER.into(), ..p.card };
    Ok(Resumed { card, best_actor, step: p.step, episode: p.episode, last_return: p.last_return })
}

/// Scores the live actor on the selection episodes after `step` steps, records it in the
/// card's curve and keeps a copy of the actor when it is the best so far.
fn select(
    env: &mut StateEnv,
    agent: &Sac,
    cfg: &LearnConfig,
    step: usize,
    card: &mut ExpertCard,
    best_actor: &mut Vec<(String, Tensor)>,
) -> Result<f64> {
    let actor = &agent.actor;
    let scores = score_episodes(env, |s, _| actor.act_one(s), EXPERT_SELECT_SEED_BASE, cfg.sac.select_episodes)?;
    let score = scores.iter().sum::<f64>() / scores.len() as f64;
    card.curve.push((step, score));
    if score > card.best_select_score {
        card.best_select_score = score;
        card.best_step = step;
        // Copies: the live variables go on training.
        *best_actor = sorted(agent.actor.vs.variables().into_iter().map(|(k, t)| (k, t.detach().copy())));
    }
    Ok(score)
}

/// Trains (resuming from `files.resume` where a checkpoint of this recipe is), then
/// writes the best snapshot's weights and card to `files` (each atomically).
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

    let Resumed { mut card, mut best_actor, step: done_steps, mut episode, mut last_return } =
        resume(spec, cfg, files, state_dim, &mut agent, &mut buffer)?;
    let wall_before = card.wall_s;
    let mut last_checkpoint = done_steps;
    let bar = progress::bar(cfg.show_progress, cfg.steps, &format!("expert {}", spec.id));
    bar.set_position(done_steps as u64);

    tch::manual_seed(episode_seed(cfg.seed, episode));
    let mut state = env.reset(EXPERT_TRAIN_SEED_BASE + episode)?;
    let mut episode_return = 0.0;
    let mut stats = Default::default();
    for step in done_steps + 1..=cfg.steps {
        let action: Vec<f32> = if step <= cfg.sac.seed_steps {
            Vec::<f32>::try_from(Tensor::rand([action_dim as i64], (tch::Kind::Float, tch::Device::Cpu)) * 2.0 - 1.0)?
        } else {
            let x = Tensor::from_slice(&state.iter().map(|&v| v as f32).collect::<Vec<_>>()).unsqueeze(0);
            Vec::<f32>::try_from(coinbench_models::no_grad(|| agent.actor.sample(&x).0).flatten(0, -1))?
        };
        let out = env.step(&action)?;
        buffer.push(&state, &action, out.reward * cfg.sac.reward_scale, &out.state, out.terminated, out.done);
        episode_return += out.reward;
        state = out.state;
        if step > cfg.sac.seed_steps {
            stats = agent.update(&buffer.sample(cfg.sac.batch));
        }
        if step % cfg.sac.select_every == 0 || step == cfg.steps {
            let score = select(&mut select_env, &agent, cfg, step, &mut card, &mut best_actor)?;
            // `suspend` rather than `println`: the line must reach logs too, where the bar is hidden.
            bar.suspend(|| eprintln!(
                "{} step {step}: selection score {score:.1} (best {:.1} at {}), last train return {last_return:.1}, \
                 critic loss {:.3}, mean Q {:.1}, entropy {:.2}, temperature {:.4}",
                spec.id, card.best_select_score, card.best_step, stats.critic_loss, stats.mean_q, stats.entropy, stats.temperature
            ));
        }
        if out.done {
            episode += 1;
            last_return = episode_return;
            episode_return = 0.0;
            // The last episode end of the run is checkpointed too, so that it can be trained on.
            if step >= last_checkpoint + cfg.checkpoint_every || cfg.steps - step < spec.horizon {
                let mut tensors = agent.state();
                tensors.extend(buffer.state());
                tensors.extend(best_actor.iter().map(|(k, t)| (format!("best_actor/{k}"), t.shallow_clone())));
                card.wall_s = wall_before + started.elapsed().as_secs_f64();
                let progress =
                    Progress { schema: CHECKPOINT_SCHEMA.into(), step, episode, last_return, card: card.clone() };
                checkpoint::write(&files.resume, &progress, tensors)?;
                last_checkpoint = step;
            }
            tch::manual_seed(episode_seed(cfg.seed, episode));
            state = env.reset(EXPERT_TRAIN_SEED_BASE + episode)?;
        }
        if step % 1000 == 0 {
            bar.set_position(step as u64);
            bar.set_message(format!("return {last_return:.0}"));
        }
    }
    bar.finish_and_clear();
    anyhow::ensure!(!best_actor.is_empty(), "{}: training made no snapshot (0 steps?)", spec.id);
    card.wall_s = wall_before + started.elapsed().as_secs_f64();
    checkpoint::write_tensors_atomic(&files.weights, &best_actor)?;
    coinbench_core::write_atomic(&files.card, serde_json::to_string_pretty(&card)?.as_bytes())?;
    Ok(card)
}
