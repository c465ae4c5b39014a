"""ViT-Adapter (Chen et al. 2023) as crates/models/src/vit_adapter.rs builds it: CoIn's
CNN, an Injector before each group of blocks and an Extractor after it that writes the
ViT's tokens back into the CNN features (no dense-prediction head: the policy reads
[CLS]). Module paths are the checkpoint's keys below `encoder.vit_adapter.`.
"""

import torch
import torch.nn as nn
import torch.nn.functional as F

from .coin import Injector, MsDeformAttn, SpatialPriorCnn, flatten_levels, grid_centres


class DepthwiseConv(nn.Module):
    """ViT-Adapter's `DWConv`: the 3×3 depth-wise convolution sits one level deeper (`dwconv.dwconv`)."""

    def __init__(self, channels):
        super().__init__()
        self.dwconv = nn.Conv2d(channels, channels, 3, 1, 1, groups=channels)

    def forward(self, x):
        return self.dwconv(x)


class ConvFfn(nn.Module):
    """fc1 → 3×3 depth-wise conv on each level's map → GELU → fc2."""

    def __init__(self, width, hidden):
        super().__init__()
        self.fc1 = nn.Linear(width, hidden)
        self.dwconv = DepthwiseConv(hidden)
        self.fc2 = nn.Linear(hidden, width)

    def forward(self, x, shapes):
        h = self.fc1(x)
        b, _, c = h.shape
        parts, start = [], 0
        for hh, ww in shapes:
            part = h[:, start:start + hh * ww].transpose(1, 2).reshape(b, c, hh, ww)
            start += hh * ww
            parts.append(self.dwconv(part).flatten(2).transpose(1, 2))
        return self.fc2(F.gelu(torch.cat(parts, 1)))


class Extractor(nn.Module):
    """`c ← c + MSDeformAttn(LN(c), ref, LN(x))`, then `c ← c + ConvFFN(LN(c))`."""

    def __init__(self, width, cfg):
        super().__init__()
        self.query_norm = nn.LayerNorm(width, eps=1e-6)
        self.feat_norm = nn.LayerNorm(width, eps=1e-6)
        self.attn = MsDeformAttn(width, int(width * cfg.deform_ratio), cfg.heads, 1, cfg.points)
        self.ffn_norm = nn.LayerNorm(width, eps=1e-6)
        self.ffn = ConvFfn(width, int(width * cfg.cffn_ratio))

    def forward(self, c, c_ref, patches, grid, c_shapes):
        c = c + self.attn(self.query_norm(c), c_ref, self.feat_norm(patches), [grid])
        return c + self.ffn(self.ffn_norm(c), c_shapes)


class Interaction(nn.Module):
    def __init__(self, width, cfg):
        super().__init__()
        self.injector = Injector(width, int(width * cfg.deform_ratio), cfg.heads, 3, cfg.points)
        self.extractor = Extractor(width, cfg)


class VitAdapter(nn.Module):
    def __init__(self, width, depth, cfg):
        super().__init__()
        covered = [b for first, last in cfg.interactions for b in range(first, last + 1)]
        if covered != list(range(depth)):
            raise ValueError(f"ViT-Adapter interactions {cfg.interactions} must cover all {depth} blocks in order")
        self.ranges = list(cfg.interactions)
        self.cnn = SpatialPriorCnn(cfg.cnn_channels, width)
        self.level_embed = nn.Parameter(torch.randn(3, width))
        self.interactions = nn.ModuleList([Interaction(width, cfg) for _ in self.ranges])
        self.extra_extractors = nn.ModuleList([Extractor(width, cfg) for _ in range(cfg.extra_extractors)])

    def forward_blocks(self, images, tokens, grid, pre_blocks, block):
        """Runs the ViT's blocks with the interactions; `tokens` (B, 1+N, D) after the
        positional embedding. `pre_blocks` (CLIP's ln_pre) applies after the first
        injection, as for CoIn; `block(i, x)` runs block i."""
        c, c_shapes = flatten_levels(self.cnn(images), self.level_embed)
        patch_ref = grid_centres(grid[0], grid[1], tokens.device)
        c_ref = torch.cat([grid_centres(h, w, tokens.device) for h, w in c_shapes], 1)
        x = tokens
        for i, (interaction, (first, last)) in enumerate(zip(self.interactions, self.ranges)):
            x = torch.cat([x[:, :1], interaction.injector(x[:, 1:], patch_ref, c, c_shapes)], 1)
            if i == 0:
                x = pre_blocks(x)
            for b in range(first, last + 1):
                x = block(b, x)
            patches = x[:, 1:]
            c = interaction.extractor(c, c_ref, patches, grid, c_shapes)
            if i == len(self.ranges) - 1:
                for extractor in self.extra_extractors:
                    c = extractor(c, c_ref, patches, grid, c_shapes)
        return x
