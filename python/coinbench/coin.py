"""The Convolution Injector (CoIn), as crates/models/src/coin.rs computes it:

    images ─▶ CNN ─▶ F1 (1/8), F2 (1/16), F3 (1/32) ─▶ 1×1 conv to D + level embedding ─▶ flatten, concat
    Z0 (patch tokens after pos-embed) ← Z0 + γ · MSDeformAttn(LN(Z0), ref, LN(F1‖F2‖F3))

[CLS] is left untouched; γ starts at 0. The CNN, the deformable attention and the
Injector are shared with ViT-Adapter (vit_adapter.py). Module paths are the
checkpoint's keys below `encoder.coin.`.
"""

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import LEVEL_STRIDES
from .layers import conv_bn_relu


class SpatialPriorCnn(nn.Module):
    """ResNet-style stem to 1/4, then stride-2 3×3 convolutions to F1 (2c channels), F2
    (4c) and F3 (4c), each used level projected to the ViT width by a 1×1 convolution
    (`proj_f1`, …). F2 and F3 exist only when a used level needs them, as in the harness."""

    def __init__(self, c, width, levels=("f1", "f2", "f3")):
        super().__init__()
        self.stem = nn.Sequential(*conv_bn_relu(3, c, 2), *conv_bn_relu(c, c, 1), *conv_bn_relu(c, c, 1),
                                  nn.MaxPool2d(3, 2, 1))
        deepest = max(LEVEL_STRIDES[level] for level in levels)
        self.f1 = nn.Sequential(*conv_bn_relu(c, 2 * c, 2))
        if deepest >= 16:
            self.f2 = nn.Sequential(*conv_bn_relu(2 * c, 4 * c, 2))
        if deepest >= 32:
            self.f3 = nn.Sequential(*conv_bn_relu(4 * c, 4 * c, 2))
        self.levels = tuple(levels)
        channels = {"f1": 2 * c, "f2": 4 * c, "f3": 4 * c}
        for level in self.levels:
            self.add_module(f"proj_{level}", nn.Conv2d(channels[level], width, 1))

    def forward(self, images):
        """The projected maps of the configured levels, (B, D, h, w) each, in F1, F2, F3 order."""
        maps = {"f1": self.f1(self.stem(images))}
        if hasattr(self, "f2"):
            maps["f2"] = self.f2(maps["f1"])
        if hasattr(self, "f3"):
            maps["f3"] = self.f3(maps["f2"])
        return [getattr(self, f"proj_{level}")(maps[level]) for level in self.levels]


