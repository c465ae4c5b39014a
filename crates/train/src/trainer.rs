//! The behaviour-cloning training loop: strategies `frozen`, `finetune` and `peft`.
//!
//! Every step of every demo episode is one sample: the frames `t−2, t−1, t` (padded at
//! the episode's start), the proprio of step `t` → the expert's action at `t`, regressed
//! with MSE.
//!
//! * `frozen`: the encoder never trains. Each demo frame's feature is computed exactly
//!   once (batched, `no_grad`, eval mode) and cached on disk under
//!   `results/cache/features/KEY/`, where KEY hashes the encoder's label, a fingerprint
//!   of all its parameter values (this is the weights' identity, whatever file or random
//!   seed they came from), the demo store's frame checksum and the crop; runs with
//!   other seeds reuse it. Only the policy trains, on cached features.
//! * `finetune`: every encoder parameter trains with the grouped AdamW of
//!   [`crate::optim`] (layer-wise decay, weight decay, warm-up + cosine).
//! * `peft`: only the encoder's added parameters (`Encoder::is_added`: CoIn, adapters)
//!   and the policy train.
//!
//! Training batches are uint8 frames gathered from the store's memory map (only the
//! distinct frames of the batch's histories, so an episode start's repeated frame is
//! encoded once), moved to the device and cropped/normalised there.
//!
//! Evaluation is the caller's: `eval(epoch)` runs after epoch `epoch` (1-based) when
//! CortexBench's schedule says so ([`coinbench_core::protocol::evaluates_after`]: after 6, 11, …, 96 and
//! 100 of 100); the best score (ties: the later) is the run's.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use coinbench_models::adam::Gradients;
use coinbench_models::{preprocess, Encoder};
use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tch::{nn::VarStore, Device, Kind, Reduction, Tensor};

pub use crate::chunked::EncoderBatchNorm;
use crate::numerics::Numerics;
use crate::optim::{GroupedOptimizer, LrSchedule, OptimConfig, Owner};
use crate::policy::{flare_fuse, history_indices, Policy, HISTORY};
use coinbench_demos::store::{gather_frames, DemoStore};

/// How the encoder is trained (one enum for the trainer and the result files).
pub use coinbench_core::Strategy;

/// Devices as text in configs: `cpu`, `cuda:N`, `mps`.
mod device_text {
    use serde::{Deserialize, Deserializer, Serializer};
    use tch::Device;

    pub fn to_text(device: Device) -> String {
        match device {
            Device::Cpu => "cpu".into(),
            Device::Cuda(i) => format!("cuda:{i}"),
            Device::Mps => "mps".into(),
            Device::Vulkan => "vulkan".into(),
        }
    }

    pub fn from_text(text: &str) -> Result<Device, String> {
        match text {
            "cpu" => Ok(Device::Cpu),
            "mps" => Ok(Device::Mps),
            "vulkan" => Ok(Device::Vulkan),
            "cuda" => Ok(Device::Cuda(0)),
            t => t
                .strip_prefix("cuda:")
                .and_then(|i| i.parse().ok())
                .map(Device::Cuda)
                .ok_or_else(|| format!("unknown device `{t}`")),
        }
    }

    pub fn serialize<S: Serializer>(device: &Device, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&to_text(*device))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Device, D::Error> {
        let text = String::deserialize(d)?;
        from_text(&text).map_err(serde::de::Error::custom)
    }
}

pub use device_text::{from_text as parse_device, to_text as device_name};

/// The schedule and optimiser settings a preset chooses: the paper's recipe, or a
/// machine-sized one. Serialised flat (a preset file sets `epochs`, `encoder_lr`, … by name).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainRecipe {
    pub epochs: usize,
    /// Evaluate every this many epochs (and after the last): 5 in the protocol.
    pub eval_every: usize,
    pub batch_size: usize,
    /// Forward/backward each batch in pieces of this many samples, accumulating the
    /// gradients (one optimiser step per batch): activation memory then scales with
    /// the piece, not the batch. BatchNorm sees each piece's statistics. None: whole batches.
    #[serde(default)]
    pub micro_batch: Option<usize>,
    /// Frames per encoder chunk of the exact chunked backward ([`crate::chunked`]) when
    /// the encoder trains: the step's gradient is the whole batch's, holding one chunk's
    /// activations. None: automatic (on CUDA the chunk that fits the free memory; on the
    /// CPU whole batches).
    #[serde(default)]
    pub encoder_chunk: Option<usize>,
    /// The encoder's BatchNorms while it trains (ResNet, CoIn's and ViT-Adapter's CNNs):
    /// `batch` (None) or `running` ([`EncoderBatchNorm`]).
    #[serde(default)]
    pub encoder_batch_norm: Option<EncoderBatchNorm>,
    /// TF32 in CUDA matrix products and convolutions. None: off (IEEE fp32, as the CPU).
    #[serde(default)]
    pub tf32: Option<bool>,
    /// Repeatable CUDA backward passes ([`crate::numerics`]). None: on.
    #[serde(default)]
    pub deterministic: Option<bool>,
    pub warmup_epochs: usize,
    /// Off: a constant encoder rate after warm-up.
    pub cosine: bool,
    #[serde(flatten)]
    pub optim: OptimConfig,
}

