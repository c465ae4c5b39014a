//! The Convolution Injector (CoIn): a spatial-prior CNN and one Injector whose
//! multi-scale deformable attention lets every patch token read the CNN's
//! feature pyramid, added to a ViT without changing it (ARCHITECTURE.md, CoIn).
//!
//! ```text
//! images ─▶ CNN ─▶ F1 (1/8), F2 (1/16), F3 (1/32) ─▶ 1×1 conv to D + level embedding ─▶ flatten, concat
//! Z0 (patch tokens after pos-embed) ← Z0 + γ · MSDeformAttn(LN(Z0), ref, LN(F1‖F2‖F3))
//! ```
//! γ is a per-channel vector initialised to 0, so an untrained CoIn leaves the
//! ViT's output exactly as it was. ViT-Adapter (`vit_adapter.rs`) reuses the
//! CNN, the deformable attention and the Injector.

use tch::nn::{self, Init, Module};
use tch::{Kind, Tensor};

use crate::config::{CoinConfig, PyramidLevel};
use crate::layers::{conv, layer_norm, linear_init, xavier_uniform, ConvBnRelu};
use crate::roles::{ParamKind, ParamRole};

/// Spatial-prior CNN (ViT-Adapter's): ResNet-style stem to 1/4, then three
/// stride-2 3×3 convolutions to F1 (2c ch), F2 (4c) and F3 (4c), each
/// projected to the ViT width by a 1×1 convolution.
#[derive(Debug)]
pub struct SpatialPriorCnn {
    stem: [ConvBnRelu; 3],
    f1: ConvBnRelu,
    /// F2 and F3 are built only when a used level needs them.
    f2: Option<ConvBnRelu>,
    f3: Option<ConvBnRelu>,
    /// 1×1 projections of the levels that are used (F1, F2, F3 order).
    projections: Vec<(PyramidLevel, nn::Conv2D)>,
    /// ViT-Adapter also projects the 1/4 stem map (its `c1`).
    stem_projection: Option<nn::Conv2D>,
}

/// A feature map projected to the ViT width, (B, D, h, w).
pub struct LevelMap {
    pub level: PyramidLevel,
    pub map: Tensor,
}

impl SpatialPriorCnn {
    pub fn new(p: &nn::Path, c: i64, width: i64, levels: &[PyramidLevel], with_stem_projection: bool) -> Self {
        let stem = p / "stem";
        // nn.Sequential numbering: conv 0, BN 1, ReLU 2, conv 3, BN 4, …, max-pool 9.
        let stem = [
            ConvBnRelu::new(stem.clone(), "0", "1", 3, c, 2),
            ConvBnRelu::new(stem.clone(), "3", "4", c, c, 1),
            ConvBnRelu::new(stem, "6", "7", c, c, 1),
        ];
        let proj_in = |l: PyramidLevel| match l {
            PyramidLevel::F1 => 2 * c,
            PyramidLevel::F2 | PyramidLevel::F3 => 4 * c,
        };
        let name = |l: PyramidLevel| match l {
            PyramidLevel::F1 => "proj_f1",
            PyramidLevel::F2 => "proj_f2",
            PyramidLevel::F3 => "proj_f3",
        };
        let deepest = levels.iter().map(|l| l.stride()).max().unwrap_or(8);
        SpatialPriorCnn {
            stem,
            f1: ConvBnRelu::new(p / "f1", "0", "1", c, 2 * c, 2),
            f2: (deepest >= 16).then(|| ConvBnRelu::new(p / "f2", "0", "1", 2 * c, 4 * c, 2)),
            f3: (deepest >= 32).then(|| ConvBnRelu::new(p / "f3", "0", "1", 4 * c, 4 * c, 2)),
            projections: levels.iter().map(|&l| (l, conv(p / name(l), proj_in(l), width, 1, 1, 0, true))).collect(),
            stem_projection: with_stem_projection.then(|| conv(p / "proj_stem", c, width, 1, 1, 0, true)),
        }
    }

    /// The projected maps of the configured levels, and the projected stem map if built.
    pub fn forward_t(&self, images: &Tensor, train: bool) -> (Vec<LevelMap>, Option<Tensor>) {
        let mut s = images.shallow_clone();
        for unit in &self.stem {
            s = unit.forward_t(&s, train);
        }
        let s = s.max_pool2d([3, 3], [2, 2], [1, 1], [1, 1], false);
        let f1 = self.f1.forward_t(&s, train);
        let f2 = self.f2.as_ref().map(|u| u.forward_t(&f1, train));
        let f3 = self.f3.as_ref().map(|u| u.forward_t(f2.as_ref().unwrap(), train));
        let maps = self
            .projections
            .iter()
            .map(|(level, proj)| {
                let src = match level {
                    PyramidLevel::F1 => &f1,
                    PyramidLevel::F2 => f2.as_ref().unwrap(),
                    PyramidLevel::F3 => f3.as_ref().unwrap(),
                };
                LevelMap { level: *level, map: proj.forward(src) }
            })
            .collect();
        (maps, self.stem_projection.as_ref().map(|p| p.forward(&s)))
    }
}

