//! The plain Vision Transformer in the two checkpoint layouts (timm/MAE and
//! OpenAI CLIP). Parameter paths are exactly the checkpoints' keys (CLIP's
//! without the `visual.` prefix), so loading is a rename-free copy.
//!
//! The forward is split into stages (`embed`, `pre_blocks`, blocks, `feature`)
//! so that CoIn, the adapters and ViT-Adapter can act between them without
//! changing the ViT itself.

use tch::nn::{self, Init, Module};
use tch::Tensor;

use crate::config::{Flavour, ViTConfig};
use crate::layers::{layer_norm, linear, quick_gelu, resample_grid, Bottleneck, VIT_INIT};
use crate::roles::{ParamKind, ParamRole};

/// What a block's MLP branch is combined with (the adapter baselines).
#[derive(Clone, Copy)]
pub enum MlpAdapter<'a> {
    None,
    /// AdaptFormer: `x + mlp(ln2 x) + s · adapter(x)`.
    Parallel(&'a Bottleneck, f64),
    /// Houlsby / RoboAdapter: `x + (h + adapter(h))`, `h = mlp(ln2 x)`.
    Serial(&'a Bottleneck),
}

#[derive(Debug)]
pub struct Block {
    ln1: nn::LayerNorm,
    qkv: nn::Linear,
    proj: nn::Linear,
    ln2: nn::LayerNorm,
    fc1: nn::Linear,
    fc2: nn::Linear,
    heads: i64,
    quick_gelu: bool,
}

impl Block {
    fn new(p: nn::Path, cfg: &ViTConfig) -> Block {
        let d = cfg.width;
        let eps = cfg.norm_eps;
        match cfg.flavour {
            Flavour::Timm => Block {
                ln1: layer_norm(&p / "norm1", d, eps),
                qkv: linear(&p / "attn" / "qkv", d, 3 * d),
                proj: linear(&p / "attn" / "proj", d, d),
                ln2: layer_norm(&p / "norm2", d, eps),
                fc1: linear(&p / "mlp" / "fc1", d, cfg.mlp_hidden),
                fc2: linear(&p / "mlp" / "fc2", cfg.mlp_hidden, d),
                heads: cfg.heads,
                quick_gelu: cfg.quick_gelu(),
            },
            Flavour::Clip => {
                // nn.MultiheadAttention keeps the fused projection as two bare tensors.
                let attn = &p / "attn";
                let qkv = nn::Linear {
                    ws: attn.var("in_proj_weight", &[3 * d, d], VIT_INIT),
                    bs: Some(attn.var("in_proj_bias", &[3 * d], Init::Const(0.0))),
                };
                Block {
                    ln1: layer_norm(&p / "ln_1", d, eps),
                    qkv,
                    proj: linear(&attn / "out_proj", d, d),
                    ln2: layer_norm(&p / "ln_2", d, eps),
                    fc1: linear(&p / "mlp" / "c_fc", d, cfg.mlp_hidden),
                    fc2: linear(&p / "mlp" / "c_proj", cfg.mlp_hidden, d),
                    heads: cfg.heads,
                    quick_gelu: cfg.quick_gelu(),
                }
            }
        }
    }

    /// The heads' outputs before the output projection, (B, 1+N, D).
    /// Multi-head self-attention of `x` (B, N, D), for its first `queries` tokens as the
    /// queries (every token is a key and a value): the heads' outputs, (B, queries, D).
    fn attend(&self, x: &Tensor, queries: i64) -> Tensor {
        let (b, n, d) = x.size3().unwrap();
        let qkv = self.qkv.forward(x).reshape([b, n, 3, self.heads, d / self.heads]).permute([2, 0, 3, 1, 4]);
        // unbind, as timm does: its backward stacks the three gradients into one
        // tensor, where three selects would each fill a zeroed qkv-sized tensor and add.
        let [q, k, v]: [Tensor; 3] = qkv.unbind(0).try_into().unwrap();
        let q = if queries < n { q.narrow(2, 0, queries) } else { q };
        let y = Tensor::scaled_dot_product_attention(&q, &k, &v, None::<Tensor>, 0.0, false, None, false);
        y.transpose(1, 2).reshape([b, queries, d])
    }

    /// The attention probabilities this block computes on its input `x`
    /// (B, 1+N, D): softmax(q·kᵀ/√d_head) per head, (B, heads, 1+N, 1+N).
    /// `forward` gets the same numbers from the fused kernel without forming them.
    pub fn attention_probs(&self, x: &Tensor) -> Tensor {
        let (b, n, d) = x.size3().unwrap();
        let dh = d / self.heads;
        let qkv = self.qkv.forward(&self.ln1.forward(x)).reshape([b, n, 3, self.heads, dh]).permute([2, 0, 3, 1, 4]);
        let (q, k) = (qkv.get(0), qkv.get(1));
        (q.matmul(&k.transpose(-2, -1)) / (dh as f64).sqrt()).softmax(-1, q.kind())
    }

    fn mlp(&self, x: &Tensor) -> Tensor {
        let h = self.fc1.forward(x);
        let h = if self.quick_gelu { quick_gelu(&h) } else { h.gelu("none") };
        self.fc2.forward(&h)
    }

    pub fn forward(&self, x: &Tensor, adapter: MlpAdapter) -> Tensor {
        let n = x.size()[1];
        self.finish(x, &self.attend(&self.ln1.forward(x), n), adapter)
    }

    /// The [CLS] token's row of [`Block::forward`], (B, 1, D): every token is a key and
    /// a value, but the attention's query, the output projection, the MLP and the adapter
    /// run for the [CLS] token alone. The encoders' feature reads nothing else of the last
    /// block, so this skips about 6% of a ViT-Ti's work in both passes. Its numbers
    /// round differently from the whole block's (kernels over fewer rows), so only the
    /// finetuning step uses it; inference keeps the whole block, bit for bit.
    pub fn forward_cls(&self, x: &Tensor, adapter: MlpAdapter) -> Tensor {
        let heads = self.attend(&self.ln1.forward(x), 1);
        self.finish(&x.narrow(1, 0, 1), &heads, adapter)
    }

    /// The residual branches on `x`'s tokens, given the heads' outputs for them.
    fn finish(&self, x: &Tensor, heads: &Tensor, adapter: MlpAdapter) -> Tensor {
        let x = x + self.proj.forward(heads);
        let h = self.mlp(&self.ln2.forward(&x));
        match adapter {
            MlpAdapter::None => x + h,
            MlpAdapter::Parallel(a, scale) => {
                let side = a.forward(&x) * scale;
                x + h + side
            }
            MlpAdapter::Serial(a) => {
                let h = &h + a.forward(&h);
                x + h
            }
        }
    }
}

#[derive(Debug)]
pub struct VisionTransformer {
    pub cfg: ViTConfig,
    patch_embed: nn::Conv2D,
    cls_token: Tensor,
    pos_embed: Tensor,
    ln_pre: Option<nn::LayerNorm>,
    pub blocks: Vec<Block>,
    norm: nn::LayerNorm,
    /// CLIP's `proj` (width × embedding), when the config asks for the projected feature.
    proj: Option<Tensor>,
}

impl VisionTransformer {
    /// Builds the tree under `p` (no `visual.` level for CLIP).
    pub fn new(p: &nn::Path, cfg: &ViTConfig) -> VisionTransformer {
        let d = cfg.width;
        let tokens = cfg.grid() * cfg.grid() + 1;
        let ps = cfg.patch_size;
        let conv_cfg = |bias| nn::ConvConfig { stride: ps, bias, ws_init: VIT_INIT, ..Default::default() };
        // The optimiser's roles, recorded on the paths the parameters are built under.
        let embeddings = ParamRole::embeddings(ParamKind::Weight).on(p);
        let token = ParamRole::embeddings(ParamKind::Table).on(p);
        let positional = ParamRole::embeddings(ParamKind::Positional).on(p);
        let block = |path: nn::Path, i: usize| Block::new(ParamRole::block(i).on(&path), cfg);
        match cfg.flavour {
            Flavour::Timm => VisionTransformer {
                cfg: cfg.clone(),
                patch_embed: nn::conv2d(&embeddings / "patch_embed" / "proj", 3, d, ps, conv_cfg(true)),
                cls_token: token.var("cls_token", &[1, 1, d], Init::Randn { mean: 0.0, stdev: 1e-6 }),
                pos_embed: positional.var("pos_embed", &[1, tokens, d], VIT_INIT),
                ln_pre: None,
                blocks: (0..cfg.depth).map(|i| block(p / "blocks" / i, i)).collect(),
                norm: layer_norm(p / "norm", d, cfg.norm_eps),
                proj: None,
            },
            Flavour::Clip => {
                let scale = (d as f64).powf(-0.5);
                VisionTransformer {
                    cfg: cfg.clone(),
                    patch_embed: nn::conv2d(&embeddings / "conv1", 3, d, ps, conv_cfg(false)),
                    cls_token: token.var("class_embedding", &[d], Init::Randn { mean: 0.0, stdev: scale }),
                    pos_embed: positional.var(
                        "positional_embedding",
                        &[tokens, d],
                        Init::Randn { mean: 0.0, stdev: scale },
                    ),
                    ln_pre: Some(layer_norm(&embeddings / "ln_pre", d, cfg.norm_eps)),
                    blocks: (0..cfg.depth).map(|i| block(p / "transformer" / "resblocks" / i, i)).collect(),
                    norm: layer_norm(p / "ln_post", d, cfg.norm_eps),
                    proj: cfg.output_proj.map(|e| p.var("proj", &[d, e], Init::Randn { mean: 0.0, stdev: scale })),
                }
            }
        }
    }

    /// Positional embedding for a (gh, gw) patch grid, (1, 1+gh·gw, D),
    /// resampled from the built grid when the image size differs.
    fn positional(&self, gh: i64, gw: i64) -> Tensor {
        let d = self.cfg.width;
        let pos = self.pos_embed.reshape([1, -1, d]);
        let g = self.cfg.grid();
        if (gh, gw) == (g, g) {
            return pos;
        }
        let cls = pos.narrow(1, 0, 1);
        let grid = resample_grid(&pos.narrow(1, 1, g * g), (g, g), (gh, gw));
        Tensor::cat(&[cls, grid], 1)
    }

    /// Patch embedding, [CLS] token and positional embedding: (B, 1+N, D) and the grid size.
    pub fn embed(&self, images: &Tensor) -> (Tensor, (i64, i64)) {
        let x = self.patch_embed.forward(images);
        let (b, d, gh, gw) = x.size4().unwrap();
        let x = x.flatten(2, 3).transpose(1, 2);
        let cls = self.cls_token.reshape([1, 1, d]).expand([b, 1, d], false);
        let x = Tensor::cat(&[cls, x], 1) + self.positional(gh, gw);
        (x, (gh, gw))
    }

    /// CLIP's `ln_pre`; nothing for timm.
    pub fn pre_blocks(&self, x: Tensor) -> Tensor {
        match &self.ln_pre {
            Some(ln) => ln.forward(&x),
            None => x,
        }
    }

    /// The [CLS] feature: timm `norm(x)[:, 0]`, CLIP `ln_post(x[:, 0])` (the same
    /// numbers, since the norm acts per token), times `proj` when it is built.
    pub fn feature(&self, x: &Tensor) -> Tensor {
        let cls = self.norm.forward(&x.select(1, 0));
        match &self.proj {
            Some(proj) => cls.matmul(proj),
            None => cls,
        }
    }

    pub fn forward(&self, images: &Tensor) -> Tensor {
        let (x, _) = self.embed(images);
        let mut x = self.pre_blocks(x);
        for blk in &self.blocks {
            x = blk.forward(&x, MlpAdapter::None);
        }
        self.feature(&x)
    }

    /// The [CLS] token after every block, (B, 1, D), from the tokens before the first:
    /// the last block runs for the [CLS] token only ([`Block::forward_cls`]).
    pub fn cls_through_blocks<'a>(&'a self, mut x: Tensor, adapter: &dyn Fn(usize) -> MlpAdapter<'a>) -> Tensor {
        let last = self.blocks.len() - 1;
        for (i, blk) in self.blocks[..last].iter().enumerate() {
            x = blk.forward(&x, adapter(i));
        }
        self.blocks[last].forward_cls(&x, adapter(last))
    }
}
