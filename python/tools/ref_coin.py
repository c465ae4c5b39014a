"""PyTorch-eager counterparts of the harness's models for ref_bench.py, which times
PyTorch against tch: timm's VisionTransformer with the CoIn / ViT-Adapter add-ons of
the `coinbench` package (python/coinbench/{coin,vit_adapter}.py, the same computation
as crates/models/src/{coin,vit_adapter}.rs), acting between timm's stages as the
harness's add-ons act between its ViT's.
"""

import os
import sys

import torch.nn as nn

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from coinbench.coin import Coin  # noqa: E402
from coinbench.config import ModelId  # noqa: E402
from coinbench.vit_adapter import VitAdapter  # noqa: E402


class VitWithAddon(nn.Module):
    """timm ViT + the add-on of an encoder config (CoIn, ViT-Adapter or none); feature = norm(x)[:, 0]."""

    def __init__(self, vit, cfg):
        super().__init__()
        self.vit = vit
        d = vit.embed_dim
        if cfg.coin is not None:
            self.coin = Coin(d, cfg.coin)
        if cfg.vit_adapter is not None:
            self.vit_adapter = VitAdapter(d, len(vit.blocks), cfg.vit_adapter)

    def forward(self, images):
        v = self.vit
        p = v.patch_embed.patch_size[0]
        grid = (images.shape[-2] // p, images.shape[-1] // p)
        x = v._pos_embed(v.patch_embed(images))
        if hasattr(self, "vit_adapter"):
            x = self.vit_adapter.forward_blocks(images, x, grid, lambda t: t, lambda i, t: v.blocks[i](t))
        else:
            if hasattr(self, "coin"):
                x = self.coin.inject(images, x, grid)
            x = v.blocks(x)
        return v.norm(x[:, 0])


def build(model_id):
    """A timm-layout model id: 'vit-b16', 'vit-b16+coin', 'vit-b16+coin-f2', 'vit-b16+vitadapter', …"""
    from timm.models.vision_transformer import VisionTransformer

    cfg = ModelId.parse(model_id).config()
    if cfg.vit is None or cfg.adapters is not None or (cfg.coin and cfg.coin.peft_bottleneck):
        raise ValueError(f"{model_id}: the benchmark's reference covers plain ViTs, +coin, +coin-f2 and +vitadapter")
    c = cfg.vit
    vit = VisionTransformer(img_size=c.image_size, patch_size=c.patch_size, embed_dim=c.width, depth=c.depth,
                            num_heads=c.heads, num_classes=0)
    return VitWithAddon(vit, cfg)