class MsDeformAttn(nn.Module):
    """Multi-scale deformable attention (Deformable DETR) in plain tensor ops: each query
    samples `heads × levels × points` locations, its reference point plus a learned offset
    in pixels of that level, bilinearly (zero padding, align_corners=False), mixed with
    weights softmaxed jointly over levels × points."""

    def __init__(self, width, value_width, heads, levels, points):
        super().__init__()
        if value_width % heads:
            raise ValueError(f"value width {value_width} must divide into {heads} heads")
        self.heads, self.levels, self.points = heads, levels, points
        self.sampling_offsets = nn.Linear(width, heads * levels * points * 2)
        self.attention_weights = nn.Linear(width, heads * levels * points)
        self.value_proj = nn.Linear(width, value_width)
        self.output_proj = nn.Linear(value_width, width)
        self._init_as_harness()

    def _init_as_harness(self):
        """The harness's (Deformable DETR's) initialisation: head h starts looking along
        angle 2πh/M, its largest component 1, point k at distance k+1."""
        heads, levels, points = self.heads, self.levels, self.points
        theta = torch.arange(heads, dtype=torch.float32) * (2.0 * math.pi / heads)
        grid = torch.stack([theta.cos(), theta.sin()], -1)
        grid = (grid / grid.abs().max(-1, keepdim=True)[0]).view(heads, 1, 1, 2).repeat(1, levels, points, 1)
        grid *= torch.arange(1, points + 1, dtype=torch.float32).view(1, 1, points, 1)
        with torch.no_grad():
            nn.init.zeros_(self.sampling_offsets.weight)
            self.sampling_offsets.bias.copy_(grid.reshape(-1))
            nn.init.zeros_(self.attention_weights.weight)
            nn.init.zeros_(self.attention_weights.bias)
            for lin in (self.value_proj, self.output_proj):
                nn.init.xavier_uniform_(lin.weight)
                nn.init.zeros_(lin.bias)

    def forward(self, query, reference, inp, shapes):
        """`query` (B, Lq, D); `reference` (1 or B, Lq, 2) normalised (x, y) in [0, 1];
        `inp` (B, Σ h·w, D) the flattened levels of `shapes` [(h, w), …]. → (B, Lq, D)."""
        b, lq, _ = query.shape
        m, l, k = self.heads, self.levels, self.points
        if len(shapes) != l:
            raise ValueError(f"deformable attention built for {l} levels, given {len(shapes)}")
        value = self.value_proj(inp)
        value = value.view(b, inp.shape[1], m, value.shape[-1] // m)
        offsets = self.sampling_offsets(query).view(b, lq, m, l, k, 2)
        normalizer = torch.tensor([[w, h] for h, w in shapes], dtype=torch.float32, device=query.device)
        locations = reference.reshape(-1, lq, 1, 1, 1, 2) + offsets / normalizer.view(1, 1, 1, l, 1, 2)
        weights = self.attention_weights(query).view(b, lq, m, l * k).softmax(-1)
        return self.output_proj(sample_and_mix(value, shapes, locations, weights))


def sample_and_mix(value, shapes, locations, weights):
    """`value` (B, S, M, Dh), `locations` (B, Lq, M, L, P, 2) in [0, 1], `weights`
    (B, Lq, M, L·P) → (B, Lq, M·Dh)."""
    b, _, m, dh = value.shape
    _, lq, _, l, k, _ = locations.shape
    grids = locations * 2.0 - 1.0
    sampled, start = [], 0
    for i, (h, w) in enumerate(shapes):
        v = value[:, start:start + h * w].permute(0, 2, 3, 1).reshape(b * m, dh, h, w)
        start += h * w
        g = grids[:, :, :, i].permute(0, 2, 1, 3, 4).reshape(b * m, lq, k, 2)
        sampled.append(F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False))
    sampled = torch.stack(sampled, -2).reshape(b * m, dh, lq, l * k)
    w = weights.permute(0, 2, 1, 3).reshape(b * m, 1, lq, l * k)
    return (sampled * w).sum(-1).view(b, m * dh, lq).transpose(1, 2)


def grid_centres(h, w, device):
    """Normalised centres of an (h, w) grid, (1, h·w, 2) as (x, y) = ((j+0.5)/w, (i+0.5)/h)."""
    ys = (torch.arange(h, device=device, dtype=torch.float64) + 0.5) / h
    xs = (torch.arange(w, device=device, dtype=torch.float64) + 0.5) / w
    y, x = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([x.reshape(-1), y.reshape(-1)], -1)[None].float()


class Injector(nn.Module):
    """`query + γ · MSDeformAttn(LN(query), ref, LN(feat))`, γ per channel from 0."""

    def __init__(self, width, value_width, heads, levels, points):
        super().__init__()
        self.query_norm = nn.LayerNorm(width, eps=1e-6)
        self.feat_norm = nn.LayerNorm(width, eps=1e-6)
        self.attn = MsDeformAttn(width, value_width, heads, levels, points)
        self.gamma = nn.Parameter(torch.zeros(width))

    def forward(self, query, reference, feat, shapes):
        return query + self.gamma * self.attn(self.query_norm(query), reference, self.feat_norm(feat), shapes)


def flatten_levels(maps, level_embed):
    """The projected levels plus their level embeddings, flattened and concatenated:
    (B, Σ h·w, D) and the level shapes."""
    shapes = [tuple(m.shape[-2:]) for m in maps]
    flat = [m.flatten(2).transpose(1, 2) + level_embed[i] for i, m in enumerate(maps)]
    return torch.cat(flat, 1), shapes


class Coin(nn.Module):
    """The CNN, one level embedding per level, and one Injector."""

    def __init__(self, width, cfg):
        super().__init__()
        self.cnn = SpatialPriorCnn(cfg.cnn_channels, width, cfg.levels)
        self.level_embed = nn.Parameter(torch.randn(len(cfg.levels), width))
        self.injector = Injector(width, cfg.value_width or width, cfg.heads, len(cfg.levels), cfg.points)

    def inject(self, images, tokens, grid):
        """Injects the pyramid into the patch tokens of `tokens` (B, 1+N, D); `grid` is
        the ViT's (gh, gw) patch grid."""
        feat, shapes = flatten_levels(self.cnn(images), self.level_embed)
        reference = grid_centres(grid[0], grid[1], tokens.device)
        patches = self.injector(tokens[:, 1:], reference, feat, shapes)
        return torch.cat([tokens[:, :1], patches], 1)
