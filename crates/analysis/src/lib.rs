//! The paper's analyses of what CoIn changes inside a ViT (its §5.3 and appendix),
//! run on the frames of a task's demo store exactly as the policy sees them:
//!
//! - [`fourier`]: the relative log amplitude of each block's Fourier-transformed
//!   patch-token map, from frequency 0 to π (more high frequency = more local detail);
//! - [`equivariance`]: the Pearson correlation between f₁..ᵢ(T(X)) and T(f₁..ᵢ(X))
//!   for every layer i under diagonal shifts T by whole patches;
//! - [`rollout`]: attention rollout (Abnar & Zuidema 2020), overlaid on the frames;
//! - [`counts`]: parameter and MAC counts of a model, analytically (as ptflops counts);
//! - [`compute`]: parameters, MACs and batch-1 latency, laid out like the paper's
//!   ViT-Adapter comparison table.
//!
//! Each writes JSON and a figure (PNG and SVG, or a PNG picture grid) under
//! `results/analysis/`. Everything is deterministic for fixed frames and weights.
//!
//! An add-on that has not been trained changes nothing to look at: CoIn starts
//! with γ = 0, so an untrained ViT+CoIn computes exactly what its ViT does. The
//! analyses are meant for trained checkpoints ([`inputs::load_model`] reads them).

pub mod compute;
pub mod counts;
pub mod equivariance;
pub mod figure;
pub mod fourier;
pub mod inputs;
pub mod rollout;

/// Where the analyses write by default: `results/analysis/`.
pub fn default_out_dir() -> std::path::PathBuf {
    coinbench_core::paths::results_dir().join("analysis")
}
