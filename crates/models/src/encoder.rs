//! The [`Encoder`] trait the trainer uses, and its two implementations: a ViT
//! with an optional add-on (CoIn, adapters, ViT-Adapter) and ResNet-50.

use anyhow::Result;
use tch::nn;
use tch::Tensor;

use crate::adapters::BlockAdapters;
use crate::coin::Coin;
use crate::config::{
    is_added_param, AddonConfig, EncoderConfig, ModelId, Normalization, ViTConfig, ADAPTERS_ROOT, COIN_ROOT,
    VIT_ADAPTER_ROOT,
};
use crate::resnet::ResNet50;
use crate::vit::{MlpAdapter, VisionTransformer};
use crate::vit_adapter::VitAdapter;

/// An image encoder: already-normalised N×3×H×W float images → N×feature_dim.
pub trait Encoder: Send {
    fn forward_t(&self, images: &Tensor, train: bool) -> Tensor;
    fn feature_dim(&self) -> i64;
    /// The normalisation the encoder's inputs must have (applied to [0, 1] pixels).
    fn normalization(&self) -> Normalization;
    /// Number of transformer blocks (0 for ResNet: no layer-wise decay). Each
    /// parameter's layer is in its role ([`crate::roles::roles_of`]).
    fn depth(&self) -> usize;
    /// Whether a VarStore variable belongs to a module added to the pretrained
    /// backbone (trained under `peft`).
    fn is_added(&self, param_name: &str) -> bool;
    /// The tokens and attention of every block in evaluation mode, for the
    /// analyses of `coinbench analyze`; `None` for encoders without blocks (ResNet).
    fn trace(&self, _images: &Tensor) -> Option<BlockTrace> {
        None
    }
}

/// What a ViT computes on the way to its feature, block by block.
pub struct BlockTrace {
    /// The patch grid (gh, gw); token 0 is [CLS], tokens 1.. the patches in row-major order.
    pub grid: (i64, i64),
    /// Tokens entering the first block, after the embedding and whatever the add-on
    /// injects there (CoIn, ViT-Adapter's first Injector) and CLIP's `ln_pre`: (B, 1+N, D).
    pub embedded: Tensor,
    /// Each block's output tokens, (B, 1+N, D).
    pub blocks: Vec<Tensor>,
    /// Each block's attention probabilities, (B, heads, 1+N, 1+N).
    pub attentions: Vec<Tensor>,
}

impl BlockTrace {
    /// Layers in order: 0 the embedded tokens, i the output of block i.
    pub fn layers(&self) -> impl Iterator<Item = &Tensor> {
        std::iter::once(&self.embedded).chain(self.blocks.iter())
    }

    /// A layer's patch tokens as a feature map, (B, D, gh, gw).
    pub fn patch_grid(tokens: &Tensor, grid: (i64, i64)) -> Tensor {
        let (b, _, d) = tokens.size3().unwrap();
        tokens.narrow(1, 1, grid.0 * grid.1).transpose(1, 2).reshape([b, d, grid.0, grid.1])
    }
}

fn prefix_of(p: &nn::Path) -> String {
    let parts: Vec<&str> = p.components().collect();
    if parts.is_empty() {
        String::new()
    } else {
        format!("{}.", parts.join("."))
    }
}

// One per encoder, built once: boxing the larger add-ons would only add a deref.
#[allow(clippy::large_enum_variant)]
enum VitAddon {
    None,
    Coin(Coin),
    Adapters(BlockAdapters),
    VitAdapter(VitAdapter),
}

pub struct VitEncoder {
    prefix: String,
    vit: VisionTransformer,
    addon: VitAddon,
    /// CoIn's PEFT variant carries bottleneck MLPs next to CoIn.
    peft_adapters: Option<BlockAdapters>,
}

impl VitEncoder {
    pub fn new(p: &nn::Path, vit_cfg: &ViTConfig, addon: &AddonConfig) -> VitEncoder {
        let vit = VisionTransformer::new(p, vit_cfg);
        let (d, depth) = (vit_cfg.width, vit_cfg.depth);
        let mut peft_adapters = None;
        let addon = match addon {
            AddonConfig::None => VitAddon::None,
            AddonConfig::Coin(c) => {
                if let Some(b) = c.peft_bottleneck {
                    let cfg = crate::config::AdapterConfig {
                        placement: crate::config::AdapterPlacement::ParallelMlp,
                        bottleneck: b,
                        scale: 0.1,
                        blocks: (0..c.peft_blocks.min(depth)).collect(),
                    };
                    peft_adapters = Some(BlockAdapters::new(&(p / ADAPTERS_ROOT), d, depth, &cfg));
                }
                VitAddon::Coin(Coin::new(&(p / COIN_ROOT), d, c))
            }
            AddonConfig::Adapters(a) => VitAddon::Adapters(BlockAdapters::new(&(p / ADAPTERS_ROOT), d, depth, a)),
            AddonConfig::VitAdapter(a) => VitAddon::VitAdapter(VitAdapter::new(&(p / VIT_ADAPTER_ROOT), d, depth, a)),
        };
        VitEncoder { prefix: prefix_of(p), vit, addon, peft_adapters }
    }

