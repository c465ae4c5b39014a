"""PyTorch-eager counterparts of the harness's CoIn and ViT-Adapter (same
shapes, same computation as crates/models/src/{coin,vit_adapter}.rs), on top
of timm's VisionTransformer. Used by ref_bench.py to time PyTorch against tch.
"""

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


def conv_bn_relu(cin, cout, stride):
    return [nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]


class SpatialPriorCnn(nn.Module):
    def __init__(self, c, width, levels=(1, 2, 3)):
        super().__init__()
        self.stem = nn.Sequential(*conv_bn_relu(3, c, 2), *conv_bn_relu(c, c, 1), *conv_bn_relu(c, c, 1),
                                  nn.MaxPool2d(3, 2, 1))
        self.f1 = nn.Sequential(*conv_bn_relu(c, 2 * c, 2))
        self.f2 = nn.Sequential(*conv_bn_relu(2 * c, 4 * c, 2))
        self.f3 = nn.Sequential(*conv_bn_relu(4 * c, 4 * c, 2))
        self.levels = levels
        cin = {1: 2 * c, 2: 4 * c, 3: 4 * c}
        self.proj = nn.ModuleList([nn.Conv2d(cin[l], width, 1) for l in levels])

    def forward(self, x):
        f1 = self.f1(self.stem(x))
        deepest = max(self.levels)
        f2 = self.f2(f1) if deepest >= 2 else None
        f3 = self.f3(f2) if deepest >= 3 else None
        src = {1: f1, 2: f2, 3: f3}
        return [p(src[l]) for l, p in zip(self.levels, self.proj)]


class MsDeformAttn(nn.Module):
    def __init__(self, width, value_width, heads, levels, points):
        super().__init__()
        self.h, self.l, self.p = heads, levels, points
        self.sampling_offsets = nn.Linear(width, heads * levels * points * 2)
        self.attention_weights = nn.Linear(width, heads * levels * points)
        self.value_proj = nn.Linear(width, value_width)
        self.output_proj = nn.Linear(value_width, width)
        nn.init.zeros_(self.sampling_offsets.weight)
        thetas = torch.arange(heads, dtype=torch.float32) * (2.0 * math.pi / heads)
        grid = torch.stack([thetas.cos(), thetas.sin()], -1)
        grid = (grid / grid.abs().max(-1, keepdim=True)[0]).view(heads, 1, 1, 2).repeat(1, levels, points, 1)
        for i in range(points):
            grid[:, :, i, :] *= i + 1
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(grid.view(-1))
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        for lin in (self.value_proj, self.output_proj):
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, query, reference, inp, shapes):
        b, lq, _ = query.shape
        s = inp.shape[1]
        m, l, k = self.h, self.l, self.p
        value = self.value_proj(inp)
        dh = value.shape[-1] // m
        value = value.view(b, s, m, dh)
        off = self.sampling_offsets(query).view(b, lq, m, l, k, 2)
        norm = torch.tensor([[w, h] for h, w in shapes], dtype=query.dtype, device=query.device)
        loc = reference.view(-1, lq, 1, 1, 1, 2) + off / norm.view(1, 1, 1, l, 1, 2)
        attn = self.attention_weights(query).view(b, lq, m, l * k).softmax(-1)
        grids = 2 * loc - 1
        sampled, start = [], 0
        for i, (h, w) in enumerate(shapes):
            v = value[:, start:start + h * w].permute(0, 2, 3, 1).reshape(b * m, dh, h, w)
            start += h * w
            g = grids[:, :, :, i].permute(0, 2, 1, 3, 4).reshape(b * m, lq, k, 2)
            sampled.append(F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False))
        sampled = torch.stack(sampled, -2).reshape(b * m, dh, lq, l * k)
        w = attn.permute(0, 2, 1, 3).reshape(b * m, 1, lq, l * k)
        out = (sampled * w).sum(-1).view(b, m * dh, lq).transpose(1, 2)
        return self.output_proj(out)


def grid_centres(h, w, device):
    ys = (torch.arange(h, device=device, dtype=torch.float32) + 0.5) / h
    xs = (torch.arange(w, device=device, dtype=torch.float32) + 0.5) / w
    y, x = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([x.reshape(-1), y.reshape(-1)], -1)[None]


class Injector(nn.Module):
    def __init__(self, width, value_width, heads, levels, points):
        super().__init__()
        self.query_norm = nn.LayerNorm(width, eps=1e-6)
        self.feat_norm = nn.LayerNorm(width, eps=1e-6)
        self.attn = MsDeformAttn(width, value_width, heads, levels, points)
        self.gamma = nn.Parameter(torch.zeros(width))

    def forward(self, q, ref, feat, shapes):
        return q + self.gamma * self.attn(self.query_norm(q), ref, self.feat_norm(feat), shapes)


def flatten_levels(maps, level_embed):
    shapes = [tuple(m.shape[-2:]) for m in maps]
    flat = [m.flatten(2).transpose(1, 2) + level_embed[i] for i, m in enumerate(maps)]
    return torch.cat(flat, 1), shapes


