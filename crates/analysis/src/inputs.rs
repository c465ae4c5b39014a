//! What every analysis reads: the models (an id with weights, or a trained
//! checkpoint) and frames of a task's demo store, prepared as the policy sees
//! them (centre crop 224, the encoder's normalisation); and the header every
//! analysis writes at the top of its JSON.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use coinbench_core::protocol::CROP;
use coinbench_core::write_atomic;
use coinbench_demos::store::{gather_frames, DemoStore};
use coinbench_models::preprocess::crop_normalize;
use coinbench_models::{build_encoder, load_weights, Addon, BlockTrace, Encoder, ModelId, Weights};
use coinbench_run::checkpoint;
use coinbench_run::job::demos_dir;
use coinbench_run::preset::Preset;
use serde_json::{json, Value};
use tch::{nn::VarStore, Device, Tensor};

/// Images per forward pass: bounds the memory a ViT-L trace takes.
pub const BATCH: i64 = 8;

/// The seed of random initialisation (`--weights none`), so that runs repeat.
pub const INIT_SEED: i64 = 0;

/// A model ready to analyse.
pub struct AnalysedModel {
    /// How figures and tables name it: the id, or the id and the checkpoint.
    pub label: String,
    pub id: ModelId,
    /// The weights argument (`none`, `mvp:PATH`, …) or the checkpoint's.
    pub weights: String,
    /// The checkpoint directory it was trained into, if any.
    pub checkpoint: Option<PathBuf>,
    pub encoder: Box<dyn Encoder>,
    pub device: Device,
    _vs: VarStore,
}

impl AnalysedModel {
    /// The block trace of already-normalised images, or an error for encoders without blocks.
    pub fn trace(&self, images: &Tensor) -> Result<BlockTrace> {
        coinbench_models::no_grad(|| self.encoder.trace(&images.to_device(self.device))).with_context(|| {
            format!(
                "{} has no transformer blocks: this analysis is for ViTs (compute works for every model)",
                self.label
            )
        })
    }

    /// Frames (N×H×W×3 uint8) → this encoder's input, on its device.
    pub fn policy_view(&self, frames: &Tensor) -> Tensor {
        crop_normalize(frames, CROP as i64, &self.encoder.normalization()).to_device(self.device)
    }

    fn describe(&self) -> Value {
        json!({
            "label": self.label,
            "model": self.id.to_string(),
            "weights": self.weights,
            "checkpoint": self.checkpoint.as_ref().map(|p| p.display().to_string()),
        })
    }
}

/// `model` is a model id (built with `weights`; `none` is random initialisation
/// with a fixed seed) or a checkpoint directory saved by training (its own model
/// and trained weights; `weights` is not used).
pub fn load_model(model: &str, weights: &str, device: Device) -> Result<AnalysedModel> {
    let path = Path::new(model);
    if checkpoint::is_checkpoint(path) {
        let (config, encoder, vs) = checkpoint::load_encoder(path, device)?;
        let id = config.model_id()?;
        return Ok(AnalysedModel {
            label: format!("{id} ({})", checkpoint_name(path)),
            id,
            weights: config.weights.clone(),
            checkpoint: Some(path.to_path_buf()),
            encoder,
            device,
            _vs: vs,
        });
    }
    if path.is_dir() || model.contains('/') {
        bail!("{model} is neither a model id nor a checkpoint directory (it holds no config.json); checkpoints are saved under results/checkpoints/");
    }
    let parsed = Weights::parse(weights)?;
    let id = ModelId::parse(model)?.with_weights(&parsed);
    tch::manual_seed(INIT_SEED);
    let (mut vs, encoder) = coinbench_models::build_on(device, |vs| {
        let encoder = build_encoder(&id, vs.root() / "encoder")?;
        load_weights(vs, &id, &parsed)?;
        Ok(encoder)
    })?;
    vs.freeze();
    Ok(AnalysedModel {
        label: id.to_string(),
        id,
        weights: weights.to_string(),
        checkpoint: None,
        encoder,
        device,
        _vs: vs,
    })
}

/// `…/<task>/<row>/seed100` → `<task>/<row>/seed100`: enough to tell checkpoints apart.
fn checkpoint_name(dir: &Path) -> String {
    let parts: Vec<String> =
        dir.components().rev().take(3).map(|c| c.as_os_str().to_string_lossy().into_owned()).collect();
    parts.into_iter().rev().collect::<Vec<_>>().join("/")
}