/// Multi-scale deformable attention (Deformable DETR), in pure tensor ops.
///
/// Each query has `heads × levels × points` sampling locations: its reference
/// point plus a learned offset in pixels of that level (divided by the level's
/// (W, H)). Values are read by bilinear `grid_sample` (zero padding,
/// `align_corners=false`) and mixed with weights softmaxed jointly over
/// levels × points.
#[derive(Debug)]
pub struct MsDeformAttn {
    sampling_offsets: nn::Linear,
    attention_weights: nn::Linear,
    value_proj: nn::Linear,
    output_proj: nn::Linear,
    pub heads: i64,
    pub levels: i64,
    pub points: i64,
}

impl MsDeformAttn {
    pub fn new(p: &nn::Path, width: i64, value_width: i64, heads: i64, levels: i64, points: i64) -> Self {
        assert!(value_width % heads == 0, "value width {value_width} must divide into {heads} heads");
        let n = heads * levels * points;
        let sampling_offsets = linear_init(p / "sampling_offsets", width, n * 2, Init::Const(0.0), Init::Const(0.0));
        // Head h starts looking along angle 2πh/M, its largest component 1, point k at distance k+1.
        crate::no_grad(|| {
            let mut bias = Vec::with_capacity((n * 2) as usize);
            for h in 0..heads {
                let theta = h as f64 * 2.0 * std::f64::consts::PI / heads as f64;
                let (x, y) = (theta.cos(), theta.sin());
                let m = x.abs().max(y.abs());
                for _l in 0..levels {
                    for k in 0..points {
                        bias.push((x / m * (k + 1) as f64) as f32);
                        bias.push((y / m * (k + 1) as f64) as f32);
                    }
                }
            }
            let init = Tensor::from_slice(&bias).to_device(p.device());
            sampling_offsets.bs.as_ref().unwrap().shallow_clone().copy_(&init);
        });
        MsDeformAttn {
            sampling_offsets,
            attention_weights: linear_init(p / "attention_weights", width, n, Init::Const(0.0), Init::Const(0.0)),
            value_proj: linear_init(
                p / "value_proj",
                width,
                value_width,
                xavier_uniform(width, value_width),
                Init::Const(0.0),
            ),
            output_proj: linear_init(
                p / "output_proj",
                value_width,
                width,
                xavier_uniform(value_width, width),
                Init::Const(0.0),
            ),
            heads,
            levels,
            points,
        }
    }

    /// `query` (B, Lq, D); `reference` (1 or B, Lq, 2) normalised (x, y) in [0, 1],
    /// shared by all levels; `input` (B, Σ h·w, D) the flattened levels in
    /// `shapes` order. Returns (B, Lq, D).
    pub fn forward(&self, query: &Tensor, reference: &Tensor, input: &Tensor, shapes: &[(i64, i64)]) -> Tensor {
        let (b, lq, _) = query.size3().unwrap();
        let s = input.size()[1];
        let (m, l, k) = (self.heads, self.levels, self.points);
        assert_eq!(shapes.len() as i64, l, "deformable attention built for {l} levels, given {}", shapes.len());
        assert_eq!(shapes.iter().map(|(h, w)| h * w).sum::<i64>(), s, "level shapes do not match the input length");
        let value = self.value_proj.forward(input);
        let dv = value.size()[2];
        let dh = dv / m;
        let value = value.reshape([b, s, m, dh]);

        let offsets = self.sampling_offsets.forward(query).reshape([b, lq, m, l, k, 2]);
        let wh: Vec<f32> = shapes.iter().flat_map(|&(h, w)| [w as f32, h as f32]).collect();
        let normalizer = Tensor::from_slice(&wh).to_device(query.device()).reshape([1, 1, 1, l, 1, 2]);
        let reference = reference.reshape([-1, lq, 1, 1, 1, 2]);
        let locations = reference + offsets / normalizer;
        let weights = self.attention_weights.forward(query).reshape([b, lq, m, l * k]).softmax(-1, Kind::Float);

        let out = sample_and_mix(&value, shapes, &locations, &weights);
        self.output_proj.forward(&out)
    }
}

/// The attention core: `value` (B, S, M, Dh), `locations` (B, Lq, M, L, P, 2)
/// in [0, 1], `weights` (B, Lq, M, L·P) → (B, Lq, M·Dh).
pub fn sample_and_mix(value: &Tensor, shapes: &[(i64, i64)], locations: &Tensor, weights: &Tensor) -> Tensor {
    let (b, _, m, dh) = value.size4().unwrap();
    let sz = locations.size();
    let (lq, l, k) = (sz[1], sz[3], sz[4]);
    let grids = locations * 2.0 - 1.0;
    let mut start = 0;
    let mut sampled = Vec::with_capacity(shapes.len());
    for (i, &(h, w)) in shapes.iter().enumerate() {
        let v = value.narrow(1, start, h * w).permute([0, 2, 3, 1]).reshape([b * m, dh, h, w]);
        start += h * w;
        let g = grids.select(3, i as i64).permute([0, 2, 1, 3, 4]).reshape([b * m, lq, k, 2]);
        // mode 0 = bilinear, padding 0 = zeros.
        sampled.push(v.grid_sampler_2d(&g, 0, 0, false)); // (B·M, Dh, Lq, P)
    }
    let sampled = Tensor::stack(&sampled, -2).reshape([b * m, dh, lq, l * k]);
    let w = weights.permute([0, 2, 1, 3]).reshape([b * m, 1, lq, l * k]);
    (sampled * w).sum_dim_intlist(-1, false, Kind::Float).reshape([b, m * dh, lq]).transpose(1, 2)
}

