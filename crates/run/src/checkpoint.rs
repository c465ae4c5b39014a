//! The best checkpoint of a run: encoder and policy as safetensors, with the run's
//! full config as JSON beside them, written into a temporary directory and renamed
//! into place so that a crash never leaves a half-written checkpoint.
//!
//! ```text
//! results/checkpoints/<preset>/<task>/<row-slug>/seed<S>/
//!     config.json           RunConfig (+ the best epoch and score)
//!     encoder.safetensors   every encoder variable (also the frozen / random-init ones)
//!     policy.safetensors    the BC policy, BatchNorm statistics included
//!     optimizer.safetensors the optimiser's moments and step count (resume snapshots only)
//! ```

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use coinbench_core::write_atomic;
use coinbench_core::{RenderSettings, TaskSpec};
use coinbench_models::{build_encoder, Encoder, ModelId, Weights};
use serde::{Deserialize, Serialize};
use tch::{nn::VarStore, Device};

use crate::preset::Preset;
use coinbench_train::optim::GroupedOptimizer;
use coinbench_train::policy::{Policy, PolicyConfig};
use coinbench_train::trainer::Strategy;

pub const CHECKPOINT_SCHEMA: &str = "coinbench.checkpoint/1";

/// Everything that defines a run: saved beside its checkpoint and in its result file.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunConfig {
    pub schema: String,
    /// The task as run (horizon already capped by the preset).
    pub task: TaskSpec,
    pub preset: Preset,
    pub model: String,
    /// The weights argument as given (`mvp:PATH`, `none`, ...).
    pub weights: String,
    pub strategy: Strategy,
    pub seed: u64,
    pub render: RenderSettings,
    pub eval_episodes: usize,
    pub demos: usize,
    pub demo_store: PathBuf,
    pub demo_frames_sha256: String,
    pub policy: PolicyConfig,
    #[serde(default)]
    pub best_epoch: Option<usize>,
    #[serde(default)]
    pub best_score: Option<f64>,
    /// The epoch after which these weights were saved.
    #[serde(default)]
    pub saved_epoch: Option<usize>,
}

impl RunConfig {
    /// The model as trained: PEFT runs train CoIn's PEFT variant (its bottlenecks
    /// are in the checkpoint), as `run::run_seed` builds it.
    pub fn model_id(&self) -> Result<ModelId> {
        let id = ModelId::parse(&self.model)?.with_weights(&Weights::parse(&self.weights)?);
        Ok(if self.strategy == Strategy::Peft { id.peft_variant() } else { id })
    }
}

/// A loaded checkpoint, ready to evaluate.
pub struct Checkpoint {
    pub config: RunConfig,
    pub encoder: Box<dyn Encoder>,
    pub encoder_vs: VarStore,
    pub policy: Policy,
    pub policy_vs: VarStore,
}

/// Where one weights file of a checkpoint comes from.
pub enum WeightsFile<'a> {
    /// Serialised from the variables.
    Save(&'a VarStore),
    /// Hard-linked from another checkpoint's file holding the same weights: a frozen
    /// encoder, or the run's best checkpoint that the resume snapshot repeats, is then
    /// not written again at every evaluation (hundreds of MB for a ViT-B).
    Link(PathBuf),
}

impl WeightsFile<'_> {
    fn write(&self, to: &Path) -> Result<()> {
        match self {
            WeightsFile::Save(vs) => vs.save(to).with_context(|| format!("saving {}", to.display())),
            WeightsFile::Link(from) => std::fs::hard_link(from, to)
                .or_else(|_| std::fs::copy(from, to).map(|_| ()))
                .with_context(|| format!("linking {} to {}", from.display(), to.display())),
        }
    }
}

pub const ENCODER_FILE: &str = "encoder.safetensors";
pub const POLICY_FILE: &str = "policy.safetensors";
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";