impl TrainRecipe {
    /// Whether the encoder's BatchNorms run in training mode (batch statistics) when it trains.
    pub fn encoder_batch_statistics(&self) -> bool {
        self.encoder_batch_norm.unwrap_or(EncoderBatchNorm::Batch) == EncoderBatchNorm::Batch
    }

    /// The paper's recipe (ARCHITECTURE.md, Training recipe): 100 epochs of 256, evaluated
    /// every 5, cosine after 5 warm-up epochs, and the paper's optimiser settings.
    pub fn paper() -> Self {
        TrainRecipe {
            epochs: 100,
            eval_every: coinbench_core::protocol::EVAL_EVERY,
            batch_size: 256,
            micro_batch: None,
            encoder_chunk: None,
            encoder_batch_norm: None,
            tf32: None,
            deterministic: None,
            warmup_epochs: 5,
            cosine: true,
            optim: OptimConfig::paper(),
        }
    }
}

/// Every setting of a training run: the recipe, and what this run adds to it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub strategy: Strategy,
    #[serde(flatten)]
    pub recipe: TrainRecipe,
    #[serde(with = "device_text")]
    pub device: Device,
    pub seed: u64,
    /// Centre crop applied on the device before the encoder (224; a no-op on 224 frames).
    pub crop: i64,
    /// What the encoder is (model id and weights spec); part of the feature cache key.
    pub encoder_label: String,
    /// Where frozen features are cached; `None`: `results/cache/features`.
    pub feature_cache_dir: Option<PathBuf>,
    /// Frames per encoder forward when filling the feature cache.
    pub encode_batch_size: usize,
    /// Epochs already done by an interrupted run whose weights were restored: training
    /// goes on from the next one, with the same data order and learning-rate schedule.
    #[serde(default)]
    pub resume_after_epoch: usize,
    /// The optimiser state saved with the restored weights
    /// ([`GroupedOptimizer::save_state`]): the moments go on too, so that a resumed run
    /// equals an unbroken one bit for bit. `None` with `resume_after_epoch > 0`: the
    /// moments start afresh.
    #[serde(default)]
    pub resume_optimizer: Option<PathBuf>,
    /// Stop after this many optimiser steps in all (the memory benchmark trains a few
    /// steps on stores of several sizes); `None`: every batch of every epoch.
    #[serde(default)]
    pub max_steps: Option<usize>,
    pub show_progress: bool,
}

impl TrainConfig {
    /// The paper's recipe for one run.
    pub fn paper(strategy: Strategy, device: Device, seed: u64, encoder_label: &str) -> Self {
        Self::with_recipe(TrainRecipe::paper(), strategy, device, seed, encoder_label)
    }

    pub fn with_recipe(
        recipe: TrainRecipe,
        strategy: Strategy,
        device: Device,
        seed: u64,
        encoder_label: &str,
    ) -> Self {
        TrainConfig {
            strategy,
            recipe,
            device,
            seed,
            crop: coinbench_core::protocol::CROP as i64,
            encoder_label: encoder_label.to_string(),
            feature_cache_dir: None,
            encode_batch_size: 64,
            resume_after_epoch: 0,
            resume_optimizer: None,
            max_steps: None,
            show_progress: true,
        }
    }

    /// Whether `eval` runs after epoch `epoch` (1-based) of `self.epochs`.
    pub fn evaluates_after(&self, epoch: usize) -> bool {
        coinbench_core::protocol::evaluates_after(epoch, self.recipe.epochs, self.recipe.eval_every)
    }

    /// The numerics this run's settings choose on its device.
    pub fn numerics(&self) -> Numerics {
        Numerics::chosen(self.device, self.recipe.tf32, self.recipe.deterministic)
    }

    fn cache_root(&self) -> PathBuf {
        self.feature_cache_dir.clone().unwrap_or_else(coinbench_core::paths::feature_cache_dir)
    }
}

/// What one epoch did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochReport {
    /// 1-based.
    pub epoch: usize,
    pub mean_loss: f64,
    /// The evaluation score after this epoch, where one ran.
    pub score: Option<f64>,
    /// Encoder peak-group rate at the epoch's last step (None when the encoder is frozen).
    pub encoder_lr: Option<f64>,
    /// The policy's rate (constant: the schedule scales the encoder only).
    #[serde(default)]
    pub policy_lr: f64,
    /// The whole epoch, its evaluation included.
    pub seconds: f64,
    /// Training samples (3-frame histories: optimiser steps × batch size) per second of
    /// the epoch's training.
    #[serde(default)]
    pub samples_per_s: f64,
    /// Peak resident memory of the process so far (VmHWM), in MB, where the OS says.
    #[serde(default)]
    pub peak_rss_mb: Option<f64>,
}

/// What a run did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainSummary {
    pub epochs: Vec<EpochReport>,
    pub best_score: Option<f64>,
    pub best_epoch: Option<usize>,
    /// Demo frames passed through the encoder to fill the feature cache in this run
    /// (frozen: the number of demo frames on a cache miss, 0 on a hit).
    pub frames_encoded_for_cache: usize,
    pub feature_cache: Option<PathBuf>,
    pub feature_cache_hit: bool,
    pub seconds: f64,
}

