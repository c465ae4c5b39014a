//! Parameter and MAC counts, computed from the configuration without building
//! or running the model (a full ViT-L would take seconds and gigabytes).
//!
//! MACs follow ptflops' module hooks, the tool the paper used: convolutions
//! and linear layers (bias adds included), normalisation layers (2 per element
//! when affine), `nn.ReLU`/`nn.GELU` (1 per element) and pooling (1 per input
//! element). Attention matrix products, softmax, grid sampling and QuickGELU
//! are not modules there and are not counted. Parameters are the trainable
//! tensors (BatchNorm running statistics excluded). A test checks the
//! parameter side against the module tree of built models.

use serde::Serialize;

use coinbench_models::config::{
    AdapterConfig, AddonConfig, CoinConfig, EncoderConfig, Flavour, ModelId, PyramidLevel, ViTConfig, VitAdapterConfig,
};
use coinbench_models::resnet::STAGES;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct ModelCounts {
    /// All trainable parameters of the encoder.
    pub params: i64,
    /// Parameters trained when the whole encoder is finetuned (equal to `params`).
    pub trainable_params: i64,
    /// Parameters of the modules added to the pretrained backbone (trained under PEFT).
    pub added_params: i64,
    /// Multiply-accumulates of one 224×224 image.
    pub macs: i64,
}

#[derive(Debug, Default, Clone, Copy)]
struct Tally {
    params: i64,
    macs: i64,
}

impl Tally {
    fn linear(&mut self, tokens: i64, cin: i64, cout: i64) {
        self.params += cin * cout + cout;
        self.macs += tokens * (cin * cout + cout);
    }
    fn conv(&mut self, out_hw: (i64, i64), cin: i64, cout: i64, k: i64, groups: i64, bias: bool) {
        let pixels = out_hw.0 * out_hw.1;
        self.params += k * k * cin / groups * cout + if bias { cout } else { 0 };
        self.macs += pixels * k * k * cin / groups * cout + if bias { pixels * cout } else { 0 };
    }
    fn norm(&mut self, elements: i64, channels: i64) {
        self.params += 2 * channels;
        self.macs += 2 * elements;
    }
    fn elementwise(&mut self, elements: i64) {
        self.macs += elements;
    }
    fn param(&mut self, n: i64) {
        self.params += n;
    }
}

fn conv_out(size: i64, k: i64, stride: i64, pad: i64) -> i64 {
    (size + 2 * pad - k) / stride + 1
}

fn count_vit(t: &mut Tally, cfg: &ViTConfig, image: i64) {
    let d = cfg.width;
    let g = image / cfg.patch_size;
    let tokens = g * g + 1;
    let built_tokens = cfg.grid() * cfg.grid() + 1;
    t.conv((g, g), 3, d, cfg.patch_size, 1, cfg.flavour == Flavour::Timm);
    t.param(d + built_tokens * d);
    if cfg.flavour == Flavour::Clip {
        t.norm(tokens * d, d);
    }
    for _ in 0..cfg.depth {
        t.norm(tokens * d, d);
        t.linear(tokens, d, 3 * d);
        t.linear(tokens, d, d);
        t.norm(tokens * d, d);
        t.linear(tokens, d, cfg.mlp_hidden);
        if cfg.flavour == Flavour::Timm {
            t.elementwise(tokens * cfg.mlp_hidden); // nn.GELU; CLIP's QuickGELU is no ptflops module
        }
        t.linear(tokens, cfg.mlp_hidden, d);
    }
    t.norm(tokens * d, d);
    if let Some(e) = cfg.output_proj {
        // CLIP's `proj`: a bias-free matrix product on the [CLS] token.
        t.params += d * e;
        t.macs += d * e;
    }
}

