"""ResNet-50 in torchvision's layout (crates/models/src/resnet.rs; R3M and VIP wrap this
network): the feature is the global-average-pooled final map, 2048-d. Module paths are
the checkpoint's keys below `encoder.` (`conv1`, `bn1`, `layer1.0.conv1`, …, no `fc`).
"""

import torch.nn as nn

from .config import IMAGENET
from .layers import BatchNorm2d

# (blocks, planes, stride) per stage.
STAGES = ((3, 64, 1), (4, 128, 2), (6, 256, 2), (3, 512, 2))


class Bottleneck(nn.Module):
    def __init__(self, cin, planes, stride):
        super().__init__()
        cout = planes * 4
        self.conv1 = nn.Conv2d(cin, planes, 1, bias=False)
        self.bn1 = BatchNorm2d(planes)
        # torchvision v1.5: the stride sits on the 3×3 convolution.
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)
        self.bn2 = BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, cout, 1, bias=False)
        self.bn3 = BatchNorm2d(cout)
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), BatchNorm2d(cout))

    def forward(self, x):
        y = self.bn1(self.conv1(x)).relu()
        y = self.bn2(self.conv2(y)).relu()
        y = self.bn3(self.conv3(y))
        identity = self.downsample(x) if hasattr(self, "downsample") else x
        return (y + identity).relu()


class ResNet50(nn.Module):
    feature_dim = 2048
    normalization = IMAGENET

    def __init__(self):
        super().__init__()
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = BatchNorm2d(64)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        cin = 64
        for i, (blocks, planes, stride) in enumerate(STAGES):
            layer = []
            for j in range(blocks):
                layer.append(Bottleneck(cin, planes, stride if j == 0 else 1))
                cin = planes * 4
            self.add_module(f"layer{i + 1}", nn.Sequential(*layer))

    def forward(self, images):
        x = self.maxpool(self.bn1(self.conv1(images)).relu())
        for i in range(len(STAGES)):
            x = getattr(self, f"layer{i + 1}")(x)
        return x.mean(dim=(2, 3))