/// A small seeded generator (SplitMix64) for the shuffles: deterministic per seed and
/// epoch, independent of libtorch's generator.
struct Shuffler(u64);

impl Shuffler {
    fn new(seed: u64, epoch: usize) -> Self {
        Shuffler(seed ^ (epoch as u64).wrapping_mul(0xA076_1D64_78BD_642F))
    }

    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Fisher–Yates.
    fn shuffle<T>(&mut self, items: &mut [T]) {
        for i in (1..items.len()).rev() {
            let j = (self.next_u64() % (i as u64 + 1)) as usize;
            items.swap(i, j);
        }
    }
}

/// Sets which encoder parameters train for a strategy, restoring the previous flags when
/// dropped (so a caller's VarStore is left as it was).
struct TrainableFlags {
    saved: Vec<(Tensor, bool)>,
}

impl TrainableFlags {
    fn apply(strategy: Strategy, encoder: &dyn Encoder, vs: &VarStore) -> Self {
        let mut saved = Vec::new();
        for (name, tensor) in vs.variables() {
            let was = tensor.requires_grad();
            // Buffers (BatchNorm statistics) and parameters the caller froze stay as they are.
            if !was {
                continue;
            }
            let trains = match strategy {
                Strategy::Frozen => false,
                Strategy::Finetune => true,
                Strategy::Peft => encoder.is_added(&name),
            };
            let _ = tensor.set_requires_grad(trains);
            saved.push((tensor, was));
        }
        TrainableFlags { saved }
    }
}

impl Drop for TrainableFlags {
    fn drop(&mut self) {
        for (tensor, was) in &self.saved {
            let _ = tensor.set_requires_grad(*was);
        }
    }
}

/// Encoder features for `N×H×W×3` uint8 frames (on any device): cropped and normalised
/// on the frames' device, `N × feature_dim`.
pub fn encode_frames(encoder: &dyn Encoder, frames_u8: &Tensor, crop: i64, train: bool) -> Tensor {
    let images = preprocess::crop_normalize(frames_u8, crop, &encoder.normalization());
    encoder.forward_t(&images, train)
}

/// Actions for a batch of frame histories: `frames_u8_hist` is `N×3×H×W×3` uint8 (oldest
/// first), `proprio` `N×P` (the current step's). Runs in eval mode without gradients.
pub fn act(
    encoder: &dyn Encoder,
    policy: &Policy,
    frames_u8_hist: &Tensor,
    proprio: Option<&Tensor>,
    crop: i64,
) -> Tensor {
    coinbench_models::no_grad(|| {
        let size = frames_u8_hist.size();
        let n = size[0];
        let flat = frames_u8_hist.reshape([n * HISTORY as i64, size[2], size[3], size[4]]);
        let features = encode_frames(encoder, &flat, crop, false).view([n, HISTORY as i64, -1]);
        act_on_features(policy, &features, proprio)
    })
}

/// Actions from feature histories `N×3×D` (e.g. from [`crate::policy::FrameHistory`]),
/// eval mode, no gradients.
pub fn act_on_features(policy: &Policy, feature_hist: &Tensor, proprio: Option<&Tensor>) -> Tensor {
    coinbench_models::no_grad(|| {
        let proprio = proprio.map(|p| p.to_device(feature_hist.device()));
        policy.forward_t(&flare_fuse(feature_hist, proprio.as_ref()), false)
    })
}

/// Frozen features of every demo frame, `num_frames × D`, on the training device.
pub struct FeatureCache {
    pub dir: PathBuf,
    pub features: Tensor,
    /// Frames encoded to build it now (0 when it was read from disk).
    pub frames_encoded: usize,
}

/// A fingerprint of every variable of the encoder (names, shapes, kinds, bytes): the
/// identity of its weights however they were made.
fn weights_fingerprint(vs: &VarStore) -> String {
    let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    let mut hasher = Sha256::new();
    coinbench_models::no_grad(|| {
        for (name, tensor) in vars {
            let cpu = tensor.to_device(Device::Cpu).contiguous();
            hasher.update(name.as_bytes());
            hasher.update(format!("{:?}{:?}", cpu.size(), cpu.kind()).as_bytes());
            let numel = cpu.numel();
            let mut bytes = vec![0u8; numel * cpu.kind().elt_size_in_bytes()];
            cpu.copy_data_u8(&mut bytes, numel);
            hasher.update(&bytes);
        }
    });
    hex::encode(hasher.finalize())
}

/// The cache key's inputs, also written beside the features for people reading the cache.
fn cache_identity(cfg: &TrainConfig, encoder: &dyn Encoder, vs: &VarStore, store: &DemoStore) -> serde_json::Value {
    let norm = encoder.normalization();
    let numerics = cfg.numerics();
    serde_json::json!({
        "cache_version": 1,
        // Features differ between device kinds and precisions at fp32 rounding (≈1e-3 with TF32).
        "device_kind": numerics.device_kind,
        "fp32_precision": numerics.fp32_precision,
        "encoder": cfg.encoder_label,
        "weights_fingerprint": weights_fingerprint(vs),
        "feature_dim": encoder.feature_dim(),
        "normalization": { "mean": norm.mean, "std": norm.std },
        "frames_sha256": store.frames_sha256(),
        "frame_shape": store.frame_shape(),
        "num_frames": store.num_frames(),
        "crop": cfg.crop,
    })
}

