//! ViT-Adapter (Chen et al., ICLR 2023), the paper's comparison point: the same
//! spatial-prior CNN as CoIn, an Injector before each group of blocks and an
//! Extractor after it that writes the ViT's tokens back into the CNN
//! features, which the next Injector reads.
//!
//! The feature given to the policy is the ViT's [CLS] token, as for every
//! other ViT here. ViT-Adapter's dense-prediction head (the transposed
//! convolution, the four BatchNorms and the 1/4-scale projection) produces
//! only the pyramid for detection heads, which a [CLS] policy never reads, so
//! it is not built. See `VitAdapterConfig` for the counts this gives.

use tch::nn::{self, Init, Module};
use tch::Tensor;

use crate::coin::{flatten_levels, grid_centres, Injector, MsDeformAttn, SpatialPriorCnn};
use crate::config::{PyramidLevel, VitAdapterConfig};
use crate::layers::{layer_norm, linear};
use crate::roles::{ParamKind, ParamRole};

/// ViT-Adapter's ConvFFN: fc1 → 3×3 depth-wise conv on each level's map → GELU → fc2.
#[derive(Debug)]
struct ConvFfn {
    fc1: nn::Linear,
    dwconv: nn::Conv2D,
    fc2: nn::Linear,
}

impl ConvFfn {
    fn new(p: &nn::Path, width: i64, hidden: i64) -> ConvFfn {
        let dw = nn::ConvConfig { padding: 1, groups: hidden, bias: true, ..Default::default() };
        ConvFfn {
            fc1: linear(p / "fc1", width, hidden),
            dwconv: nn::conv2d(p / "dwconv" / "dwconv", hidden, hidden, 3, dw),
            fc2: linear(p / "fc2", hidden, width),
        }
    }

    fn forward(&self, x: &Tensor, shapes: &[(i64, i64)]) -> Tensor {
        let h = self.fc1.forward(x);
        let (b, _, c) = h.size3().unwrap();
        let mut start = 0;
        let parts: Vec<Tensor> = shapes
            .iter()
            .map(|&(hh, ww)| {
                let part = h.narrow(1, start, hh * ww).transpose(1, 2).reshape([b, c, hh, ww]);
                start += hh * ww;
                self.dwconv.forward(&part).flatten(2, 3).transpose(1, 2)
            })
            .collect();
        self.fc2.forward(&Tensor::cat(&parts, 1).gelu("none"))
    }
}

/// `c ← c + MSDeformAttn(LN(c), ref, LN(x))`, then `c ← c + ConvFFN(LN(c))`.
#[derive(Debug)]
struct Extractor {
    query_norm: nn::LayerNorm,
    feat_norm: nn::LayerNorm,
    attn: MsDeformAttn,
    ffn_norm: nn::LayerNorm,
    ffn: ConvFfn,
}

impl Extractor {
    fn new(p: &nn::Path, width: i64, cfg: &VitAdapterConfig) -> Extractor {
        let value_width = (width as f64 * cfg.deform_ratio) as i64;
        Extractor {
            query_norm: layer_norm(p / "query_norm", width, 1e-6),
            feat_norm: layer_norm(p / "feat_norm", width, 1e-6),
            attn: MsDeformAttn::new(&(p / "attn"), width, value_width, cfg.heads, 1, cfg.points),
            ffn_norm: layer_norm(p / "ffn_norm", width, 1e-6),
            ffn: ConvFfn::new(&(p / "ffn"), width, (width as f64 * cfg.cffn_ratio) as i64),
        }
    }

    fn forward(
        &self,
        c: &Tensor,
        c_ref: &Tensor,
        patches: &Tensor,
        grid: (i64, i64),
        c_shapes: &[(i64, i64)],
    ) -> Tensor {
        let attn = self.attn.forward(&self.query_norm.forward(c), c_ref, &self.feat_norm.forward(patches), &[grid]);
        let c = c + attn;
        let f = self.ffn.forward(&self.ffn_norm.forward(&c), c_shapes);
        c + f
    }
}

