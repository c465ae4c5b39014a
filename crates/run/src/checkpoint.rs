//! The best checkpoint of a run: encoder and policy as safetensors, with the run's
//! full config as JSON beside them, written into a temporary directory and renamed
//! into place so that a crash never leaves a half-written checkpoint (a crash between
//! the two renames of a replacement is finished by the next save or load: [`recover`]).
//! Weights load strictly: every missing, unexpected, misshapen or mistyped tensor is named.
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
use tch::{nn::VarStore, Device, Tensor};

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
    recover(dir)?;
    let (tmp, old) = (sibling(dir, "partial"), sibling(dir, "old"));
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
        std::fs::rename(dir, &old)?;
        // A crash here leaves `.old` and a complete `.partial`: `recover` finishes the swap.
        std::fs::rename(&tmp, dir)?;
        std::fs::remove_dir_all(&old)?;
    } else {
        std::fs::rename(&tmp, dir)?;
    }
    Ok(())
}

/// `<parent>/.<name>.<suffix>`: the staging (`partial`) and replaced (`old`) copies of `dir`.
fn sibling(dir: &Path, suffix: &str) -> PathBuf {
    dir.with_file_name(format!(".{}.{suffix}", dir.file_name().unwrap_or_default().to_string_lossy()))
}

/// Finishes a replacement that a crash interrupted: with `dir` gone, a staged copy whose
/// config is written (the last file [`save`] writes) becomes `dir`; without one, the
/// replaced copy comes back. A leftover replaced copy beside a complete `dir` is removed.
pub fn recover(dir: &Path) -> Result<()> {
    let (tmp, old) = (sibling(dir, "partial"), sibling(dir, "old"));
    if !dir.exists() {
        if tmp.join("config.json").is_file() {
            std::fs::rename(&tmp, dir).with_context(|| format!("recovering {}", dir.display()))?;
        } else if old.join("config.json").is_file() {
            std::fs::rename(&old, dir).with_context(|| format!("recovering {}", dir.display()))?;
        }
    }
    if dir.exists() && old.exists() {
        std::fs::remove_dir_all(&old)?;
    }
    Ok(())
}

/// Loads `file` into `vs` exactly: every variable from a tensor of its name, shape and
/// dtype, nothing left over (`VarStore::load` ignores extra tensors and casts dtypes).
pub fn load_strictly(vs: &mut VarStore, file: &Path) -> Result<()> {
    let saved: std::collections::BTreeMap<String, Tensor> =
        Tensor::read_safetensors(file).with_context(|| format!("reading {}", file.display()))?.into_iter().collect();
    let variables = vs.variables();
    let mut problems = Vec::new();
    for (name, var) in &variables {
        match saved.get(name) {
            None => problems.push(format!("missing {name}")),
            Some(t) if t.size() != var.size() => {
                problems.push(format!("{name}: shape {:?} in the file, {:?} in the model", t.size(), var.size()))
            }
            Some(t) if t.kind() != var.kind() => {
                problems.push(format!("{name}: {:?} in the file, {:?} in the model", t.kind(), var.kind()))
            }
            Some(_) => {}
        }
    }
    problems.extend(saved.keys().filter(|k| !variables.contains_key(*k)).map(|k| format!("unexpected {k}")));
    if !problems.is_empty() {
        let shown = problems.iter().take(8).cloned().collect::<Vec<_>>().join("; ");
        let more = if problems.len() > 8 { format!(" and {} more", problems.len() - 8) } else { String::new() };
        anyhow::bail!(
            "{} does not fit the model it is loaded into ({shown}{more}): it belongs to another model or \
             version; retrain, or load it with the coinbench that wrote it",
            file.display()
        );
    }
    tch::no_grad(|| {
        for (name, mut var) in variables {
            var.copy_(&saved[&name].to_device(var.device()));
        }
    });
    Ok(())
}

/// Loads the weights of a checkpoint saved by [`save`] into existing variable stores
/// (an interrupted run's snapshot, into the run being resumed). Returns its config.
pub fn restore(dir: &Path, encoder_vs: &mut VarStore, policy_vs: &mut VarStore) -> Result<RunConfig> {
    recover(dir)?;
    let config_path = dir.join("config.json");
    let text = std::fs::read_to_string(&config_path).with_context(|| format!("reading {}", config_path.display()))?;
    let config: RunConfig = serde_json::from_str(&text)
        .with_context(|| format!("{} is not a valid checkpoint config", config_path.display()))?;
    load_strictly(encoder_vs, &dir.join(ENCODER_FILE)).context("restoring the encoder")?;
    load_strictly(policy_vs, &dir.join(POLICY_FILE)).context("restoring the policy")?;
    Ok(config)
}