fn cache_key(identity: &serde_json::Value) -> String {
    coinbench_core::files::sha256_hex(identity.to_string().as_bytes())
}

/// The frozen-feature cache key of (encoder, weights, store, crop, device kind, precision)
/// under `cfg`: the name of its directory under the cache root.
pub fn feature_cache_key(cfg: &TrainConfig, encoder: &dyn Encoder, vs: &VarStore, store: &DemoStore) -> String {
    cache_key(&cache_identity(cfg, encoder, vs, store))[..32].to_string()
}

fn read_features(path: &Path, rows: usize, dim: usize) -> Option<Tensor> {
    let bytes = std::fs::read(path).ok()?;
    if bytes.len() != rows * dim * 4 {
        return None;
    }
    let values = coinbench_core::f32s_from_le(&bytes);
    Some(Tensor::from_slice(&values).view([rows as i64, dim as i64]))
}

/// Loads the frozen features for (encoder, weights, store, crop) from the cache, or
/// computes every frame's feature once and stores them (atomically: a temporary
/// directory renamed into place).
pub fn frozen_features(
    cfg: &TrainConfig,
    encoder: &dyn Encoder,
    enc_vs: &VarStore,
    store: &DemoStore,
) -> Result<FeatureCache> {
    let identity = cache_identity(cfg, encoder, enc_vs, store);
    let key = cache_key(&identity);
    let dir = cfg.cache_root().join(&key[..32]);
    let features_path = dir.join("features.f32");
    let rows = store.num_frames();
    let dim = encoder.feature_dim() as usize;
    if let Some(features) = read_features(&features_path, rows, dim) {
        return Ok(FeatureCache { dir, features: features.to_device(cfg.device), frames_encoded: 0 });
    }

    let bar = coinbench_core::progress::bar(cfg.show_progress, rows, "features");
    let mut pieces = Vec::new();
    let mut encoded = 0;
    let batch = cfg.encode_batch_size.max(1);
    coinbench_models::no_grad(|| -> Result<()> {
        let indices: Vec<usize> = (0..rows).collect();
        let lower = format!("lower `encode_batch_size` ({batch})");
        for chunk in indices.chunks(batch) {
            let features = crate::guard::libtorch("encoding the demos' frames", &lower, || {
                encode_frames(encoder, &gather_frames(store, chunk, cfg.device), cfg.crop, false)
            })?;
            if features.size() != [chunk.len() as i64, dim as i64] {
                bail!("encoder returned features of shape {:?} for {} frames", features.size(), chunk.len());
            }
            pieces.push(features.to_device(Device::Cpu).to_kind(Kind::Float));
            encoded += chunk.len();
            bar.inc(chunk.len() as u64);
        }
        Ok(())
    })?;
    bar.finish_and_clear();
    let features = Tensor::cat(&pieces, 0).contiguous();

    let root = cfg.cache_root();
    std::fs::create_dir_all(&root).with_context(|| format!("cannot create {}", root.display()))?;
    // Unique per process and call, so concurrent runs never write into one directory.
    static WRITES: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let write_id = WRITES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = root.join(format!("{}.partial-{}-{write_id}", &key[..32], std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)?;
    }
    std::fs::create_dir_all(&tmp)?;
    let values: Vec<f32> = Vec::<f32>::try_from(&features.view([-1]))?;
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let mut file = std::fs::File::create(tmp.join("features.f32"))?;
    file.write_all(&bytes)?;
    file.sync_all()?;
    std::fs::write(tmp.join("key.json"), serde_json::to_string_pretty(&identity)?)?;
    if dir.exists() {
        // A stale or concurrent entry: ours is complete, replace it.
        let _ = std::fs::remove_dir_all(&dir);
    }
    if let Err(e) = std::fs::rename(&tmp, &dir) {
        // Another run may have just put the same entry in place; ours is then redundant.
        let _ = std::fs::remove_dir_all(&tmp);
        if !dir.join("features.f32").is_file() {
            return Err(e).with_context(|| format!("cannot move the feature cache into {}", dir.display()));
        }
    }
    Ok(FeatureCache { dir, features: features.to_device(cfg.device), frames_encoded: encoded })
}

/// Each sample's frame-history rows (3 per sample, flattened), in the order of `samples`.
fn histories_of(store: &DemoStore, samples: &[usize]) -> Vec<usize> {
    samples.iter().flat_map(|&t| history_indices(store.episode_start_of(t), t)).collect()
}