/// Saves the encoder, the policy, `config` and (for a resume snapshot) the optimiser's
/// state into `dir`, replacing what was there; each weights file is either serialised
/// or linked from another checkpoint.
pub fn save(
    dir: &Path,
    config: &RunConfig,
    encoder: WeightsFile,
    policy: WeightsFile,
    optimizer: Option<&GroupedOptimizer>,
) -> Result<()> {
    let parent = dir.parent().context("checkpoint dir has no parent")?;
    std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
    let tmp = parent.join(format!(".{}.partial", dir.file_name().unwrap_or_default().to_string_lossy()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)?;
    }
    std::fs::create_dir_all(&tmp)?;
    encoder.write(&tmp.join(ENCODER_FILE)).context("writing the encoder")?;
    policy.write(&tmp.join(POLICY_FILE)).context("writing the policy")?;
    if let Some(optimizer) = optimizer {
        optimizer.save_state(&tmp.join(OPTIMIZER_FILE)).context("writing the optimiser state")?;
    }
    write_atomic(&tmp.join("config.json"), serde_json::to_string_pretty(config)?.as_bytes())?;
    if dir.exists() {
        let old = parent.join(format!(".{}.old", dir.file_name().unwrap_or_default().to_string_lossy()));
        if old.exists() {
            std::fs::remove_dir_all(&old)?;
        }
        std::fs::rename(dir, &old)?;
        std::fs::rename(&tmp, dir)?;
        std::fs::remove_dir_all(&old)?;
    } else {
        std::fs::rename(&tmp, dir)?;
    }
    Ok(())
}

/// Loads the weights of a checkpoint saved by [`save`] into existing variable stores
/// (an interrupted run's snapshot, into the run being resumed). Returns its config.
pub fn restore(dir: &Path, encoder_vs: &mut VarStore, policy_vs: &mut VarStore) -> Result<RunConfig> {
    let config_path = dir.join("config.json");
    let text = std::fs::read_to_string(&config_path).with_context(|| format!("reading {}", config_path.display()))?;
    let config: RunConfig = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a valid checkpoint config", config_path.display()))?;
    encoder_vs
        .load(dir.join("encoder.safetensors"))
        .with_context(|| format!("restoring the encoder from {}", dir.display()))?;
    policy_vs
        .load(dir.join("policy.safetensors"))
        .with_context(|| format!("restoring the policy from {}", dir.display()))?;
    Ok(config)
}

/// Loads a checkpoint directory saved by [`save`] onto `device`.
pub fn load(dir: &Path, device: Device) -> Result<Checkpoint> {
    let (config, encoder, encoder_vs) = load_encoder(dir, device)?;
    let mut policy_vs = VarStore::new(device);
    let policy = Policy::new(&(policy_vs.root() / "policy"), config.policy.clone());
    tch::no_grad(|| policy_vs.load(dir.join("policy.safetensors")))
        .with_context(|| format!("loading {}/policy.safetensors", dir.display()))?;
    policy_vs.freeze();
    Ok(Checkpoint { config, encoder, encoder_vs, policy, policy_vs })
}

/// Whether `dir` looks like a checkpoint directory (it holds a `config.json`).
pub fn is_checkpoint(dir: &Path) -> bool {
    dir.join("config.json").is_file()
}

/// The run config and the trained encoder of a checkpoint (no policy), frozen.
pub fn load_encoder(dir: &Path, device: Device) -> Result<(RunConfig, Box<dyn Encoder>, VarStore)> {
    let config_path = dir.join("config.json");
    let text = std::fs::read_to_string(&config_path).with_context(|| {
        format!(
            "{} is not a checkpoint (no config.json); checkpoints are saved under results/checkpoints/",
            dir.display()
        )
    })?;
    let config: RunConfig = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a valid checkpoint config", config_path.display()))?;
    anyhow::ensure!(
        config.schema == CHECKPOINT_SCHEMA,
        "{}: checkpoint schema `{}`, this coinbench reads `{CHECKPOINT_SCHEMA}`",
        config_path.display(),
        config.schema
    );
    let id = config.model_id()?;
    let mut encoder_vs = VarStore::new(device);
    let encoder = build_encoder(&id, encoder_vs.root() / "encoder")?;
    tch::no_grad(|| encoder_vs.load(dir.join("encoder.safetensors")))
        .with_context(|| format!("loading {}/encoder.safetensors", dir.display()))?;
    encoder_vs.freeze();
    Ok((config, encoder, encoder_vs))
}
