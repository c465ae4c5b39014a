//! Demo generation: the task's expert drives a vector of worker envs, every frame
//! goes through the same renderer and centre crop as evaluation, and (for tasks
//! scored by success) only successful episodes are kept.

use std::path::Path;

use anyhow::{Context, Result};
use coinbench_core::protocol::{center_crop, CROP};
use coinbench_core::{DemoKeep, RenderSettings, TaskSpec};
use coinbench_experts::Expert;
use coinbench_sim::{Placement, VecEnv};
use serde::Serialize;

use crate::store::{DemoMeta, DemoSource, DemoStore, DemoWriter, EpisodeData, ExpertInfo};

use coinbench_core::protocol::DEMO_SEED_BASE;

#[derive(Debug, Clone)]
pub struct GenerateConfig {
    /// The task as the preset runs it (horizon already capped).
    pub spec: TaskSpec,
    pub render: RenderSettings,
    /// Episodes to keep.
    pub episodes: usize,
    /// Give up after this many attempts (an expert that rarely succeeds).
    pub max_attempts: usize,
    pub workers: usize,
    pub show_progress: bool,
}

/// How demo generation went: the expert's score over all attempts and over the kept episodes.
#[derive(Debug, Clone, Serialize)]
pub struct GenerationReport {
    pub metric: String,
    pub attempts: usize,
    pub kept: usize,
    /// Success rate (%) or mean normalised return over all attempts.
    pub score_all: f64,
    /// The same over the kept episodes.
    pub score_kept: f64,
    pub wall_s: f64,
}

/// An episode being recorded in one env of the vector.
#[derive(Default)]
struct Recording {
    seed: u64,
    init_state: Vec<f64>,
    frames: Vec<u8>,
    actions: Vec<f32>,
    proprio: Vec<f32>,
    rewards: Vec<f32>,
    successes: Vec<bool>,
}

/// Generates `cfg.episodes` demos into a new store at `out` (written atomically).
pub fn generate(cfg: &GenerateConfig, out: &Path) -> Result<(DemoStore, GenerationReport)> {
    let started = std::time::Instant::now();
    let spec = &cfg.spec;
    let n = cfg.workers.clamp(1, cfg.episodes.max(1));
    let placement = if n > 1 { Placement::Workers } else { Placement::InProcess };
    let expert = Expert::for_task(spec, n)?;
    let mut vector = VecEnv::new(spec, &cfg.render, n, placement)?;
    let (h, w) = (cfg.render.height, cfg.render.width);
    let crop = CROP.min(h).min(w);

    let expert_name = expert.name().to_string();
    let meta = DemoMeta::for_task(
        spec,
        crop,
        cfg.render.describe(spec),
        ExpertInfo {
            name: expert_name.clone(),
            quality: serde_json::Value::Null,
            weights_sha256: expert.weights_sha256().map(String::from),
        },
        DemoSource::Generated,
    );
    let meta = DemoMeta { horizon: Some(spec.horizon), keep: Some(spec.demo_keep), ..meta };
    let mut writer = DemoWriter::create(out, meta)?;
    let bar = coinbench_core::progress::bar(cfg.show_progress, cfg.episodes, &format!("demos {}", spec.id));

    let mut attempts = 0usize;
    let mut scores_all = Vec::new();
    let mut scores_kept = Vec::new();
    let mut recordings: Vec<Recording> = (0..n).map(|_| Recording::default()).collect();
    let mut active = vec![false; n];

    // Hands env i its next episode seed; returns false when no attempts are left.
    let mut next_seed = DEMO_SEED_BASE;
    let mut start = |i: usize, seeds: &mut Vec<Option<u64>>, active: &mut Vec<bool>, attempts: &mut usize| {
        if *attempts >= cfg.max_attempts {
            active[i] = false;
            return;
        }
        seeds[i] = Some(next_seed);
        next_seed += 1;
        *attempts += 1;
        active[i] = true;
    };
    let mut seeds = vec![None; n];
    for i in 0..n {
        start(i, &mut seeds, &mut active, &mut attempts);
    }
    vector.reset(&seeds)?;
    for i in 0..n {
        if let Some(seed) = seeds[i] {
            recordings[i] = Recording { seed, init_state: vector.physics_state(i)?, ..Default::default() };
        }
    }

    while writer.num_episodes() < cfg.episodes && active.iter().any(|&a| a) {
        // Record the observations the actions are taken from, then act.
        let idx: Vec<usize> = (0..n).filter(|&i| active[i]).collect();
        let mut states = Vec::with_capacity(idx.len());
        for &i in &idx {
            let rec = &mut recordings[i];
            rec.frames.extend_from_slice(&center_crop(vector.frame(i), h, w, crop));
            rec.proprio.extend_from_slice(vector.proprio(i));
            states.push(vector.state(i)?);
        }
        let chosen = expert.act(&idx, &states)?;
        let mut actions = vec![0.0f32; n * spec.action_dim];
        for (j, &i) in idx.iter().enumerate() {
            actions[i * spec.action_dim..(i + 1) * spec.action_dim].copy_from_slice(&chosen[j]);
            recordings[i].actions.extend_from_slice(&chosen[j]);
        }
        vector.step(&actions, Some(&idx))?;

        let mut seeds = vec![None; n];
        let mut any_reset = false;
        for &i in &idx {
            let r = vector.result(i);
            let rec = &mut recordings[i];
            rec.rewards.push(r.reward as f32);
            rec.successes.push(r.success);
            if !r.done {
                continue;
            }
            let ret: f64 = rec.rewards.iter().map(|&x| x as f64).sum();
            let score = spec.episode_score(ret, &rec.successes);
            let success = spec.episode_succeeded(&rec.successes);
            scores_all.push(score);
            let keep = spec.demo_keep == DemoKeep::All || success;
            if keep && writer.num_episodes() < cfg.episodes {
                writer
                    .push_episode(&EpisodeData {
                        seed: rec.seed,
                        init_state: &rec.init_state,
                        frames: &rec.frames,
                        actions: &rec.actions,
                        proprio: &rec.proprio,
                        rewards: &rec.rewards,
                        successes: &rec.successes,
                        success,
                    })
                    .with_context(|| format!("writing demo episode (seed {})", rec.seed))?;
                scores_kept.push(score);
                bar.inc(1);
            }
            start(i, &mut seeds, &mut active, &mut attempts);
            any_reset |= seeds[i].is_some();
        }
        if any_reset {
            vector.reset(&seeds)?;
            for i in 0..n {
                if let Some(seed) = seeds[i] {
                    expert.reset(i)?;
                    recordings[i] = Recording { seed, init_state: vector.physics_state(i)?, ..Default::default() };
                }
            }
        }
    }
    bar.finish_and_clear();
    let mean = |v: &[f64]| if v.is_empty() { 0.0 } else { v.iter().sum::<f64>() / v.len() as f64 };
    let quality = GenerationReport {
        metric: spec.metric.name().into(),
        attempts: scores_all.len(),
        kept: scores_kept.len(),
        score_all: mean(&scores_all),
        score_kept: mean(&scores_kept),
        wall_s: started.elapsed().as_secs_f64(),
    };
    if writer.num_episodes() < cfg.episodes {
        anyhow::bail!(
            "{}: the expert `{expert_name}` kept only {} of {} demos in {} attempts ({:.1}% over all attempts); nothing was written",
            spec.id,
            writer.num_episodes(),
            cfg.episodes,
            quality.attempts,
            quality.score_all
        );
    }
    writer.set_expert_quality(serde_json::to_value(&quality)?);
    let store = writer.finish()?;
    Ok((store, quality))
}
