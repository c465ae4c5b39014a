"""Reference encoders for the parity tests, built from the upstream packages
with random weights and saved in the official checkpoint formats.

  python ref_models.py KIND OUTDIR [--width W --depth L --heads H --patch P] [--sizes 224,160] [--batch 2]

KIND:
  mae     timm VisionTransformer, saved as MVP/VC-1 do: torch.save({'model': sd}) with
          an MAE decoder and mask token beside the encoder (the converter drops them);
  clip    open_clip CLIP with QuickGELU in OpenAI's layout, saved as a TorchScript
          archive like OpenAI's ViT-B-16.pt (text tower and projection included);
  resnet  torchvision resnet50, saved as R3M does: {'r3m': {'module.convnet.' + k: v}}.

Writes OUTDIR/checkpoint.{pth,pt} and OUTDIR/reference.safetensors holding, for
each size S, `images_S` (already normalised N×3×S×S) and `features_S` (the
feature the harness defines: timm norm(x)[:, 0]; CLIP ln_post(x[:, 0]) without
the projection, the positional embedding resampled like timm for other sizes;
for clip also `projected_S`, open_clip's own output ln_post(x[:, 0]) @ proj;
ResNet-50 pooled 2048-d, eval-mode BatchNorm); for mae also `blocks_S` and
`attentions_S` at the first size: every block's output tokens (L×N×T×D) and
attention probabilities (L×N×heads×T×T).
"""

import argparse
import copy
import os

import torch
from safetensors.torch import save_file


def perturb(model, scale=0.02):
    """Moves every parameter and BatchNorm statistic off its init (zero biases,
    unit norms would hide mistakes)."""
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * scale)
        for name, b in model.named_buffers():
            if name.endswith("running_mean"):
                b.copy_(torch.randn(b.shape, generator=g) * 0.1)
            elif name.endswith("running_var"):
                b.copy_(torch.rand(b.shape, generator=g) * 0.5 + 0.75)


def images(batch, size, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, 3, size, size, generator=g)


def build_mae(args, out):
    from timm.models.vision_transformer import VisionTransformer

    model = VisionTransformer(
        img_size=224, patch_size=args.patch, embed_dim=args.width, depth=args.depth, num_heads=args.heads,
        num_classes=0, dynamic_img_size=True,
    )
    perturb(model)
    model.eval()
    sd = dict(model.state_dict())
    # What an MAE pretraining checkpoint also holds.
    sd["mask_token"] = torch.zeros(1, 1, args.width)
    sd["decoder_embed.weight"] = torch.randn(16, args.width)
    sd["decoder_pred.bias"] = torch.randn(8)
    path = os.path.join(out, "checkpoint.pth")
    torch.save({"model": sd, "epoch": 1}, path)

    def feature(x):
        return model.forward_features(x)[:, 0]

    def trace(x):
        """Every block's output tokens and attention probabilities (the softmax
        timm feeds to attn_drop on its unfused path), stacked over blocks."""
        probs, outputs = [], []
        hooks = []
        for blk in model.blocks:
            blk.attn.fused_attn = False
            hooks.append(blk.attn.attn_drop.register_forward_hook(lambda m, i, o: probs.append(o)))
            hooks.append(blk.register_forward_hook(lambda m, i, o: outputs.append(o)))
        model.forward_features(x)
        for h in hooks:
            h.remove()
        return torch.stack(outputs), torch.stack(probs)

    feature.trace = trace
    return feature


