//! Bottleneck adapters: AdaptFormer (parallel to each block's MLP, scaled by
//! 0.1) and RoboAdapter (Houlsby-style, in series after each block's MLP), and
//! the bottleneck MLPs of CoIn's PEFT variant.
//!
//! Every adapter's up-projection starts at zero (AdaptFormer's "lora" init),
//! so an adapted ViT starts as the pretrained one. The adapters live outside
//! the backbone tree (`adapters.{block}.{down,up}`) so that a checkpoint of the
//! plain ViT loads unchanged.

use tch::nn;

use crate::config::{AdapterConfig, AdapterPlacement};
use crate::layers::Bottleneck;
use crate::vit::MlpAdapter;

/// One bottleneck per adapted block, indexed by block.
#[derive(Debug)]
pub struct BlockAdapters {
    placement: AdapterPlacement,
    scale: f64,
    per_block: Vec<Option<Bottleneck>>,
}

impl BlockAdapters {
    /// `p` is the `adapters` path; `depth` the ViT's block count.
    pub fn new(p: &nn::Path, width: i64, depth: usize, cfg: &AdapterConfig) -> BlockAdapters {
        let per_block = (0..depth)
            .map(|i| cfg.blocks.contains(&i).then(|| Bottleneck::new(p / i, width, cfg.bottleneck)))
            .collect();
        BlockAdapters { placement: cfg.placement, scale: cfg.scale, per_block }
    }

    pub fn for_block(&self, i: usize) -> MlpAdapter<'_> {
        match self.per_block.get(i).and_then(|a| a.as_ref()) {
            None => MlpAdapter::None,
            Some(a) => match self.placement {
                AdapterPlacement::ParallelMlp => MlpAdapter::Parallel(a, self.scale),
                AdapterPlacement::SerialMlp => MlpAdapter::Serial(a),
            },
        }
    }
}