#[derive(Debug)]
struct Interaction {
    first_block: usize,
    last_block: usize,
    injector: Injector,
    extractor: Extractor,
}

#[derive(Debug)]
pub struct VitAdapter {
    cnn: SpatialPriorCnn,
    level_embed: Tensor,
    interactions: Vec<Interaction>,
    extra_extractors: Vec<Extractor>,
}

impl VitAdapter {
    /// `p` is the adapter's root (`vit_adapter`).
    pub fn new(p: &nn::Path, width: i64, depth: usize, cfg: &VitAdapterConfig) -> VitAdapter {
        let mut next = 0;
        for &(a, b) in &cfg.interactions {
            assert!(
                a == next && b >= a,
                "ViT-Adapter interactions must cover the blocks in order: {:?}",
                cfg.interactions
            );
            next = b + 1;
        }
        assert_eq!(next, depth, "ViT-Adapter interactions {:?} must cover all {depth} blocks", cfg.interactions);
        let levels = [PyramidLevel::F1, PyramidLevel::F2, PyramidLevel::F3];
        let value_width = (width as f64 * cfg.deform_ratio) as i64;
        let interactions = cfg
            .interactions
            .iter()
            .enumerate()
            .map(|(i, &(a, b))| {
                let q = p / "interactions" / i;
                Interaction {
                    first_block: a,
                    last_block: b,
                    injector: Injector::new(&(&q / "injector"), width, value_width, cfg.heads, 3, cfg.points),
                    extractor: Extractor::new(&(&q / "extractor"), width, cfg),
                }
            })
            .collect();
        VitAdapter {
            cnn: SpatialPriorCnn::new(&(p / "cnn"), cfg.cnn_channels, width, &levels, false),
            level_embed: ParamRole::top(ParamKind::Table).on(p).var(
                "level_embed",
                &[3, width],
                Init::Randn { mean: 0.0, stdev: 1.0 },
            ),
            interactions,
            extra_extractors: (0..cfg.extra_extractors)
                .map(|i| Extractor::new(&(p / "extra_extractors" / i), width, cfg))
                .collect(),
        }
    }

    /// Runs the ViT's blocks with the interactions; `tokens` (B, 1+N, D) after
    /// the positional embedding. `pre_blocks` is the ViT's stage between the
    /// embedding and the first block (CLIP's `ln_pre`), applied after the first
    /// injection as CoIn does; `block(i, x)` runs block i.
    pub fn forward_blocks(
        &self,
        images: &Tensor,
        tokens: Tensor,
        grid: (i64, i64),
        train: bool,
        pre_blocks: &dyn Fn(Tensor) -> Tensor,
        block: &dyn Fn(usize, &Tensor) -> Tensor,
    ) -> Tensor {
        let (maps, _) = self.cnn.forward_t(images, train);
        let (mut c, c_shapes) = flatten_levels(&maps, &self.level_embed);
        let dev = tokens.device();
        let patch_ref = grid_centres(grid.0, grid.1, dev);
        let c_ref = Tensor::cat(&c_shapes.iter().map(|&(h, w)| grid_centres(h, w, dev)).collect::<Vec<_>>(), 1);
        let n = grid.0 * grid.1;
        let mut x = tokens;
        for (i, inter) in self.interactions.iter().enumerate() {
            let patches = inter.injector.forward(&x.narrow(1, 1, n), &patch_ref, &c, &c_shapes);
            x = Tensor::cat(&[x.narrow(1, 0, 1), patches], 1);
            if i == 0 {
                x = pre_blocks(x);
            }
            for b in inter.first_block..=inter.last_block {
                x = block(b, &x);
            }
            let patches = x.narrow(1, 1, n);
            c = inter.extractor.forward(&c, &c_ref, &patches, grid, &c_shapes);
            if i + 1 == self.interactions.len() {
                for e in &self.extra_extractors {
                    c = e.forward(&c, &c_ref, &patches, grid, &c_shapes);
                }
            }
        }
        x
    }
}