/// The CNN of CoIn and ViT-Adapter; returns the (h, w) of F1, F2, F3.
fn count_cnn(t: &mut Tally, c: i64, width: i64, levels: &[PyramidLevel], image: i64) -> [(i64, i64); 3] {
    let s1 = conv_out(image, 3, 2, 1);
    let unit = |t: &mut Tally, hw: i64, cin: i64, cout: i64| {
        t.conv((hw, hw), cin, cout, 3, 1, false);
        t.norm(hw * hw * cout, cout);
        t.elementwise(hw * hw * cout);
    };
    unit(t, s1, 3, c);
    unit(t, s1, c, c);
    unit(t, s1, c, c);
    t.elementwise(s1 * s1 * c); // max-pool
    let s2 = conv_out(s1, 3, 2, 1);
    let f1 = conv_out(s2, 3, 2, 1);
    let f2 = conv_out(f1, 3, 2, 1);
    let f3 = conv_out(f2, 3, 2, 1);
    let deepest = levels.iter().map(|l| l.stride()).max().unwrap_or(8);
    unit(t, f1, c, 2 * c);
    if deepest >= 16 {
        unit(t, f2, 2 * c, 4 * c);
    }
    if deepest >= 32 {
        unit(t, f3, 4 * c, 4 * c);
    }
    for l in levels {
        let (hw, cin) = match l {
            PyramidLevel::F1 => (f1, 2 * c),
            PyramidLevel::F2 => (f2, 4 * c),
            PyramidLevel::F3 => (f3, 4 * c),
        };
        t.conv((hw, hw), cin, width, 1, 1, true);
    }
    [(f1, f1), (f2, f2), (f3, f3)]
}

/// A multi-scale deformable attention: its widths, heads, levels and points.
struct DeformAttn {
    width: i64,
    value_width: i64,
    heads: i64,
    levels: i64,
    points: i64,
}

impl DeformAttn {
    /// `queries` tokens attending to `values` tokens.
    fn count(&self, t: &mut Tally, queries: i64, values: i64) {
        let samples = self.heads * self.levels * self.points;
        t.linear(queries, self.width, samples * 2);
        t.linear(queries, self.width, samples);
        t.linear(values, self.width, self.value_width);
        t.linear(queries, self.value_width, self.width);
    }

    /// The injector: both inputs normalised, the attention, and its γ.
    fn count_injector(&self, t: &mut Tally, queries: i64, values: i64) {
        t.norm(queries * self.width, self.width);
        t.norm(values * self.width, self.width);
        self.count(t, queries, values);
        t.param(self.width); // γ
    }
}

fn count_coin(t: &mut Tally, vit: &ViTConfig, cfg: &CoinConfig, image: i64) {
    let d = vit.width;
    let shapes = count_cnn(t, cfg.cnn_channels, d, &cfg.levels, image);
    let values: i64 = cfg
        .levels
        .iter()
        .map(|l| {
            let (h, w) = shapes[match l {
                PyramidLevel::F1 => 0,
                PyramidLevel::F2 => 1,
                PyramidLevel::F3 => 2,
            }];
            h * w
        })
        .sum();
    let levels = cfg.levels.len() as i64;
    t.param(levels * d);
    let g = image / vit.patch_size;
    DeformAttn { width: d, value_width: cfg.value_width.unwrap_or(d), heads: cfg.heads, levels, points: cfg.points }
        .count_injector(t, g * g, values);
    if let Some(b) = cfg.peft_bottleneck {
        for _ in 0..cfg.peft_blocks.min(vit.depth) {
            count_bottleneck(t, g * g + 1, d, b);
        }
    }
}

fn count_bottleneck(t: &mut Tally, tokens: i64, width: i64, bottleneck: i64) {
    t.linear(tokens, width, bottleneck);
    t.elementwise(tokens * bottleneck); // nn.ReLU
    t.linear(tokens, bottleneck, width);
}

fn count_adapters(t: &mut Tally, vit: &ViTConfig, cfg: &AdapterConfig, image: i64) {
    let g = image / vit.patch_size;
    for _ in cfg.blocks.iter().filter(|&&b| b < vit.depth) {
        count_bottleneck(t, g * g + 1, vit.width, cfg.bottleneck);
    }
}