/// Actions and proprio of `samples` as tensors on `device`.
fn targets_of(store: &DemoStore, samples: &[usize], device: Device) -> (Tensor, Option<Tensor>) {
    let n = samples.len() as i64;
    let actions: Vec<f32> = samples.iter().flat_map(|&t| store.action(t).iter().copied()).collect();
    let actions = Tensor::from_slice(&actions).view([n, store.action_dim() as i64]).to_device(device);
    let proprio = (store.proprio_dim() > 0).then(|| {
        let values: Vec<f32> = samples.iter().flat_map(|&t| store.proprio(t).iter().copied()).collect();
        Tensor::from_slice(&values).view([n, store.proprio_dim() as i64]).to_device(device)
    });
    (actions, proprio)
}

/// The distinct frames of samples' histories (ascending rows, uint8 on `device`) and,
/// per history row, its position among them (Int64 on `device`).
fn distinct_frames(store: &DemoStore, samples: &[usize], device: Device) -> (Tensor, Tensor) {
    let rows = histories_of(store, samples);
    let mut distinct = rows.clone();
    distinct.sort_unstable();
    distinct.dedup();
    let position: HashMap<usize, i64> = distinct.iter().enumerate().map(|(i, &r)| (r, i as i64)).collect();
    let inverse: Vec<i64> = rows.iter().map(|r| position[r]).collect();
    (gather_frames(store, &distinct, device), Tensor::from_slice(&inverse).to_device(device))
}

/// Feature histories `N×3×D` of `samples` from the features of their distinct frames.
fn histories_from(distinct_features: &Tensor, inverse: &Tensor, samples: usize) -> Tensor {
    distinct_features.index_select(0, inverse).view([samples as i64, HISTORY as i64, -1])
}

/// Feature histories `N×3×D` for samples, encoding each distinct frame once.
fn encoded_histories(
    encoder: &dyn Encoder,
    store: &DemoStore,
    samples: &[usize],
    crop: i64,
    device: Device,
    train: bool,
) -> Tensor {
    let (frames, inverse) = distinct_frames(store, samples, device);
    histories_from(&encode_frames(encoder, &frames, crop, train), &inverse, samples.len())
}

/// Feature histories `N×3×D` for samples from cached features.
fn cached_histories(store: &DemoStore, cache: &Tensor, samples: &[usize]) -> Tensor {
    let rows: Vec<i64> = histories_of(store, samples).into_iter().map(|r| r as i64).collect();
    let index = Tensor::from_slice(&rows).to_device(cache.device());
    cache.index_select(0, &index).view([samples.len() as i64, HISTORY as i64, -1])
}

/// Mean MSE of the policy on the store's samples `frames` (all: `0..store.num_frames()`),
/// eval mode: a check of the fit.
pub fn bc_loss(
    encoder: &dyn Encoder,
    policy: &Policy,
    store: &DemoStore,
    frames: std::ops::Range<usize>,
    crop: i64,
    device: Device,
    batch_size: usize,
) -> Result<f64> {
    anyhow::ensure!(
        !frames.is_empty() && frames.end <= store.num_frames(),
        "frames {frames:?} of a store of {} frames",
        store.num_frames()
    );
    let samples: Vec<usize> = frames.collect();
    let mut total = 0.0;
    coinbench_models::no_grad(|| -> Result<()> {
        for chunk in samples.chunks(batch_size.max(1)) {
            let features = encoded_histories(encoder, store, chunk, crop, device, false);
            let (actions, proprio) = targets_of(store, chunk, device);
            let predicted = policy.forward_t(&flare_fuse(&features, proprio.as_ref()), false);
            let loss = predicted.mse_loss(&actions, Reduction::Sum).double_value(&[]);
            total += loss / store.action_dim() as f64;
        }
        Ok(())
    })?;
    Ok(total / samples.len() as f64)
}

fn check_shapes(encoder: &dyn Encoder, policy: &Policy, store: &DemoStore) -> Result<()> {
    let pc = policy.config();
    if pc.feature_dim != encoder.feature_dim() {
        bail!("the policy expects {}-d features, the encoder gives {}", pc.feature_dim, encoder.feature_dim());
    }
    let sizes = [
        ("outputs", "actions", pc.action_dim as usize, store.action_dim()),
        ("takes", "proprio values", pc.proprio_dim as usize, store.proprio_dim()),
    ];
    for (verb, what, policy, demos) in sizes {
        if policy != demos {
            bail!("the policy {verb} {policy} {what}, the demos of {} have {demos}", store.meta().task);
        }
    }
    Ok(())
}

fn check_recipe(recipe: &TrainRecipe) -> Result<()> {
    if recipe.epochs == 0 || recipe.batch_size < 2 {
        bail!(
            "need at least one epoch and batches of at least 2 (BatchNorm), got {} and {}",
            recipe.epochs,
            recipe.batch_size
        );
    }
    Ok(())
}

/// Evaluates after `epoch` when the schedule says so, keeping the best (score, epoch).
fn evaluate_if_due(
    cfg: &TrainConfig,
    epoch: usize,
    optimizer: &GroupedOptimizer,
    eval: &mut EvalFn,
    best: &mut Option<(f64, usize)>,
) -> Result<Option<f64>> {
    if !cfg.evaluates_after(epoch) {
        return Ok(None);
    }
    let score = eval(epoch, optimizer).with_context(|| format!("evaluation after epoch {epoch}"))?;
    if coinbench_core::protocol::becomes_best(score, best.map(|(b, _)| b)) {
        *best = Some((score, epoch));
    }
    Ok(Some(score))
}

