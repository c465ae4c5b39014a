//! The checkpoint an expert training resumes from: one safetensors file holding the
//! agent (networks, temperature, optimiser moments), the replay buffer, the best
//! snapshot so far and, as a byte tensor, the JSON of where the run stands. One file,
//! so that replacing it (atomically) can never pair a run's tensors with another
//! moment's record.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use tch::Tensor;

use crate::expert::ExpertCard;

pub const CHECKPOINT_SCHEMA: &str = "coinbench.expert-checkpoint/1";
const PROGRESS_KEY: &str = "checkpoint.progress_json";

/// Where a training stands at an episode's end.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Progress {
    pub schema: String,
    /// Policy steps done; the next episode starts after them.
    pub step: usize,
    /// Episodes done.
    pub episode: u64,
    pub last_return: f64,
    /// The card so far: recipe, selection curve, best snapshot's step and score, time spent.
    pub card: ExpertCard,
}

pub struct Checkpoint {
    pub progress: Progress,
    pub tensors: HashMap<String, Tensor>,
}

/// Writes `tensors` and `progress` to `path`, replacing it only once complete.
pub fn write(path: &Path, progress: &Progress, tensors: Vec<(String, Tensor)>) -> Result<()> {
    let json = serde_json::to_vec(progress)?;
    let mut all = tensors;
    all.push((PROGRESS_KEY.into(), Tensor::from_slice(&json)));
    write_tensors_atomic(path, &all)
}

/// Writes a safetensors file beside `path` and renames it over `path` once complete.
pub fn write_tensors_atomic(path: &Path, tensors: &[(String, Tensor)]) -> Result<()> {
    coinbench_core::write_atomic_with(path, false, |tmp| {
        Tensor::write_safetensors(tensors, tmp).with_context(|| format!("writing {}", path.display()))
    })
}

/// The checkpoint at `path`, if there is one.
pub fn read(path: &Path) -> Result<Option<Checkpoint>> {
    if !path.is_file() {
        return Ok(None);
    }
    let unreadable = || {
        format!(
            "{} is not a readable expert-training checkpoint; move it aside (or pass --fresh) to start the training over",
            path.display()
        )
    };
    let tensors: HashMap<String, Tensor> =
        Tensor::read_safetensors(path).with_context(unreadable)?.into_iter().collect();
    let json = tensors.get(PROGRESS_KEY).with_context(unreadable)?;
    let progress: Progress = serde_json::from_slice(&Vec::<u8>::try_from(json)?).with_context(unreadable)?;
    anyhow::ensure!(
        progress.schema == CHECKPOINT_SCHEMA,
        "{}: schema {} (this build reads {CHECKPOINT_SCHEMA})",
        unreadable(),
        progress.schema
    );
    Ok(Some(Checkpoint { progress, tensors }))
}
