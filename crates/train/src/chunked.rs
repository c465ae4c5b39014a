//! The exact chunked encoder backward: the paper's batch on a GPU that cannot hold every
//! frame's activations at once, with the unchunked step's gradient.
//!
//! A finetune or PEFT step encodes the batch's distinct frames (≈768 for 256 samples of
//! 3-frame histories) with autograd, so it holds every frame's saved activations: ~100 GB
//! for ViT-B/16. This path instead
//! 1. encodes the frames in chunks without autograd;
//! 2. makes those features a leaf, runs the policy forward and backward on the whole
//!    batch (its input BatchNorm sees every sample, as in the paper), and keeps the
//!    features' gradient `g`;
//! 3. chunk by chunk, recomputes the encoder with autograd and backpropagates `g`'s
//!    rows (`Σ f·g`, whose gradient is `Jᵀg` for the chunk, exactly).
//!
//! The encoder gradient is the sum of the chunks' `Jᵀg`, which is the unchunked one (to
//! float summation order) because the encoder's forward is per frame: LayerNorm is per
//! token and no ViT here has dropout or drop-path. BatchNorm in training mode is not per
//! frame (ResNet, CoIn's and ViT-Adapter's CNNs): with `encoder_batch_norm: batch` those
//! are refused the chunked path; `running` (PyTorch's eval mode, as CortexBench's loaders
//! leave a model) makes them per frame. It costs one more encoder forward per step and
//! holds one chunk's activations. `micro_batch` is the other choice: pieces of the batch,
//! each normalised by the policy's BatchNorm on its own, not the paper's statistics.

use anyhow::{bail, Result};
use coinbench_models::adam::Gradients;
use serde::{Deserialize, Serialize};
use tch::{nn::VarStore, Device, Kind, Tensor};

use crate::optim::GroupedOptimizer;

/// The encoder's BatchNorms while the encoder trains.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EncoderBatchNorm {
    /// Each batch's statistics over its frames, updating the running ones (PyTorch's
    /// training mode): what finetuning did before the setting existed.
    Batch,
    /// The running statistics, left as loaded (PyTorch's eval mode); γ and β still train.
    Running,
}

/// Whether the encoder computes statistics across frames when it trains: it has
/// BatchNorms (their running means are variables) run in training mode.
pub fn crosses_frames(encoder_vs: &VarStore, batch_norm: EncoderBatchNorm) -> bool {
    batch_norm == EncoderBatchNorm::Batch && encoder_vs.variables().keys().any(|n| n.ends_with("running_mean"))
}

/// Refuses an explicit chunk the encoder cannot be chunked exactly at.
pub fn check_chunk(chunk: Option<usize>, encoder_vs: &VarStore, batch_norm: EncoderBatchNorm) -> Result<()> {
    match chunk {
        Some(0) => bail!("`encoder_chunk` is 0: give the frames per encoder chunk (at least 1), or leave it unset"),
        Some(n) if crosses_frames(encoder_vs, batch_norm) => bail!(
            "`encoder_chunk` {n}: this encoder's BatchNorms use each batch's statistics (`encoder_batch_norm: batch`), \
             so chunking it would change its output; set `encoder_batch_norm` to `running` (BatchNorm in eval mode, \
             as CortexBench's loaders leave it) or use `micro_batch` instead"
        ),
        _ => Ok(()),
    }
}

/// `[start, len)` of each chunk of `n` rows.
fn spans(n: i64, chunk: i64) -> impl Iterator<Item = (i64, i64)> {
    (0..n).step_by(chunk.max(1) as usize).map(move |start| (start, chunk.min(n - start)))
}

/// The loss (from `loss_of` on the features of `frames`) and its gradients for the
/// optimiser, with the encoder (`encode`: frames → features, autograd as the caller's
/// grad mode is) run `chunk` frames at a time. Equal to backpropagating `loss_of(encode(frames))`.
pub fn backward_in_chunks(
    encode: &dyn Fn(&Tensor) -> Tensor,
    frames: &Tensor,
    chunk: usize,
    loss_of: impl FnOnce(&Tensor) -> Tensor,
    optimizer: &GroupedOptimizer,
) -> (Tensor, Gradients) {
    let n = frames.size()[0];
    let chunk = chunk as i64;
    let features = coinbench_models::no_grad(|| {
        let pieces: Vec<Tensor> = spans(n, chunk).map(|(s, l)| encode(&frames.narrow(0, s, l))).collect();
        Tensor::cat(&pieces, 0)
    });
    let leaf = features.detach().set_requires_grad(true);
    let loss = loss_of(&leaf);
    let (mut grads, feature_grad) = optimizer.gradients_and_input(&loss, &leaf);
    for (start, len) in spans(n, chunk) {
        let recomputed = encode(&frames.narrow(0, start, len));
        let surrogate = (recomputed * feature_grad.narrow(0, start, len)).sum(Kind::Float);
        grads.add(optimizer.gradients(&surrogate));
    }
    (loss, grads)
}

/// The peak of a chunk's backward over its saved activations, allowed for in the chunk.
pub const BACKWARD_MARGIN: f64 = 1.15;

/// The activation bytes one frame holds in the encoder's training forward on CUDA device
/// `index`, measured on `probe` frames with the caching allocator's peak.
fn bytes_per_frame(encode: &dyn Fn(&Tensor) -> Tensor, probe: &Tensor, index: usize) -> Result<u64> {
    use coinbench_sim::torch_state::{cuda_allocated, reset_cuda_peak};
    reset_cuda_peak(index)?;
    let (before, _) = cuda_allocated(index)?;
    let features = encode(probe);
    let (_, peak) = cuda_allocated(index)?;
    drop(features);
    Ok((peak.saturating_sub(before) / probe.size()[0].max(1) as u64).max(1))
}

/// The chunk that fits CUDA device `index`'s free memory (what the driver reports free,
/// less `reserve` bytes for the step's gradients and workspace), from one frame's
/// activation bytes measured on `probe` (times [`BACKWARD_MARGIN`]).
pub fn fitting_chunk(
    encode: &dyn Fn(&Tensor) -> Tensor,
    probe: &Tensor,
    device: Device,
    reserve: u64,
) -> Result<usize> {
    let Device::Cuda(index) = device else { bail!("the chunk is measured on CUDA devices only") };
    let per_frame = bytes_per_frame(encode, probe, index)?;
    let (free, _) = coinbench_sim::torch_state::cuda_memory(index)?;
    let (allocated, _) = coinbench_sim::torch_state::cuda_allocated(index)?;
    // What the caching allocator holds but does not use is free to this process too.
    let reserved = coinbench_sim::torch_state::cuda_reserved(index)?;
    let budget = (free + reserved.saturating_sub(allocated)).saturating_sub(reserve);
    // The backward holds a few of a block's activation gradients per frame on top of the
    // saved activations (each tokens × 4·width, ~3% of them for ViT-B): a margin of 15%.
    let chunk = (budget as f64 / (per_frame as f64 * BACKWARD_MARGIN)) as usize;
    anyhow::ensure!(
        chunk >= 1,
        "CUDA device {index} has {:.2} GB free beyond the step's {:.2} GB of gradients, less than one frame's \
         {:.2} GB of activations: use a smaller model or a GPU with more memory",
        budget as f64 / 1e9,
        reserve as f64 / 1e9,
        per_frame as f64 / 1e9
    );
    Ok(chunk)
}