class ConvFfn(nn.Module):
    def __init__(self, width, hidden):
        super().__init__()
        self.fc1 = nn.Linear(width, hidden)
        self.dwconv = nn.Conv2d(hidden, hidden, 3, 1, 1, groups=hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, width)

    def forward(self, x, shapes):
        h = self.fc1(x)
        b, _, c = h.shape
        parts, start = [], 0
        for hh, ww in shapes:
            p = h[:, start:start + hh * ww].transpose(1, 2).reshape(b, c, hh, ww)
            start += hh * ww
            parts.append(self.dwconv(p).flatten(2).transpose(1, 2))
        return self.fc2(self.act(torch.cat(parts, 1)))


class Extractor(nn.Module):
    def __init__(self, width, value_width, heads, points, hidden):
        super().__init__()
        self.query_norm = nn.LayerNorm(width, eps=1e-6)
        self.feat_norm = nn.LayerNorm(width, eps=1e-6)
        self.attn = MsDeformAttn(width, value_width, heads, 1, points)
        self.ffn_norm = nn.LayerNorm(width, eps=1e-6)
        self.ffn = ConvFfn(width, hidden)

    def forward(self, c, c_ref, x, grid, c_shapes):
        c = c + self.attn(self.query_norm(c), c_ref, self.feat_norm(x), [grid])
        return c + self.ffn(self.ffn_norm(c), c_shapes)


class VitWithAddon(nn.Module):
    """timm ViT + 'coin' | 'coin-f2' | 'vitadapter' | None; feature = norm(x)[:, 0]."""

    def __init__(self, vit, addon=None, heads=12, points=4, vitadapter_extra=1, deform_ratio=1.0):
        super().__init__()
        self.vit, self.addon = vit, addon
        d = vit.embed_dim
        if addon in ("coin", "coin-f2"):
            levels = (1, 2, 3) if addon == "coin" else (2,)
            self.cnn = SpatialPriorCnn(64, d, levels)
            self.level_embed = nn.Parameter(torch.randn(len(levels), d))
            self.injector = Injector(d, d, heads, len(levels), points)
        elif addon == "vitadapter":
            dv = int(d * deform_ratio)
            self.cnn = SpatialPriorCnn(64, d)
            self.level_embed = nn.Parameter(torch.randn(3, d))
            depth = len(vit.blocks)
            q = depth // 4
            self.ranges = [(i * q, (i + 1) * q - 1 if i < 3 else depth - 1) for i in range(4)]
            self.injectors = nn.ModuleList([Injector(d, dv, heads, 3, points) for _ in self.ranges])
            self.extractors = nn.ModuleList([Extractor(d, dv, heads, points, d // 4) for _ in self.ranges])
            self.extra = nn.ModuleList([Extractor(d, dv, heads, points, d // 4) for _ in range(vitadapter_extra)])

    def forward(self, images):
        v = self.vit
        p = v.patch_embed.patch_size[0]
        gh, gw = images.shape[-2] // p, images.shape[-1] // p
        x = v._pos_embed(v.patch_embed(images))
        n = gh * gw
        if self.addon in ("coin", "coin-f2"):
            feat, shapes = flatten_levels(self.cnn(images), self.level_embed)
            ref = grid_centres(gh, gw, x.device)
            x = torch.cat([x[:, :1], self.injector(x[:, 1:], ref, feat, shapes)], 1)
            x = v.blocks(x)
        elif self.addon == "vitadapter":
            c, c_shapes = flatten_levels(self.cnn(images), self.level_embed)
            ref = grid_centres(gh, gw, x.device)
            c_ref = torch.cat([grid_centres(h, w, x.device) for h, w in c_shapes], 1)
            for i, (a, b) in enumerate(self.ranges):
                x = torch.cat([x[:, :1], self.injectors[i](x[:, 1:], ref, c, c_shapes)], 1)
                for j in range(a, b + 1):
                    x = v.blocks[j](x)
                c = self.extractors[i](c, c_ref, x[:, 1:], (gh, gw), c_shapes)
                if i == len(self.ranges) - 1:
                    for e in self.extra:
                        c = e(c, c_ref, x[:, 1:], (gh, gw), c_shapes)
        else:
            x = v.blocks(x)
        return v.norm(x[:, 0])


def build(model_id):
    """'vit-b16', 'vit-b16+coin', 'vit-b16+coin-f2', 'vit-b16+vitadapter' (timm layout)."""
    from timm.models.vision_transformer import VisionTransformer

    base, _, addon = model_id.partition("+")
    sizes = {"vit-b16": (768, 12, 12, 16), "vit-s16": (384, 12, 6, 16), "vit-ti16": (192, 12, 3, 16),
             "vit-l14": (1024, 24, 16, 14)}
    d, depth, heads, patch = sizes[base]
    vit = VisionTransformer(img_size=224, patch_size=patch, embed_dim=d, depth=depth, num_heads=heads,
                            num_classes=0)
    return VitWithAddon(vit, addon or None, heads=heads)
