//! Demo generation: the task's expert drives a vector of worker envs, every frame
//! goes through the same renderer and centre crop as evaluation, and (for tasks
//! scored by success) only successful episodes are kept. Where the spec asks for it
//! (`demo_action_noise`), the env executes the expert's action plus Gaussian noise while
//! the clean action is recorded (DART), drawn from a stream seeded by the episode's seed.

use std::path::Path;

use anyhow::{Context, Result};
use coinbench_core::protocol::{center_crop, CROP};
use coinbench_core::{DemoKeep, RenderSettings, TaskSpec};
use coinbench_experts::Expert;
use coinbench_sim::{Placement, VecEnv};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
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
    /// The stream of the executed actions' noise (None without noise).
    noise: Option<ActionNoise>,
}

/// Keeps the noise stream of an episode apart from anything else seeded by its env seed.
const NOISE_STREAM: u64 = 0x6e6f_6973_6521;

/// The noise a demo episode's executed actions carry (the spec's `demo_action_noise`):
/// Gaussian, from a stream seeded by the episode's env seed, so that the executed
/// actions follow from the stored ones and the seed (a replay adds the same noise).
pub struct ActionNoise {
    std: f32,
    rng: ChaCha8Rng,
}

impl ActionNoise {
    /// The episode's noise, or None where the spec asks for none.
    pub fn for_episode(spec: &TaskSpec, seed: u64) -> Option<ActionNoise> {
        (spec.demo_action_noise > 0.0).then(|| ActionNoise {
            std: spec.demo_action_noise as f32,
            rng: ChaCha8Rng::seed_from_u64(seed ^ NOISE_STREAM),
        })
    }

    /// Adds the next step's noise to `action` (the env clips to its range).
    pub fn apply(&mut self, action: &mut [f32]) {
        for a in action.iter_mut() {
            let z: f32 = StandardNormal.sample(&mut self.rng);
            *a += self.std * z;
        }
    }
}

/// The vector of envs playing the expert's episodes, each recorded as it goes.
struct Players<'a> {
    cfg: &'a GenerateConfig,
    vector: VecEnv,
    expert: Expert,
    recordings: Vec<Recording>,
    active: Vec<bool>,
    attempts: usize,
    next_seed: u64,
    crop: usize,
}

impl<'a> Players<'a> {
    /// One player per env of `vector`, none playing yet.
    fn new(cfg: &'a GenerateConfig, vector: VecEnv, expert: Expert, crop: usize) -> Self {
        let n = vector.num_envs();
        Players {
            cfg,
            vector,
            expert,
            recordings: (0..n).map(|_| Recording::default()).collect(),
            active: vec![false; n],
            attempts: 0,
            next_seed: DEMO_SEED_BASE,
            crop,
        }
    }

    /// Starts the next attempt in each env of `envs`, while attempts are left; the
    /// expert forgets the env's last episode (a fresh expert has none).
    fn start(&mut self, envs: &[usize], reset_expert: bool) -> Result<()> {
        let mut seeds = vec![None; self.active.len()];
        for &i in envs {
            self.active[i] = self.attempts < self.cfg.max_attempts;
            if self.active[i] {
                seeds[i] = Some(self.next_seed);
                self.next_seed += 1;
                self.attempts += 1;
            }
        }
        if seeds.iter().all(Option::is_none) {
            return Ok(());
        }
        self.vector.reset(&seeds)?;
        for (i, seed) in seeds.into_iter().enumerate() {
            if let Some(seed) = seed {
                if reset_expert {
                    self.expert.reset(i)?;
                }
                let noise = ActionNoise::for_episode(&self.cfg.spec, seed);
                self.recordings[i] =
                    Recording { seed, init_state: self.vector.physics_state(i)?, noise, ..Default::default() };
            }
        }
        Ok(())
    }

