"""The Vision Transformer in the harness's two checkpoint layouts (timm/MAE and OpenAI
CLIP) and the ViT encoder with its add-ons (crates/models/src/{vit,encoder,adapters}.rs).

Module paths are the checkpoint's keys below `encoder.`: timm `patch_embed.proj`,
`cls_token`, `pos_embed`, `blocks.N.{norm1,attn.qkv,attn.proj,norm2,mlp.fc1,mlp.fc2}`,
`norm`; CLIP `conv1`, `class_embedding`, `positional_embedding`, `ln_pre`,
`transformer.resblocks.N.{ln_1,attn.in_proj_weight,attn.in_proj_bias,attn.out_proj,
ln_2,mlp.c_fc,mlp.c_proj}`, `ln_post`, `proj`; add-ons beside them (`coin.*`,
`adapters.N.{down,up}`, `vit_adapter.*`).
"""

import torch
import torch.nn as nn
import torch.nn.functional as F

from .coin import Coin
from .config import PARALLEL, TIMM, AdapterConfig
from .layers import Bottleneck, quick_gelu, resample_grid
from .vit_adapter import VitAdapter


def multihead_attention(x, qkv_weight, qkv_bias, heads):
    """softmax(q·kᵀ/√d_head)·v per head from one fused q,k,v projection: (B, N, D) → (B, N, D)."""
    b, n, d = x.shape
    qkv = F.linear(x, qkv_weight, qkv_bias).reshape(b, n, 3, heads, d // heads).permute(2, 0, 3, 1, 4)
    q, k, v = qkv.unbind(0)
    return F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, d)


class TimmAttention(nn.Module):
    def __init__(self, d, heads):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)

    def forward(self, x):
        return self.proj(multihead_attention(x, self.qkv.weight, self.qkv.bias, self.heads))


class ClipAttention(nn.Module):
    """nn.MultiheadAttention's parameter names (`in_proj_weight`, `in_proj_bias`,
    `out_proj`), the same computation as timm's."""

    def __init__(self, d, heads):
        super().__init__()
        self.heads = heads
        self.in_proj_weight = nn.Parameter(torch.empty(3 * d, d))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * d))
        self.out_proj = nn.Linear(d, d)
        nn.init.normal_(self.in_proj_weight, std=0.02)

    def forward(self, x):
        return self.out_proj(multihead_attention(x, self.in_proj_weight, self.in_proj_bias, self.heads))


class Mlp(nn.Module):
    def __init__(self, d, hidden, names, quick):
        super().__init__()
        self.names, self.quick = names, quick
        self.add_module(names[0], nn.Linear(d, hidden))
        self.add_module(names[1], nn.Linear(hidden, d))

    def forward(self, x):
        h = getattr(self, self.names[0])(x)
        h = quick_gelu(h) if self.quick else F.gelu(h)
        return getattr(self, self.names[1])(h)


# Each layout's names for (first norm, second norm, MLP in, MLP out).
BLOCK_NAMES = {TIMM: ("norm1", "norm2", "fc1", "fc2"), "clip": ("ln_1", "ln_2", "c_fc", "c_proj")}