    fn block_adapter(&self, i: usize) -> MlpAdapter<'_> {
        match (&self.addon, &self.peft_adapters) {
            (VitAddon::Adapters(a), _) => a.for_block(i),
            (_, Some(a)) => a.for_block(i),
            _ => MlpAdapter::None,
        }
    }

    fn relative<'a>(&self, name: &'a str) -> Option<&'a str> {
        name.strip_prefix(self.prefix.as_str())
    }

    /// Tokens after the last block and the patch grid; `observe(i, input, output)`
    /// sees every block as it runs (the hook [`Encoder::trace`] records through).
    fn run_blocks(
        &self,
        images: &Tensor,
        train: bool,
        observe: &dyn Fn(usize, &Tensor, &Tensor),
    ) -> (Tensor, (i64, i64)) {
        let (tokens, grid) = self.vit.embed(images);
        let x = match &self.addon {
            VitAddon::VitAdapter(va) => {
                va.forward_blocks(images, tokens, grid, train, &|x| self.vit.pre_blocks(x), &|i, x| {
                    let y = self.vit.blocks[i].forward(x, MlpAdapter::None);
                    observe(i, x, &y);
                    y
                })
            }
            _ => self.blocks_from(self.blocks_input(images, tokens, grid, train), observe),
        };
        (x, grid)
    }

    /// Every block, whole, from the first block's input.
    fn blocks_from(&self, mut x: Tensor, observe: &dyn Fn(usize, &Tensor, &Tensor)) -> Tensor {
        for (i, blk) in self.vit.blocks.iter().enumerate() {
            let y = blk.forward(&x, self.block_adapter(i));
            observe(i, &x, &y);
            x = y;
        }
        x
    }

    /// The tokens the first block takes: CoIn's injection, then CLIP's `ln_pre`.
    fn blocks_input(&self, images: &Tensor, tokens: Tensor, grid: (i64, i64), train: bool) -> Tensor {
        let tokens = match &self.addon {
            VitAddon::Coin(coin) => coin.inject(images, &tokens, grid, train),
            _ => tokens,
        };
        self.vit.pre_blocks(tokens)
    }
}

impl Encoder for VitEncoder {
    fn forward_t(&self, images: &Tensor, train: bool) -> Tensor {
        // When a backward will run through the blocks (autograd records them: the
        // finetuning step), the last block runs for the [CLS] token alone, about 5% of a
        // ViT's work in each pass. Otherwise (frozen features, evaluation, and adapters
        // on a frozen backbone) the whole block runs: the saving is small beside
        // rendering, and the features stay bit for bit those the committed scores were
        // made with (a GEMM over a few rows, as at evaluation's small batches, rounds
        // differently from one over every token). ViT-Adapter's extractors read every
        // token of the last block, so it always runs it whole.
        let x = match &self.addon {
            VitAddon::VitAdapter(_) => self.run_blocks(images, train, &|_, _, _| {}).0,
            _ => {
                let (tokens, grid) = self.vit.embed(images);
                let x = self.blocks_input(images, tokens, grid, train);
                if x.requires_grad() {
                    self.vit.cls_through_blocks(x, &|i| self.block_adapter(i))
                } else {
                    self.blocks_from(x, &|_, _, _| {})
                }
            }
        };
        self.vit.feature(&x)
    }
    fn trace(&self, images: &Tensor) -> Option<BlockTrace> {
        let seen = std::cell::RefCell::new(Vec::with_capacity(self.vit.blocks.len()));
        let (_, grid) = self.run_blocks(images, false, &|i, x, y| {
            seen.borrow_mut().push((self.vit.blocks[i].attention_probs(x), x.shallow_clone(), y.shallow_clone()));
        });
        let seen = seen.into_inner();
        let embedded = seen.first().map(|s| s.1.shallow_clone())?;
        let (attentions, blocks) = seen.into_iter().map(|(a, _, y)| (a, y)).unzip();
        Some(BlockTrace { grid, embedded, blocks, attentions })
    }
    fn feature_dim(&self) -> i64 {
        self.vit.cfg.feature_dim()
    }
    fn normalization(&self) -> Normalization {
        self.vit.cfg.normalization()
    }
    fn depth(&self) -> usize {
        self.vit.cfg.depth
    }
    fn is_added(&self, param_name: &str) -> bool {
        self.relative(param_name).is_some_and(is_added_param)
    }
}

pub struct ResNetEncoder {
    prefix: String,
    net: ResNet50,
}