def build_clip(args, out):
    import open_clip
    from open_clip.model import CLIP
    from timm.layers import resample_abs_pos_embed

    vision = {"image_size": 224, "patch_size": args.patch, "width": args.width, "layers": args.depth,
              "head_width": args.width // args.heads}
    text = {"context_length": 8, "vocab_size": 64, "width": 32, "heads": 2, "layers": 1}
    model = CLIP(embed_dim=32, vision_cfg=vision, text_cfg=text, quick_gelu=True)
    perturb(model)
    model.eval()
    # OpenAI's archives are traced modules; tracing keeps the whole module tree.
    example = (torch.zeros(1, 3, 224, 224), torch.zeros(1, text["context_length"], dtype=torch.long))
    traced = torch.jit.trace(model, example, check_trace=False, strict=False)
    path = os.path.join(out, "checkpoint.pt")
    torch.jit.save(traced, path)
    _ = open_clip  # the package provides the reference layout

    projected = copy.deepcopy(model.visual)  # open_clip's own forward: ln_post(x[:, 0]) @ proj
    visual = copy.deepcopy(model.visual)
    visual.proj = None  # the harness's default feature is ln_post([CLS]), 768-d for ViT-B
    grid = 224 // args.patch

    def resized(v, g):
        if g == grid:
            return v
        v = copy.deepcopy(v)
        pos = resample_abs_pos_embed(v.positional_embedding.unsqueeze(0), new_size=(g, g),
                                     old_size=(grid, grid), num_prefix_tokens=1)
        v.positional_embedding = torch.nn.Parameter(pos[0])
        return v

    def feature(x):
        return resized(visual, x.shape[-1] // args.patch)(x)

    feature.projected = lambda x: resized(projected, x.shape[-1] // args.patch)(x)
    return feature


def build_resnet(args, out):
    import torchvision

    model = torchvision.models.resnet50(weights=None)
    model.fc = torch.nn.Identity()
    perturb(model)
    model.eval()
    sd = {"module.convnet." + k: v for k, v in model.state_dict().items()}
    sd["module.lang_enc.dummy"] = torch.zeros(3)
    sd["module.lang_rew.0.weight"] = torch.zeros(4, 4)
    path = os.path.join(out, "checkpoint.pth")
    torch.save({"r3m": sd}, path)
    return model


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("kind", choices=["mae", "clip", "resnet", "all"],
                    help="'all' writes OUT/mae, OUT/clip, OUT/resnet in one process (imports are slow)")
    ap.add_argument("out")
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--depth", type=int, default=2)
    ap.add_argument("--heads", type=int, default=2)
    ap.add_argument("--patch", type=int, default=16)
    ap.add_argument("--sizes", default="224,160")
    ap.add_argument("--batch", type=int, default=2)
    args = ap.parse_args()
    torch.manual_seed(0)
    torch.set_num_threads(max(1, min(2, torch.get_num_threads())))
    if args.kind == "all":
        for kind in ("mae", "clip", "resnet"):
            sizes = "64,224" if kind == "resnet" else args.sizes
            write(kind, args, os.path.join(args.out, kind), sizes)
    else:
        write(args.kind, args, args.out, args.sizes)


def write(kind, args, out, sizes):
    os.makedirs(out, exist_ok=True)
    feature = {"mae": build_mae, "clip": build_clip, "resnet": build_resnet}[kind](args, out)
    tensors = {}
    with torch.no_grad():
        for i, size in enumerate(int(s) for s in sizes.split(",")):
            # ResNet-50 is full size: the second size runs on one image.
            batch = args.batch if i == 0 or kind != "resnet" else 1
            x = images(batch, size, seed=100 + i)
            tensors[f"images_{size}"] = x.contiguous()
            tensors[f"features_{size}"] = feature(x).contiguous()
            if hasattr(feature, "projected"):
                tensors[f"projected_{size}"] = feature.projected(x).contiguous()
            if hasattr(feature, "trace") and i == 0:
                blocks, attentions = feature.trace(x)
                tensors[f"blocks_{size}"] = blocks.contiguous()
                tensors[f"attentions_{size}"] = attentions.contiguous()
    tmp = os.path.join(out, "reference.safetensors.tmp")
    save_file(tensors, tmp)
    os.replace(tmp, os.path.join(out, "reference.safetensors"))


if __name__ == "__main__":
    main()
