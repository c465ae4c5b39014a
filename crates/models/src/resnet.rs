//! ResNet-50 in torchvision's layout (R3M and VIP wrap exactly this network as
//! `module.convnet`). The feature is the global-average-pooled final map (2048-d).

use tch::nn::{self, Module, ModuleT};
use tch::Tensor;

use crate::layers::{batch_norm, conv};

#[derive(Debug)]
struct Bottleneck {
    conv1: nn::Conv2D,
    bn1: nn::BatchNorm,
    conv2: nn::Conv2D,
    bn2: nn::BatchNorm,
    conv3: nn::Conv2D,
    bn3: nn::BatchNorm,
    downsample: Option<(nn::Conv2D, nn::BatchNorm)>,
}

impl Bottleneck {
    fn new(p: nn::Path, cin: i64, planes: i64, stride: i64) -> Bottleneck {
        let cout = planes * 4;
        // torchvision v1.5: the stride sits on the 3×3 convolution.
        let downsample = (stride != 1 || cin != cout).then(|| {
            (conv(&p / "downsample" / "0", cin, cout, 1, stride, 0, false), batch_norm(&p / "downsample" / "1", cout))
        });
        Bottleneck {
            conv1: conv(&p / "conv1", cin, planes, 1, 1, 0, false),
            bn1: batch_norm(&p / "bn1", planes),
            conv2: conv(&p / "conv2", planes, planes, 3, stride, 1, false),
            bn2: batch_norm(&p / "bn2", planes),
            conv3: conv(&p / "conv3", planes, cout, 1, 1, 0, false),
            bn3: batch_norm(&p / "bn3", cout),
            downsample,
        }
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let y = self.bn1.forward_t(&self.conv1.forward(x), train).relu();
        let y = self.bn2.forward_t(&self.conv2.forward(&y), train).relu();
        let y = self.bn3.forward_t(&self.conv3.forward(&y), train);
        let identity = match &self.downsample {
            Some((c, bn)) => bn.forward_t(&c.forward(x), train),
            None => x.shallow_clone(),
        };
        (y + identity).relu()
    }
}

/// Blocks per stage and their widths.
pub const STAGES: [(usize, i64, i64); 4] = [(3, 64, 1), (4, 128, 2), (6, 256, 2), (3, 512, 2)];

#[derive(Debug)]
pub struct ResNet50 {
    conv1: nn::Conv2D,
    bn1: nn::BatchNorm,
    layers: Vec<Vec<Bottleneck>>,
}

impl ResNet50 {
    pub const FEATURE_DIM: i64 = 2048;

    pub fn new(p: &nn::Path) -> ResNet50 {
        let mut cin = 64;
        let layers = STAGES
            .iter()
            .enumerate()
            .map(|(i, &(blocks, planes, stride))| {
                (0..blocks)
                    .map(|j| {
                        let b = Bottleneck::new(
                            p / format!("layer{}", i + 1) / j,
                            cin,
                            planes,
                            if j == 0 { stride } else { 1 },
                        );
                        cin = planes * 4;
                        b
                    })
                    .collect()
            })
            .collect();
        ResNet50 { conv1: conv(p / "conv1", 3, 64, 7, 2, 3, false), bn1: batch_norm(p / "bn1", 64), layers }
    }

    pub fn forward_t(&self, images: &Tensor, train: bool) -> Tensor {
        let x = self.bn1.forward_t(&self.conv1.forward(images), train).relu();
        let mut x = x.max_pool2d([3, 3], [2, 2], [1, 1], [1, 1], false);
        for stage in &self.layers {
            for block in stage {
                x = block.forward_t(&x, train);
            }
        }
        x.mean_dim([2i64, 3].as_slice(), false, tch::Kind::Float)
    }
}