impl Encoder for ResNetEncoder {
    fn forward_t(&self, images: &Tensor, train: bool) -> Tensor {
        self.net.forward_t(images, train)
    }
    fn feature_dim(&self) -> i64 {
        ResNet50::FEATURE_DIM
    }
    /// R3M and VIP take 0–255 images and normalise them with ImageNet's
    /// statistics after dividing by 255, i.e. ImageNet normalisation of [0, 1] pixels.
    fn normalization(&self) -> Normalization {
        Normalization::IMAGENET
    }
    fn depth(&self) -> usize {
        0
    }
    fn is_added(&self, param_name: &str) -> bool {
        let _ = (&self.prefix, param_name);
        false
    }
}

/// Builds the encoder named by `id` under `path` (random initialisation;
/// `weights::load_weights` then fills the backbone).
pub fn build_encoder(id: &ModelId, path: nn::Path) -> Result<Box<dyn Encoder>> {
    build_encoder_with(&id.config(), path)
}

/// Builds an encoder from an explicit configuration (tests, experiments).
pub fn build_encoder_with(cfg: &EncoderConfig, path: nn::Path) -> Result<Box<dyn Encoder>> {
    Ok(match cfg {
        EncoderConfig::Vit { vit, addon } => {
            anyhow::ensure!(
                vit.width % vit.heads == 0,
                "ViT width {} is not divisible by {} heads",
                vit.width,
                vit.heads
            );
            Box::new(VitEncoder::new(&path, vit, addon))
        }
        EncoderConfig::ResNet50 => Box::new(ResNetEncoder { prefix: prefix_of(&path), net: ResNet50::new(&path) }),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{addon_config, Addon, Flavour};
    use tch::{Device, Kind};

    /// The feature a backward runs through, with the last block run for the [CLS] token
    /// alone, equals the feature read off the whole last block to rounding, with every
    /// add-on that takes that path and both checkpoint layouts (CLIP's with its output
    /// projection); so do its gradients. Without autograd the whole block runs.
    #[test]
    fn the_cls_only_last_block_gives_the_full_blocks_feature() {
        tch::manual_seed(3);
        let images = Tensor::randn([3, 3, 96, 96], (Kind::Float, Device::Cpu));
        let addons = [Addon::None, Addon::Coin, Addon::CoinPeft, Addon::AdaptFormer(8), Addon::RoboAdapter(8)];
        for flavour in [Flavour::Timm, Flavour::Clip] {
            let mut vit = ViTConfig::custom(flavour, 64, 3, 2, 16);
            if flavour == Flavour::Clip {
                vit.output_proj = Some(32);
            }
            for addon in addons {
                let vs = nn::VarStore::new(Device::Cpu);
                let encoder = VitEncoder::new(&vs.root(), &vit, &addon_config(addon, &vit));
                // Adapters start at zero output; give them weight so that they count.
                crate::no_grad(|| {
                    for mut v in vs.variables().into_values() {
                        _ = v.f_add_(&(v.randn_like() * 0.02)).unwrap();
                    }
                });
                let grads = |feature: &Tensor| {
                    let params: Vec<Tensor> = vs.trainable_variables();
                    let loss = (feature * feature.ones_like().cumsum(1, Kind::Float)).sum(Kind::Float);
                    Tensor::run_backward(&[loss], &params, false, false)
                };
                let pruned = encoder.forward_t(&images, true);
                // The CLS-only path called directly: `forward_t` under autograd must be it,
                // bit for bit (the same operations). The two paths round differently (on the
                // CPUs checked, in every case here), so a dispatch that ran the whole last
                // block fails this, and the comparison with the full blocks below compares
                // the path `forward_t` takes.
                let direct = {
                    let (tokens, grid) = encoder.vit.embed(&images);
                    let x = encoder.blocks_input(&images, tokens, grid, true);
                    encoder.vit.feature(&encoder.vit.cls_through_blocks(x, &|i| encoder.block_adapter(i)))
                };
                let full = encoder.vit.feature(&encoder.run_blocks(&images, true, &|_, _, _| {}).0);
                assert!(
                    pruned.equal(&direct),
                    "{flavour:?} {addon:?}: forward_t under autograd is not the CLS-only path"
                );
                assert_eq!(pruned.size(), full.size(), "{flavour:?} {addon:?}");
                let close = |a: &Tensor, b: &Tensor| {
                    let scale = f64::try_from(b.abs().max()).unwrap().max(1e-12);
                    f64::try_from((a - b).abs().max()).unwrap() / scale
                };
                let err = close(&pruned, &full);
                assert!(err < 1e-5, "{flavour:?} {addon:?}: features differ by {err:e} of their largest");
                for (i, (p, f)) in grads(&pruned).iter().zip(grads(&full).iter()).enumerate() {
                    let err = close(p, f);
                    assert!(err < 1e-4, "{flavour:?} {addon:?}: gradient {i} differs by {err:e} of its largest");
                }
                let inference = crate::no_grad(|| encoder.forward_t(&images, false));
                let full = crate::no_grad(|| encoder.vit.feature(&encoder.run_blocks(&images, false, &|_, _, _| {}).0));
                assert!(inference.equal(&full), "{flavour:?} {addon:?}: inference is not the full blocks' feature");
            }
        }
    }
}