/// One AdamW over the policy and, unless the encoder is frozen, its trainable parameters.
fn build_optimizer(
    cfg: &TrainConfig,
    encoder: &dyn Encoder,
    enc_vs: &VarStore,
    pol_vs: &VarStore,
) -> Result<GroupedOptimizer> {
    let encoder_trains = cfg.strategy.trains_encoder();
    let optimizer = GroupedOptimizer::for_encoder_and_policy(
        encoder_trains.then_some((encoder, enc_vs)),
        pol_vs,
        &cfg.recipe.optim,
    )?;
    if encoder_trains && !optimizer.groups().iter().any(|g| g.owner == Owner::Encoder) {
        bail!(
            "strategy {} trains encoder parameters, but the encoder has none to train{}",
            cfg.strategy,
            if cfg.strategy == Strategy::Peft {
                " (no added module: use a model id with +coin or an adapter)"
            } else {
                ""
            }
        );
    }
    Ok(optimizer)
}

/// The BC loss of one batch and its gradients for `optimizer`'s parameters (summed over
/// micro-batches when the recipe says so, each weighted by its share of the batch), the
/// encoder run `chunk` frames at a time when given ([`crate::chunked`]).
fn backward_batch(
    cfg: &TrainConfig,
    learner: (&dyn Encoder, &Policy),
    data: (&DemoStore, Option<&FeatureCache>),
    optimizer: &GroupedOptimizer,
    batch: &[usize],
    chunk: Option<usize>,
) -> (f64, Gradients) {
    let ((encoder, policy), (store, cache)) = (learner, data);
    let pieces: Vec<&[usize]> = match cfg.recipe.micro_batch {
        Some(m) if m >= 2 && m < batch.len() => batch.chunks(m).filter(|p| p.len() >= 2).collect(),
        _ => vec![batch],
    };
    let used: usize = pieces.iter().map(|p| p.len()).sum();
    let encoder_train = cfg.recipe.encoder_batch_statistics();
    let mut batch_loss = 0.0;
    let mut grads: Option<Gradients> = None;
    for piece in pieces {
        let (actions, proprio) = targets_of(store, piece, cfg.device);
        let weight = piece.len() as f64 / used as f64;
        let loss_of = |features: &Tensor| {
            let predicted = policy.forward_t(&flare_fuse(features, proprio.as_ref()), true);
            predicted.mse_loss(&actions, Reduction::Mean) * weight
        };
        let (loss, piece_grads) = match (cache, chunk) {
            (Some(cache), _) => {
                let loss = loss_of(&cached_histories(store, &cache.features, piece));
                let grads = optimizer.gradients(&loss);
                (loss, grads)
            }
            (None, Some(chunk)) if chunk < HISTORY * piece.len() => {
                let (frames, inverse) = distinct_frames(store, piece, cfg.device);
                let encode = |f: &Tensor| encode_frames(encoder, f, cfg.crop, encoder_train);
                let distinct_loss = |features: &Tensor| loss_of(&histories_from(features, &inverse, piece.len()));
                crate::chunked::backward_in_chunks(&encode, &frames, chunk, distinct_loss, optimizer)
            }
            (None, _) => {
                let loss = loss_of(&encoded_histories(encoder, store, piece, cfg.crop, cfg.device, encoder_train));
                let grads = optimizer.gradients(&loss);
                (loss, grads)
            }
        };
        match grads.as_mut() {
            Some(sum) => sum.add(piece_grads),
            None => grads = Some(piece_grads),
        }
        batch_loss += loss.double_value(&[]);
    }
    (batch_loss, grads.expect("a batch has at least one piece"))
}

/// The BC loss of `batch` (sample rows of `store`, whole or in the recipe's micro-batches)
/// and its gradients for `optimizer`'s parameters, as one training step computes them,
/// with the encoder run `chunk` frames at a time when given (the exact chunked backward).
/// Training's encoder is trained: no feature cache.
pub fn batch_gradients(
    cfg: &TrainConfig,
    learner: Learner,
    store: &DemoStore,
    optimizer: &GroupedOptimizer,
    batch: &[usize],
    chunk: Option<usize>,
) -> (f64, Gradients) {
    backward_batch(cfg, (learner.encoder, learner.policy), (store, None), optimizer, batch, chunk)
}

/// What training fits: the encoder and the policy, with the variable stores that hold
/// their parameters (on `TrainConfig::device`).
#[derive(Clone, Copy)]
pub struct Learner<'a> {
    pub encoder: &'a dyn Encoder,
    pub encoder_vs: &'a VarStore,
    pub policy: &'a Policy,
    pub policy_vs: &'a VarStore,
}

/// The evaluation callback: the score after `epoch` trained epochs. It sees the optimiser
/// so that a resume snapshot can save its state with the weights.
pub type EvalFn<'a> = dyn FnMut(usize, &GroupedOptimizer) -> Result<f64> + 'a;