/// Normalised centres of an (h, w) grid, (1, h·w, 2) as (x, y): `((j+0.5)/w, (i+0.5)/h)`.
pub fn grid_centres(h: i64, w: i64, device: tch::Device) -> Tensor {
    let mut v = Vec::with_capacity((h * w * 2) as usize);
    for i in 0..h {
        for j in 0..w {
            v.push(((j as f64 + 0.5) / w as f64) as f32);
            v.push(((i as f64 + 0.5) / h as f64) as f32);
        }
    }
    Tensor::from_slice(&v).to_device(device).reshape([1, h * w, 2])
}

/// `query + γ · MSDeformAttn(LN(query), ref, LN(feat))`, γ per channel from 0.
#[derive(Debug)]
pub struct Injector {
    query_norm: nn::LayerNorm,
    feat_norm: nn::LayerNorm,
    pub attn: MsDeformAttn,
    pub gamma: Tensor,
}

impl Injector {
    pub fn new(p: &nn::Path, width: i64, value_width: i64, heads: i64, levels: i64, points: i64) -> Injector {
        Injector {
            query_norm: layer_norm(p / "query_norm", width, 1e-6),
            feat_norm: layer_norm(p / "feat_norm", width, 1e-6),
            attn: MsDeformAttn::new(&(p / "attn"), width, value_width, heads, levels, points),
            gamma: ParamRole::top(ParamKind::Table).on(p).var("gamma", &[width], Init::Const(0.0)),
        }
    }

    pub fn forward(&self, query: &Tensor, reference: &Tensor, feat: &Tensor, shapes: &[(i64, i64)]) -> Tensor {
        let attn = self.attn.forward(&self.query_norm.forward(query), reference, &self.feat_norm.forward(feat), shapes);
        query + &self.gamma * attn
    }
}

/// The CNN's levels, projected, plus level embeddings, flattened and concatenated:
/// (B, Σ h·w, D) and the level shapes.
pub fn flatten_levels(maps: &[LevelMap], level_embed: &Tensor) -> (Tensor, Vec<(i64, i64)>) {
    let mut shapes = Vec::with_capacity(maps.len());
    let flat: Vec<Tensor> = maps
        .iter()
        .enumerate()
        .map(|(i, lm)| {
            let (_, _, h, w) = lm.map.size4().unwrap();
            shapes.push((h, w));
            lm.map.flatten(2, 3).transpose(1, 2) + level_embed.get(i as i64)
        })
        .collect();
    (Tensor::cat(&flat, 1), shapes)
}

/// CoIn: the CNN, one level embedding per level, and one Injector.
#[derive(Debug)]
pub struct Coin {
    pub cnn: SpatialPriorCnn,
    pub level_embed: Tensor,
    pub injector: Injector,
}

impl Coin {
    /// `p` is CoIn's root (`coin`); `width` the ViT width.
    pub fn new(p: &nn::Path, width: i64, cfg: &CoinConfig) -> Coin {
        let levels = cfg.levels.len() as i64;
        Coin {
            cnn: SpatialPriorCnn::new(&(p / "cnn"), cfg.cnn_channels, width, &cfg.levels, false),
            level_embed: ParamRole::top(ParamKind::Table).on(p).var(
                "level_embed",
                &[levels, width],
                Init::Randn { mean: 0.0, stdev: 1.0 },
            ),
            injector: Injector::new(
                &(p / "injector"),
                width,
                cfg.value_width.unwrap_or(width),
                cfg.heads,
                levels,
                cfg.points,
            ),
        }
    }

    /// Injects the pyramid into the patch tokens of `tokens` (B, 1+N, D), the
    /// [CLS] token untouched; `grid` is the ViT's (gh, gw) patch grid.
    pub fn inject(&self, images: &Tensor, tokens: &Tensor, grid: (i64, i64), train: bool) -> Tensor {
        let (maps, _) = self.cnn.forward_t(images, train);
        let (feat, shapes) = flatten_levels(&maps, &self.level_embed);
        let n = grid.0 * grid.1;
        let cls = tokens.narrow(1, 0, 1);
        let patches = tokens.narrow(1, 1, n);
        let reference = grid_centres(grid.0, grid.1, tokens.device());
        let patches = self.injector.forward(&patches, &reference, &feat, &shapes);
        Tensor::cat(&[cls, patches], 1)
    }
}