/// What the results can and cannot say about these models, printed and recorded.
pub fn caveats(models: &[AnalysedModel]) -> Vec<String> {
    let mut notes = Vec::new();
    for m in models {
        if m.checkpoint.is_some() {
            continue;
        }
        if Weights::parse(&m.weights).map(|w| w == Weights::Random).unwrap_or(false) {
            notes.push(format!(
                "{}: random initialisation (--weights none): the results say nothing about pretrained or trained models",
                m.label
            ));
        }
        if m.id.addon != Addon::None {
            notes.push(format!(
                "{}: the add-on is untrained (CoIn starts with γ = 0, adapters with zero up-projections), so it computes \
                 what its ViT does; analyse a trained checkpoint (results/checkpoints/…) to see what the add-on changes",
                m.label
            ));
        }
    }
    notes
}

/// The demo store of `task` under the preset named `preset`, or an error that
/// says how to make one.
pub fn task_store(task: &str, preset: &str) -> Result<PathBuf> {
    let spec = coinbench_core::TaskSpec::load(task)?;
    let preset = Preset::named(preset)?;
    let dir = demos_dir(&preset, &spec.id);
    if !dir.join(coinbench_demos::store::META_FILE).is_file() {
        bail!(
            "no demo store for {} under preset {} (looked in {}): make one with `coinbench demos generate {} --preset {}` \
             (MetaWorld) or `coinbench demos import {} FILE.pickle --preset {}`, or name a store with --demos DIR",
            spec.id,
            preset.name,
            dir.display(),
            spec.id,
            preset.name,
            spec.id,
            preset.name
        );
    }
    Ok(dir)
}

/// Frames of one task's demo store.
pub struct Frames {
    pub task: String,
    pub domain: coinbench_core::Domain,
    pub store: PathBuf,
    pub frames_sha256: String,
    /// Global row indices in the store.
    pub indices: Vec<usize>,
    /// N×H×W×3 uint8, as stored.
    pub pixels: Tensor,
}

/// `count` frames spread evenly over the store (the middle of each of `count`
/// equal stretches), so that every episode phase is represented.
pub fn frames_from_store(dir: &Path, count: usize) -> Result<Frames> {
    let store = DemoStore::open(dir)?;
    let total = store.num_frames();
    if count == 0 {
        bail!("asked for 0 images: give --images 1 or more");
    }
    let count = count.min(total);
    let indices: Vec<usize> = (0..count).map(|i| (2 * i + 1) * total / (2 * count)).collect();
    let meta = store.meta();
    Ok(Frames {
        task: meta.task.clone(),
        domain: meta.domain,
        store: dir.to_path_buf(),
        frames_sha256: store.frames_sha256().to_string(),
        pixels: gather_frames(&store, &indices, Device::Cpu),
        indices,
    })
}

/// Runs `f` on every forward-pass batch of `frames` as `model` sees them
/// (normalised, on its device), with a progress bar labelled `what`.
pub fn for_each_batch(
    what: &str,
    model: &AnalysedModel,
    frames: &[Frames],
    mut f: impl FnMut(&Tensor) -> Result<()>,
) -> Result<()> {
    let total: usize = frames.iter().map(|fr| fr.indices.len().div_ceil(BATCH as usize)).sum();
    let bar = coinbench_core::progress::bar(true, total, &format!("{what} {}", model.label));
    for fr in frames {
        for images in model.policy_view(&fr.pixels).split(BATCH, 0) {
            f(&images)?;
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    Ok(())
}

/// The JSON every analysis starts with: what was analysed, on which frames, and the caveats.
pub fn header(analysis: &str, models: &[AnalysedModel], frames: &[Frames]) -> serde_json::Map<String, Value> {
    let mut head = serde_json::Map::new();
    head.insert("schema".into(), json!(format!("coinbench.analysis.{analysis}/1")));
    head.insert("models".into(), Value::Array(models.iter().map(AnalysedModel::describe).collect()));
    head.insert(
        "frames".into(),
        Value::Array(
            frames
                .iter()
                .map(|f| {
                    json!({"task": f.task, "store": f.store.display().to_string(),
                           "frames_sha256": f.frames_sha256, "indices": f.indices})
                })
                .collect(),
        ),
    );
    head.insert("caveats".into(), json!(caveats(models)));
    head
}

/// The file stem of an analysis over `frames`: `fourier_<task>` or `fourier_<n>-tasks`.
pub fn stem(out: &Path, analysis: &str, frames: &[Frames]) -> PathBuf {
    match frames {
        [one] => out.join(format!("{analysis}_{}", one.task)),
        many => out.join(format!("{analysis}_{}-tasks", many.len())),
    }
}

/// The tasks for a figure's title: their ids, or how many when more than three.
pub fn tasks_title(frames: &[Frames]) -> String {
    if frames.len() <= 3 {
        frames.iter().map(|f| f.task.as_str()).collect::<Vec<_>>().join(", ")
    } else {
        format!("{} tasks", frames.len())
    }
}

/// Writes `stem.json` atomically.
pub fn write_json(stem: &Path, value: &Value) -> Result<PathBuf> {
    let path = stem.with_extension("json");
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    write_atomic(&path, serde_json::to_string_pretty(value)?.as_bytes())
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}
