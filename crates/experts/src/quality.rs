//! An expert's quality: its task score (success % or normalised return) over
//! episodes on seeds it never trained on, recorded in `results/experts.json`.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};
use coinbench_core::protocol::EXPERT_QUALITY_SEED_BASE;
use coinbench_core::stats::{mean, sample_std};
use coinbench_core::write_atomic;
use coinbench_core::TaskSpec;
use coinbench_sim::StateEnv;
use serde::{Deserialize, Serialize};

use crate::expert::Expert;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ExpertQuality {
    pub task: String,
    pub expert: String,
    pub metric: String,
    /// Episodes used seeds `first_seed .. first_seed + episodes`.
    pub first_seed: u64,
    pub episodes: usize,
    pub mean: f64,
    pub std: f64,
    pub scores: Vec<f64>,
    pub wall_s: f64,
}

/// The task score of `episodes` episodes from seeds `seed_base + k`, acting with
/// `act(state, first_step_of_episode)` on full states.
pub fn score_episodes(
    env: &mut StateEnv,
    mut act: impl FnMut(&[f64], bool) -> Result<Vec<f32>>,
    seed_base: u64,
    episodes: usize,
) -> Result<Vec<f64>> {
    let spec = env.spec().clone();
    let mut scores = Vec::with_capacity(episodes);
    for k in 0..episodes as u64 {
        let mut state = env.reset(seed_base + k)?;
        let (mut total, mut successes) = (0.0, Vec::new());
        loop {
            let out = env.step(&act(&state, successes.is_empty())?)?;
            total += out.reward;
            successes.push(out.success);
            state = out.state;
            if out.done {
                break;
            }
        }
        scores.push(spec.episode_score(total, &successes));
    }
    Ok(scores)
}

/// Scores the task's expert over `episodes` episodes on the quality seeds.
pub fn measure(spec: &TaskSpec, episodes: usize) -> Result<ExpertQuality> {
    let started = Instant::now();
    let expert = Expert::for_task(spec, 1)?;
    let mut env = StateEnv::new(spec)?;
    let scores = score_episodes(
        &mut env,
        |state, first| {
            if first {
                expert.reset(0)?;
            }
            Ok(expert.act(&[0], &[state.to_vec()])?.remove(0))
        },
        EXPERT_QUALITY_SEED_BASE,
        episodes,
    )?;
    Ok(ExpertQuality {
        task: spec.id.clone(),
        expert: expert.name().to_string(),
        metric: spec.metric.name().into(),
        first_seed: EXPERT_QUALITY_SEED_BASE,
        episodes,
        mean: mean(&scores).unwrap_or(f64::NAN),
        std: sample_std(&scores).unwrap_or(0.0),
        scores,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

/// Adds (or replaces) the task's entry of the experts file, keeping the others.
pub fn record(path: &Path, quality: &ExpertQuality) -> Result<()> {
    let mut all: BTreeMap<String, ExpertQuality> = if path.is_file() {
        let text = std::fs::read_to_string(path)?;
        serde_json::from_str(&text)
            .with_context(|| format!("{} is not an experts file; move it aside and measure again", path.display()))?
    } else {
        BTreeMap::new()
    };
    all.insert(quality.task.clone(), quality.clone());
    write_atomic(path, serde_json::to_string_pretty(&all)?.as_bytes())?;
    Ok(())
}