class Block(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        d = cfg.width
        self.norm_names = BLOCK_NAMES[cfg.flavour][:2]
        attention = TimmAttention if cfg.flavour == TIMM else ClipAttention
        self.add_module(self.norm_names[0], nn.LayerNorm(d, eps=cfg.norm_eps))
        self.attn = attention(d, cfg.heads)
        self.add_module(self.norm_names[1], nn.LayerNorm(d, eps=cfg.norm_eps))
        self.mlp = Mlp(d, cfg.mlp_hidden, BLOCK_NAMES[cfg.flavour][2:], cfg.quick_gelu)

    def forward(self, x, adapter=None):
        """`adapter`: None, or (placement, Bottleneck, scale) of the block's adapter:
        AdaptFormer `x + mlp(ln2 x) + s·adapter(x)`, RoboAdapter `x + (h + adapter(h))`."""
        x = x + self.attn(getattr(self, self.norm_names[0])(x))
        h = self.mlp(getattr(self, self.norm_names[1])(x))
        if adapter is None:
            return x + h
        placement, bottleneck, scale = adapter
        if placement == PARALLEL:
            return x + h + bottleneck(x) * scale
        return x + (h + bottleneck(h))


class PatchEmbed(nn.Module):
    def __init__(self, patch, d):
        super().__init__()
        self.proj = nn.Conv2d(3, d, patch, patch)


class VisionTransformer(nn.Module):
    """The plain ViT, its forward in stages (embed, pre_blocks, blocks, feature) so that
    the add-ons can act between them."""

    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        d, tokens, patch = cfg.width, cfg.grid * cfg.grid + 1, cfg.patch_size
        if cfg.flavour == TIMM:
            self.patch_embed = PatchEmbed(patch, d)
            self.cls_token = nn.Parameter(torch.zeros(1, 1, d))
            self.pos_embed = nn.Parameter(torch.randn(1, tokens, d) * 0.02)
            self.blocks = nn.ModuleList([Block(cfg) for _ in range(cfg.depth)])
            self.norm = nn.LayerNorm(d, eps=cfg.norm_eps)
        else:
            scale = d ** -0.5
            self.conv1 = nn.Conv2d(3, d, patch, patch, bias=False)
            self.class_embedding = nn.Parameter(torch.randn(d) * scale)
            self.positional_embedding = nn.Parameter(torch.randn(tokens, d) * scale)
            self.ln_pre = nn.LayerNorm(d, eps=cfg.norm_eps)
            self.transformer = nn.Module()
            self.transformer.resblocks = nn.ModuleList([Block(cfg) for _ in range(cfg.depth)])
            self.ln_post = nn.LayerNorm(d, eps=cfg.norm_eps)
            if cfg.output_proj:
                self.proj = nn.Parameter(torch.randn(d, cfg.output_proj) * scale)

    @property
    def is_timm(self):
        return self.cfg.flavour == TIMM

    def block_list(self):
        return self.blocks if self.is_timm else self.transformer.resblocks

    def positional(self, gh, gw):
        """(1, 1+gh·gw, D), resampled bicubically from the built grid when the image size differs."""
        pos = (self.pos_embed if self.is_timm else self.positional_embedding).reshape(1, -1, self.cfg.width)
        g = self.cfg.grid
        if (gh, gw) == (g, g):
            return pos
        return torch.cat([pos[:, :1], resample_grid(pos[:, 1:], (g, g), (gh, gw))], 1)

    def embed(self, images):
        """Patch embedding, [CLS] and positional embedding: (B, 1+N, D) and the (gh, gw) grid."""
        x = (self.patch_embed.proj if self.is_timm else self.conv1)(images)
        b, d, gh, gw = x.shape
        x = x.flatten(2).transpose(1, 2)
        cls = (self.cls_token if self.is_timm else self.class_embedding).reshape(1, 1, d).expand(b, 1, d)
        return torch.cat([cls, x], 1) + self.positional(gh, gw), (gh, gw)

    def pre_blocks(self, x):
        """CLIP's ln_pre; nothing for timm."""
        return x if self.is_timm else self.ln_pre(x)

    def feature(self, x):
        """The [CLS] feature after the final norm, times CLIP's `proj` where built."""
        cls = (self.norm if self.is_timm else self.ln_post)(x[:, 0])
        return cls @ self.proj if hasattr(self, "proj") else cls


class VitEncoder(VisionTransformer):
    """A ViT with an optional add-on: normalised (B, 3, H, W) images → (B, feature_dim)."""

    def __init__(self, enc_cfg):
        super().__init__(enc_cfg.vit)
        self.enc_cfg = enc_cfg
        cfg = enc_cfg.vit
        d, depth = cfg.width, cfg.depth
        adapters = enc_cfg.adapters
        if enc_cfg.coin is not None:
            self.coin = Coin(d, enc_cfg.coin)
            if enc_cfg.coin.peft_bottleneck:
                blocks = tuple(range(min(enc_cfg.coin.peft_blocks, depth)))
                adapters = AdapterConfig(PARALLEL, enc_cfg.coin.peft_bottleneck, 0.1, blocks)
        if adapters is not None:
            self.adapter_cfg = adapters
            self.adapters = nn.ModuleDict({str(i): Bottleneck(d, adapters.bottleneck) for i in adapters.blocks})
        if enc_cfg.vit_adapter is not None:
            self.vit_adapter = VitAdapter(d, depth, enc_cfg.vit_adapter)

    @property
    def feature_dim(self):
        return self.enc_cfg.feature_dim

    @property
    def normalization(self):
        return self.enc_cfg.normalization

    def block_adapter(self, i):
        if not hasattr(self, "adapters") or str(i) not in self.adapters:
            return None
        return self.adapter_cfg.placement, self.adapters[str(i)], self.adapter_cfg.scale

    def forward(self, images):
        tokens, grid = self.embed(images)
        blocks = self.block_list()
        if hasattr(self, "vit_adapter"):
            x = self.vit_adapter.forward_blocks(images, tokens, grid, self.pre_blocks, lambda i, x: blocks[i](x))
            return self.feature(x)
        if hasattr(self, "coin"):
            tokens = self.coin.inject(images, tokens, grid)
        x = self.pre_blocks(tokens)
        for i, block in enumerate(blocks):
            x = block(x, self.block_adapter(i))
        return self.feature(x)