/// Trains the learner's policy (and, for finetune/peft, its encoder) on `store`, calling
/// `eval(epoch, optimizer)` after the epochs [`TrainConfig::evaluates_after`] names and
/// `on_epoch` after every epoch.
pub fn train(
    cfg: &TrainConfig,
    learner: Learner,
    store: &DemoStore,
    eval: &mut EvalFn,
    on_epoch: &mut dyn FnMut(&EpochReport),
) -> Result<TrainSummary> {
    let Learner { encoder, encoder_vs: enc_vs, policy, policy_vs: pol_vs } = learner;
    let started = Instant::now();
    check_shapes(encoder, policy, store)?;
    check_recipe(&cfg.recipe)?;
    cfg.numerics().apply()?;
    tch::manual_seed(cfg.seed as i64);

    let flags = TrainableFlags::apply(cfg.strategy, encoder, enc_vs);
    let cache = match cfg.strategy {
        Strategy::Frozen => Some(frozen_features(cfg, encoder, enc_vs, store)?),
        Strategy::Finetune | Strategy::Peft => None,
    };
    let encoder_trains = cfg.strategy.trains_encoder();
    let mut optimizer = build_optimizer(cfg, encoder, enc_vs, pol_vs)?;
    if let Some(state) = &cfg.resume_optimizer {
        optimizer.load_state(state)?;
    }
    let chunk = encoder_chunk(cfg, encoder, enc_vs, store)?;

    let num_samples = store.num_frames();
    // A last batch of one sample cannot be batch-normalised: it is dropped.
    let steps_per_epoch = num_samples / cfg.recipe.batch_size + usize::from(num_samples % cfg.recipe.batch_size >= 2);
    let schedule = LrSchedule::new(cfg.recipe.warmup_epochs, cfg.recipe.epochs, steps_per_epoch, cfg.recipe.cosine);
    let peak_encoder_lr =
        optimizer.groups().iter().filter(|g| g.owner == Owner::Encoder).map(|g| g.peak_lr).fold(f64::NAN, f64::max);

    // The epoch and batch bars are drawn together, one above the other.
    let bars = coinbench_core::progress::multi();
    let shown = |bar: indicatif::ProgressBar| if cfg.show_progress { bars.add(bar) } else { bar };
    let epochs_bar = shown(coinbench_core::progress::bar(cfg.show_progress, cfg.recipe.epochs, "epochs"));
    let mut reports = Vec::with_capacity(cfg.recipe.epochs);
    let mut best: Option<(f64, usize)> = None;
    let mut step = cfg.resume_after_epoch * steps_per_epoch;
    epochs_bar.set_position(cfg.resume_after_epoch as u64);
    for epoch in cfg.resume_after_epoch + 1..=cfg.recipe.epochs {
        let epoch_started = Instant::now();
        let batches_bar = shown(coinbench_core::progress::bar(cfg.show_progress, steps_per_epoch, "batches"));
        let pass = EpochPass { cfg, encoder, policy, store, cache: cache.as_ref(), schedule: &schedule, chunk };
        let steps_before = step;
        let mean_loss = pass.run(epoch, &mut optimizer, &mut step, &batches_bar)?;
        let train_seconds = crate::timing::synced_seconds(cfg.device, epoch_started);
        batches_bar.finish_and_clear();
        let score = evaluate_if_due(cfg, epoch, &optimizer, eval, &mut best)?;
        let report = EpochReport {
            epoch,
            mean_loss,
            score,
            encoder_lr: encoder_trains.then(|| peak_encoder_lr * schedule.factor(step.saturating_sub(1))),
            policy_lr: cfg.recipe.optim.policy_lr,
            seconds: epoch_started.elapsed().as_secs_f64(),
            samples_per_s: ((step - steps_before) * cfg.recipe.batch_size) as f64 / train_seconds.max(1e-9),
            peak_rss_mb: coinbench_core::files::peak_rss_bytes().map(|b| b as f64 / 1e6),
        };
        epochs_bar.inc(1);
        epochs_bar
            .set_message(format!("loss {mean_loss:.4}") + &score.map_or(String::new(), |s| format!(" score {s:.1}")));
        on_epoch(&report);
        reports.push(report);
    }
    epochs_bar.finish_and_clear();
    drop(flags);
    Ok(TrainSummary {
        epochs: reports,
        best_score: best.map(|b| b.0),
        best_epoch: best.map(|b| b.1),
        frames_encoded_for_cache: cache.as_ref().map_or(0, |c| c.frames_encoded),
        feature_cache_hit: cache.as_ref().is_some_and(|c| c.frames_encoded == 0),
        feature_cache: cache.map(|c| c.dir),
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// Frames per encoder chunk of this run's steps, None for whole pieces: the recipe's
/// `encoder_chunk`, else on CUDA the chunk that fits the free memory (whole pieces when
/// they fit), else none. Only where the encoder trains and is chunked exactly.
pub fn encoder_chunk(
    cfg: &TrainConfig,
    encoder: &dyn Encoder,
    enc_vs: &VarStore,
    store: &DemoStore,
) -> Result<Option<usize>> {
    if !cfg.strategy.trains_encoder() {
        return Ok(None);
    }
    let batch_norm = cfg.recipe.encoder_batch_norm.unwrap_or(EncoderBatchNorm::Batch);
    crate::chunked::check_chunk(cfg.recipe.encoder_chunk, enc_vs, batch_norm)?;
    let piece = cfg.recipe.micro_batch.unwrap_or(cfg.recipe.batch_size).min(cfg.recipe.batch_size);
    let frames_per_piece = HISTORY * piece;
    if cfg.recipe.encoder_chunk.is_some() || !cfg.device.is_cuda() || crate::chunked::crosses_frames(enc_vs, batch_norm)
    {
        // A chunk that holds a piece's every frame is the whole piece.
        return Ok(cfg.recipe.encoder_chunk.filter(|&c| c < frames_per_piece));
    }
    // The step's other tensors: the trainable parameters' gradients, their running sum
    // and one chunk's, and a GB for the allocator's rounding and cuBLAS/cuDNN workspaces.
    let trainable: i64 = enc_vs.variables().values().filter(|t| t.requires_grad()).map(|t| t.numel() as i64).sum();
    let reserve = 3 * 4 * trainable as u64 + (1 << 30);
    let probe = gather_frames(store, &[0, store.num_frames().min(2) - 1], cfg.device);
    let encode = |f: &Tensor| encode_frames(encoder, f, cfg.crop, cfg.recipe.encoder_batch_statistics());
    let fit = crate::guard::libtorch("measuring the encoder's memory per frame", "use a smaller model", || {
        crate::chunked::fitting_chunk(&encode, &probe, cfg.device, reserve)
    })??;
    if cfg.show_progress {
        eprintln!(
            "encoder chunk: {} frames fit the free memory of {} ({} per step){}",
            fit,
            device_name(cfg.device),
            frames_per_piece,
            if fit < frames_per_piece { "; the step runs chunked" } else { "" }
        );
    }
    Ok((fit < frames_per_piece).then_some(fit))
}

/// One epoch over the demos in the seed's shuffled order.
struct EpochPass<'a> {
    cfg: &'a TrainConfig,
    encoder: &'a dyn Encoder,
    policy: &'a Policy,
    store: &'a DemoStore,
    cache: Option<&'a FeatureCache>,
    schedule: &'a LrSchedule,
    /// Frames per encoder chunk ([`encoder_chunk`]).
    chunk: Option<usize>,
}

impl EpochPass<'_> {
    /// Steps through the epoch's batches (a last one of a single sample is dropped:
    /// BatchNorm cannot normalise it), counting `step`; returns the mean batch loss.
    fn run(&self, epoch: usize, optimizer: &mut GroupedOptimizer, step: &mut usize, bar: &ProgressBar) -> Result<f64> {
        let cfg = self.cfg;
        let mut order: Vec<usize> = (0..self.store.num_frames()).collect();
        Shuffler::new(cfg.seed, epoch).shuffle(&mut order);
        let (mut loss_sum, mut batches) = (0.0, 0);
        for batch in order.chunks(cfg.recipe.batch_size).filter(|b| b.len() >= 2) {
            if cfg.max_steps.is_some_and(|m| *step >= m) {
                break;
            }
            let encoder_lr_factor = cfg.strategy.trains_encoder().then(|| self.schedule.factor(*step));
            let lower = match (self.chunk, cfg.recipe.micro_batch) {
                (Some(c), _) => format!("lower the preset's `encoder_chunk` ({c} frames)"),
                (None, micro_batch) => match micro_batch {
                    Some(m) => {
                        format!("lower the preset's `micro_batch` ({m}) or `batch_size` ({})", cfg.recipe.batch_size)
                    }
                    None => format!(
                    "set the preset's `encoder_chunk` (frames per encoder chunk, exact) or `micro_batch`, or lower \
                     `batch_size` ({})",
                    cfg.recipe.batch_size
                ),
                },
            };
            let batch_loss = step_on_batch(optimizer, encoder_lr_factor, epoch, |optimizer| {
                crate::guard::libtorch(&format!("the training step of epoch {epoch}"), &lower, || {
                    let data = (self.store, self.cache);
                    backward_batch(cfg, (self.encoder, self.policy), data, optimizer, batch, self.chunk)
                })
            })?;
            *step += 1;
            loss_sum += batch_loss;
            batches += 1;
            bar.inc(1);
            bar.set_message(format!("loss {batch_loss:.4}"));
        }
        Ok(loss_sum / batches.max(1) as f64)
    }
}

/// One optimiser step: the encoder's rate from the schedule (when it trains), the
/// batch's loss and gradients from `backward`, the step. Returns the batch's loss; a loss
/// that is no longer finite stops training with the remedy.
fn step_on_batch(
    optimizer: &mut GroupedOptimizer,
    encoder_lr_factor: Option<f64>,
    epoch: usize,
    backward: impl FnOnce(&GroupedOptimizer) -> Result<(f64, Gradients)>,
) -> Result<f64> {
    if let Some(factor) = encoder_lr_factor {
        optimizer.set_lr_factor(Owner::Encoder, factor)?;
    }
    let (loss, grads) = backward(optimizer)?;
    if !loss.is_finite() {
        bail!("the training loss became {loss} at epoch {epoch}: lower the learning rates");
    }
    optimizer.step_with(&grads);
    Ok(loss)
}
