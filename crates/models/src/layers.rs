//! Small building blocks shared by the encoders, with the initialisations the
//! reference implementations use (so that randomly initialised models train
//! like theirs).

use tch::nn::{self, Init, Module, ModuleT};
use tch::Tensor;

/// Truncation is irrelevant at std 0.02 for our purposes; timm uses trunc_normal(0.02).
pub const VIT_INIT: Init = Init::Randn { mean: 0.0, stdev: 0.02 };

pub fn xavier_uniform(fan_in: i64, fan_out: i64) -> Init {
    let bound = (6.0 / (fan_in + fan_out) as f64).sqrt();
    Init::Uniform { lo: -bound, up: bound }
}

/// PyTorch's `nn.Linear` initialisation: weights and biases uniform in ±1/√fan_in.
/// tch's default draws weights Kaiming-uniform with the ReLU gain, √6 times wider,
/// which layers trained from scratch to match a PyTorch reference must not use.
pub fn torch_linear_init(fan_in: i64) -> Init {
    let bound = 1.0 / (fan_in as f64).sqrt();
    Init::Uniform { lo: -bound, up: bound }
}

/// A linear layer initialised as PyTorch's `nn.Linear`.
pub fn torch_linear(p: nn::Path, input: i64, output: i64) -> nn::Linear {
    let init = torch_linear_init(input);
    nn::linear(p, input, output, nn::LinearConfig { ws_init: init, bs_init: Some(init), bias: true })
}

pub fn linear(p: nn::Path, input: i64, output: i64) -> nn::Linear {
    nn::linear(p, input, output, nn::LinearConfig { ws_init: VIT_INIT, bs_init: Some(Init::Const(0.0)), bias: true })
}

pub fn linear_init(p: nn::Path, input: i64, output: i64, ws: Init, bs: Init) -> nn::Linear {
    nn::linear(p, input, output, nn::LinearConfig { ws_init: ws, bs_init: Some(bs), bias: true })
}

pub fn layer_norm(p: nn::Path, dim: i64, eps: f64) -> nn::LayerNorm {
    nn::layer_norm(p, vec![dim], nn::LayerNormConfig { eps, ..Default::default() })
}

pub fn conv(p: nn::Path, cin: i64, cout: i64, k: i64, stride: i64, padding: i64, bias: bool) -> nn::Conv2D {
    nn::conv2d(
        p,
        cin,
        cout,
        k,
        nn::ConvConfig {
            stride,
            padding,
            bias,
            ws_init: Init::Kaiming {
                dist: nn::init::NormalOrUniform::Normal,
                fan: nn::init::FanInOut::FanOut,
                non_linearity: nn::init::NonLinearity::ReLU,
            },
            ..Default::default()
        },
    )
}

/// PyTorch's BatchNorm initialisation: γ = 1, β = 0. tch's default draws γ uniform in
/// [0, 1), which scales every channel of a layer trained from scratch by a random factor.
pub fn torch_batch_norm_config() -> nn::BatchNormConfig {
    nn::BatchNormConfig { ws_init: Init::Const(1.0), bs_init: Init::Const(0.0), ..Default::default() }
}

/// A 2-d BatchNorm initialised as PyTorch's `nn.BatchNorm2d`.
pub fn batch_norm(p: nn::Path, c: i64) -> nn::BatchNorm {
    nn::batch_norm2d(p, c, torch_batch_norm_config())
}

/// conv → BN → ReLU, the unit of CoIn's CNN and ViT-Adapter's spatial prior module.
/// Sub-paths `0` (conv) and `1` (BN) follow `nn.Sequential` numbering.
#[derive(Debug)]
pub struct ConvBnRelu {
    pub conv: nn::Conv2D,
    pub bn: nn::BatchNorm,
}

impl ConvBnRelu {
    pub fn new(p: nn::Path, conv_name: &str, bn_name: &str, cin: i64, cout: i64, stride: i64) -> Self {
        ConvBnRelu {
            conv: conv(p.sub(conv_name), cin, cout, 3, stride, 1, false),
            bn: batch_norm(p.sub(bn_name), cout),
        }
    }
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        // In place, as the references' `nn.ReLU(inplace=True)`: batch norm's backward
        // needs its input, not its output, so the activation can overwrite it.
        let mut y = self.bn.forward_t(&self.conv.forward(x), train);
        y.relu_()
    }
}

pub fn quick_gelu(x: &Tensor) -> Tensor {
    x * (x * 1.702).sigmoid()
}

/// Bicubic resampling of a positional-embedding grid (1, G·G, D) → (1, h·w, D),
/// timm's `resample_abs_pos_embed` (bicubic, antialias, align_corners=False).
pub fn resample_grid(grid_tokens: &Tensor, old: (i64, i64), new: (i64, i64)) -> Tensor {
    if old == new {
        return grid_tokens.shallow_clone();
    }
    let d = grid_tokens.size()[2];
    let x = grid_tokens.reshape([1, old.0, old.1, d]).permute([0, 3, 1, 2]);
    let y = x.internal_upsample_bicubic2d_aa([new.0, new.1], false, None, None);
    y.permute([0, 2, 3, 1]).reshape([1, new.0 * new.1, d])
}

/// A bottleneck MLP (adapters, CoIn's PEFT variant): its up-projection starts at
/// zero (AdaptFormer's "lora" init), so an adapted ViT starts as the pretrained one.
/// `up(relu(down(x)))`, no residual of its own.
#[derive(Debug)]
pub struct Bottleneck {
    down: nn::Linear,
    up: nn::Linear,
}

impl Bottleneck {
    pub fn new(p: nn::Path, width: i64, bottleneck: i64) -> Bottleneck {
        Bottleneck {
            // AdaptFormer's "lora" init draws the down-projection kaiming_uniform(a=√5):
            // PyTorch's nn.Linear bound, not tch's ReLU-gain default (√6 times wider).
            down: linear_init(&p / "down", width, bottleneck, torch_linear_init(width), Init::Const(0.0)),
            up: linear_init(&p / "up", bottleneck, width, Init::Const(0.0), Init::Const(0.0)),
        }
    }
}

impl Module for Bottleneck {
    fn forward(&self, x: &Tensor) -> Tensor {
        self.up.forward(&self.down.forward(x).relu())
    }
}