    /// Records each active env's observation, lets the expert act on it and steps (with
    /// the spec's noise on the executed action; the clean one is recorded); returns the
    /// envs that stepped.
    fn step(&mut self) -> Result<Vec<usize>> {
        let (n, dim) = (self.active.len(), self.cfg.spec.action_dim);
        let (h, w) = self.cfg.render.frame_size();
        let idx: Vec<usize> = (0..n).filter(|&i| self.active[i]).collect();
        let mut states = Vec::with_capacity(idx.len());
        for &i in &idx {
            let rec = &mut self.recordings[i];
            rec.frames.extend_from_slice(&center_crop(self.vector.frame(i), h, w, self.crop));
            rec.proprio.extend_from_slice(self.vector.proprio(i));
            states.push(self.vector.state(i)?);
        }
        let chosen = self.expert.act(&idx, &states)?;
        let mut actions = vec![0.0f32; n * dim];
        for (j, &i) in idx.iter().enumerate() {
            let executed = &mut actions[i * dim..(i + 1) * dim];
            executed.copy_from_slice(&chosen[j]);
            if let Some(noise) = self.recordings[i].noise.as_mut() {
                noise.apply(executed);
            }
            self.recordings[i].actions.extend_from_slice(&chosen[j]);
        }
        self.vector.step(&actions, Some(&idx))?;
        for &i in &idx {
            let r = self.vector.result(i);
            self.recordings[i].rewards.push(r.reward as f32);
            self.recordings[i].successes.push(r.success);
        }
        Ok(idx)
    }
}

/// What a generated store records of how it was made (its expert's quality is added at the end).
fn generated_meta(cfg: &GenerateConfig, expert: &Expert, crop: usize) -> DemoMeta {
    let spec = &cfg.spec;
    let expert = ExpertInfo {
        name: expert.name().to_string(),
        quality: serde_json::Value::Null,
        weights_sha256: expert.weights_sha256().map(String::from),
    };
    let meta = DemoMeta::for_task(spec, crop, cfg.render.describe(spec), expert, DemoSource::Generated);
    DemoMeta {
        horizon: Some(spec.horizon),
        keep: Some(spec.demo_keep),
        action_noise: Some(spec.demo_action_noise),
        // Where the context cannot be queried the frames are still good: the store says nothing.
        renderer: coinbench_sim::renderer::RendererInfo::current().ok(),
        ..meta
    }
}

/// `--verbose`'s line for an expert episode that ended, kept in the store or not.
fn say_episode(bar: &coinbench_core::progress::ProgressBar, spec: &TaskSpec, rec: &Recording, score: f64, kept: bool) {
    if coinbench_core::progress::verbose() {
        let ret: f64 = rec.rewards.iter().map(|&x| x as f64).sum();
        let (seed, steps, metric) = (rec.seed, rec.successes.len(), spec.metric.name());
        let fate = if kept { "kept" } else { "dropped" };
        bar.suspend(|| {
            eprintln!("{} demo seed {seed}: {metric} {score:.1}, return {ret:.2}, {steps} steps, {fate}", spec.id)
        });
    }
}

/// Generates `cfg.episodes` demos into a new store at `out` (written atomically).
pub fn generate(cfg: &GenerateConfig, out: &Path) -> Result<(DemoStore, GenerationReport)> {
    let started = std::time::Instant::now();
    let spec = &cfg.spec;
    let n = cfg.workers.clamp(1, cfg.episodes.max(1));
    let placement = if n > 1 { Placement::Workers } else { Placement::InProcess };
    let expert = Expert::for_task(spec, n)?;
    let vector = VecEnv::new(spec, &cfg.render, n, placement)?;
    let (height, width) = cfg.render.frame_size();
    let crop = CROP.min(height).min(width);

    let expert_name = expert.name().to_string();
    let mut writer = DemoWriter::create(out, generated_meta(cfg, &expert, crop))?;
    let bar = coinbench_core::progress::bar(cfg.show_progress, cfg.episodes, &format!("demos {}", spec.id));

    let mut players = Players::new(cfg, vector, expert, crop);
    let (mut scores_all, mut scores_kept) = (Vec::new(), Vec::new());
    players.start(&(0..n).collect::<Vec<_>>(), false)?;
    while writer.num_episodes() < cfg.episodes && players.active.iter().any(|&a| a) {
        let mut ended = Vec::new();
        for i in players.step()? {
            if !players.vector.result(i).done {
                continue;
            }
            let rec = &players.recordings[i];
            let ret: f64 = rec.rewards.iter().map(|&x| x as f64).sum();
            let score = spec.episode_score(ret, &rec.successes);
            let success = spec.episode_succeeded(&rec.successes);
            scores_all.push(score);
            let kept = (spec.demo_keep == DemoKeep::All || success) && writer.num_episodes() < cfg.episodes;
            say_episode(&bar, spec, rec, score, kept);
            if kept {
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
            ended.push(i);
        }
        players.start(&ended, true)?;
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