/// Loads a checkpoint directory saved by [`save`] onto `device`.
pub fn load(dir: &Path, device: Device) -> Result<Checkpoint> {
    let (config, encoder, encoder_vs) = load_encoder(dir, device)?;
    let mut policy_vs = VarStore::new(device);
    let policy = Policy::new(&(policy_vs.root() / "policy"), config.policy.clone());
    load_strictly(&mut policy_vs, &dir.join(POLICY_FILE))?;
    policy_vs.freeze();
    Ok(Checkpoint { config, encoder, encoder_vs, policy, policy_vs })
}

/// Whether `dir` looks like a checkpoint directory (it holds a `config.json`).
pub fn is_checkpoint(dir: &Path) -> bool {
    dir.join("config.json").is_file()
}

/// The run config and the trained encoder of a checkpoint (no policy), frozen.
pub fn load_encoder(dir: &Path, device: Device) -> Result<(RunConfig, Box<dyn Encoder>, VarStore)> {
    recover(dir)?;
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
    load_strictly(&mut encoder_vs, &dir.join(ENCODER_FILE))?;
    encoder_vs.freeze();
    Ok((config, encoder, encoder_vs))
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    fn store(vars: &[(&str, i64, Kind)]) -> VarStore {
        let vs = VarStore::new(Device::Cpu);
        for &(name, n, kind) in vars {
            vs.root().add(name, Tensor::arange(n, (kind, Device::Cpu)), true);
        }
        vs
    }

    #[test]
    fn weights_load_strictly_naming_every_mismatch() {
        let tmp = tempfile::tempdir().unwrap();
        let file = tmp.path().join("w.safetensors");
        store(&[("a", 2, Kind::Float), ("b", 3, Kind::Float)]).save(&file).unwrap();
        let mut same = store(&[("a", 2, Kind::Float), ("b", 3, Kind::Float)]);
        let mut vars = same.variables();
        tch::no_grad(|| vars.get_mut("a").unwrap().zero_());
        load_strictly(&mut same, &file).unwrap();
        assert_eq!(Vec::<f32>::try_from(&same.variables()["a"]).unwrap(), [0.0, 1.0]);

        let mut other = store(&[("a", 4, Kind::Float), ("c", 3, Kind::Float)]);
        let err = format!("{:#}", load_strictly(&mut other, &file).unwrap_err());
        for part in ["a: shape [2] in the file, [4] in the model", "missing c", "unexpected b"] {
            assert!(err.contains(part), "{part}: {err}");
        }
        let mut doubles = store(&[("a", 2, Kind::Double), ("b", 3, Kind::Float)]);
        let err = format!("{:#}", load_strictly(&mut doubles, &file).unwrap_err());
        assert!(err.contains("a: Float in the file, Double in the model"), "{err}");
    }

    /// A checkpoint directory holding `what` in its config.
    fn checkpoint_dir(dir: &Path, what: &str) {
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join(ENCODER_FILE), what).unwrap();
        std::fs::write(dir.join("config.json"), what).unwrap();
    }

    #[test]
    fn a_replacement_interrupted_between_its_renames_is_finished() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("seed100");
        // Killed after the first rename: the old copy aside, the new one complete.
        checkpoint_dir(&sibling(&dir, "old"), "old");
        checkpoint_dir(&sibling(&dir, "partial"), "new");
        recover(&dir).unwrap();
        assert_eq!(std::fs::read_to_string(dir.join("config.json")).unwrap(), "new");
        assert!(!sibling(&dir, "old").exists() && !sibling(&dir, "partial").exists());

        // Killed after the first rename with the new copy unfinished: the old one comes back.
        std::fs::rename(&dir, sibling(&dir, "old")).unwrap();
        std::fs::create_dir_all(sibling(&dir, "partial")).unwrap();
        std::fs::write(sibling(&dir, "partial").join(ENCODER_FILE), "half").unwrap();
        recover(&dir).unwrap();
        assert_eq!(std::fs::read_to_string(dir.join("config.json")).unwrap(), "new");
        assert!(!sibling(&dir, "old").exists());

        // Killed before the old copy was removed: it goes.
        checkpoint_dir(&sibling(&dir, "old"), "older");
        recover(&dir).unwrap();
        assert!(!sibling(&dir, "old").exists());
        assert!(dir.join("config.json").is_file());
    }
}