fn count_vit_adapter(t: &mut Tally, vit: &ViTConfig, cfg: &VitAdapterConfig, image: i64) {
    let d = vit.width;
    let levels = [PyramidLevel::F1, PyramidLevel::F2, PyramidLevel::F3];
    let shapes = count_cnn(t, cfg.cnn_channels, d, &levels, image);
    let c_tokens: i64 = shapes.iter().map(|(h, w)| h * w).sum();
    t.param(3 * d);
    let g = image / vit.patch_size;
    let patches = g * g;
    let dv = (d as f64 * cfg.deform_ratio) as i64;
    let hidden = (d as f64 * cfg.cffn_ratio) as i64;
    let extractor = |t: &mut Tally| {
        t.norm(c_tokens * d, d);
        t.norm(patches * d, d);
        DeformAttn { width: d, value_width: dv, heads: cfg.heads, levels: 1, points: cfg.points }
            .count(t, c_tokens, patches);
        t.norm(c_tokens * d, d);
        t.linear(c_tokens, d, hidden);
        t.conv((1, c_tokens), hidden, hidden, 3, hidden, true);
        t.elementwise(c_tokens * hidden); // nn.GELU
        t.linear(c_tokens, hidden, d);
    };
    for _ in &cfg.interactions {
        DeformAttn { width: d, value_width: dv, heads: cfg.heads, levels: 3, points: cfg.points }
            .count_injector(t, patches, c_tokens);
        extractor(t);
    }
    for _ in 0..cfg.extra_extractors {
        extractor(t);
    }
}

fn count_resnet(t: &mut Tally, image: i64) {
    let s = conv_out(image, 7, 2, 3);
    t.conv((s, s), 3, 64, 7, 1, false);
    t.norm(s * s * 64, 64);
    t.elementwise(s * s * 64);
    t.elementwise(s * s * 64); // max-pool
    let mut hw = conv_out(s, 3, 2, 1);
    let mut cin = 64;
    for &(blocks, planes, stride) in &STAGES {
        for j in 0..blocks {
            let st = if j == 0 { stride } else { 1 };
            let out = conv_out(hw, 3, st, 1);
            t.conv((hw, hw), cin, planes, 1, 1, false);
            t.norm(hw * hw * planes, planes);
            t.elementwise(hw * hw * planes);
            t.conv((out, out), planes, planes, 3, 1, false);
            t.norm(out * out * planes, planes);
            t.elementwise(out * out * planes);
            t.conv((out, out), planes, 4 * planes, 1, 1, false);
            t.norm(out * out * 4 * planes, 4 * planes);
            if j == 0 {
                t.conv((out, out), cin, 4 * planes, 1, 1, false);
                t.norm(out * out * 4 * planes, 4 * planes);
            }
            t.elementwise(out * out * 4 * planes); // ReLU after the sum
            cin = 4 * planes;
            hw = out;
        }
    }
    t.elementwise(hw * hw * cin); // global average pool
}

/// Counts of `id` at 224×224.
pub fn count(id: &ModelId) -> ModelCounts {
    count_config(&id.config(), 224)
}

/// Counts of a configuration at an image size.
pub fn count_config(cfg: &EncoderConfig, image: i64) -> ModelCounts {
    let mut backbone = Tally::default();
    let mut added = Tally::default();
    match cfg {
        EncoderConfig::ResNet50 => count_resnet(&mut backbone, image),
        EncoderConfig::Vit { vit, addon } => {
            count_vit(&mut backbone, vit, image);
            match addon {
                AddonConfig::None => {}
                AddonConfig::Coin(c) => count_coin(&mut added, vit, c, image),
                AddonConfig::Adapters(a) => count_adapters(&mut added, vit, a, image),
                AddonConfig::VitAdapter(a) => count_vit_adapter(&mut added, vit, a, image),
            }
        }
    }
    let params = backbone.params + added.params;
    ModelCounts { params, trainable_params: params, added_params: added.params, macs: backbone.macs + added.macs }
}
