"""Official encoder checkpoints -> coinbench's safetensors layout.

Usage: python checkpoints.py convert --from clip|mvp|vc1|r3m|vip|timm IN OUT.safetensors [--meta KEY=VALUE ...]

The harness layout is the checkpoint's own key names for the backbone alone:
  * ViT, timm/MAE layout (MVP, VC-1, timm): `patch_embed.proj.*`, `cls_token`,
    `pos_embed`, `blocks.N.*`, `norm.*`  (MAE's decoder, mask token and any
    classification head are dropped);
  * ViT, CLIP layout: the visual tower's keys without `visual.` (`conv1.weight`,
    `class_embedding`, ..., `ln_post.*`, `proj`); the text tower is dropped.
    The projection is kept for `@clip-proj` models; the default feature is
    ln_post of [CLS] before it, as CortexBench's CLIP port gives the policy;
  * ResNet-50 (R3M, VIP): torchvision keys, i.e. `module.convnet.` stripped;
    the language / reward heads, VIP's `fc` (2048 -> 1024) and BatchNorm's
    `num_batches_tracked` are dropped (the feature is the pooled 2048-d map).
Tensors are written as contiguous float32. The metadata records the source
format and the layout (`vit-timm`, `vit-clip`, `resnet50`), and each --meta pair
(a named checkpoint's registry name, source URL and original sha256). A JSON summary is
printed on stdout; errors go to stderr with exit status 2.
"""

import argparse
import json
import os
import sys

FORMATS = ("clip", "mvp", "vc1", "r3m", "vip", "timm")


class ConvertError(Exception):
    pass


def _torch():
    import torch  # imported lazily so that --help works without torch

    return torch


def _load_pickle(path):
    """torch.load, safe mode first; MVP/VC-1 files also pickle their training args."""
    torch = _torch()
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as safe_err:  # noqa: BLE001 - retried below, reported if both fail
        try:
            return torch.load(path, map_location="cpu", weights_only=False)
        except Exception as err:  # noqa: BLE001
            raise ConvertError(
                f"cannot read {path} as a PyTorch checkpoint (truncated, or not a torch.save file?): {err}"
            ) from safe_err


def _is_tensor_dict(obj):
    torch = _torch()
    return isinstance(obj, dict) and obj and all(isinstance(v, torch.Tensor) for v in obj.values())


def _describe(obj):
    if isinstance(obj, dict):
        keys = list(obj.keys())
        return f"a dict with keys {keys[:8]}{' ...' if len(keys) > 8 else ''}"
    return f"a {type(obj).__name__}"


def load_clip(path):
    torch = _torch()
    try:
        state = torch.jit.load(path, map_location="cpu").state_dict()
    except Exception as jit_err:  # noqa: BLE001 - open_clip's non-TorchScript files are state dicts
        try:
            state = _load_pickle(path)
        except ConvertError:
            raise ConvertError(
                f"cannot read {path} as a CLIP checkpoint: not a TorchScript archive ({jit_err}) "
                "nor a torch.save state dict"
            ) from None
        if isinstance(state, dict) and "state_dict" in state:
            state = state["state_dict"]
    if not _is_tensor_dict(state):
        raise ConvertError(f"{path} holds {_describe(state)}, not a CLIP state dict")
    state = {k[len("module."):] if k.startswith("module.") else k: v for k, v in state.items()}
    visual = {k[len("visual."):]: v for k, v in state.items() if k.startswith("visual.")}
    if not visual:
        raise ConvertError(f"{path} has no 'visual.*' keys: not a CLIP checkpoint (keys: {list(state)[:8]})")
    if "conv1.weight" not in visual or "transformer.resblocks.0.attn.in_proj_weight" not in visual:
        raise ConvertError(
            f"{path} is a CLIP checkpoint but its visual tower is not a ViT in OpenAI's layout "
            f"(visual keys: {list(visual)[:8]})"
        )
    # `visual.proj` is kept: the default feature is ln_post([CLS]) before it, as
    # CortexBench feeds the policy, and `@clip-proj` models apply it.
    dropped = [k for k in state if not k.startswith("visual.")]
    return visual, "vit-clip", dropped


def _strip_module(state):
    if state and all(k.startswith("module.") for k in state):
        return {k[len("module."):]: v for k, v in state.items()}
    return state


def load_mae(path, fmt):
    ckpt = _load_pickle(path)
    if fmt == "timm":
        for key in ("model", "state_dict", "model_state"):
            if isinstance(ckpt, dict) and key in ckpt and isinstance(ckpt[key], dict):
                ckpt = ckpt[key]
                break
        state = ckpt
    else:
        if not isinstance(ckpt, dict) or "model" not in ckpt:
            raise ConvertError(
                f"{path} holds {_describe(ckpt)}; an {fmt.upper()} checkpoint is a dict with a 'model' key"
            )
        state = ckpt["model"]
    if not _is_tensor_dict(state):
        raise ConvertError(f"{path}: the state dict holds {_describe(state)}, not tensors")
    state = _strip_module(state)
    if "cls_token" not in state or "patch_embed.proj.weight" not in state:
        raise ConvertError(
            f"{path} is not a ViT in the timm/MAE layout (no cls_token / patch_embed.proj.weight; keys: {list(state)[:8]})"
        )
    keep, dropped = {}, []
    for k, v in state.items():
        if k.startswith("decoder") or k == "mask_token" or k.startswith("head.") or k.startswith("head_drop"):
            dropped.append(k)
        else:
            keep[k] = v
    return keep, "vit-timm", dropped


def load_resnet(path, fmt):
    ckpt = _load_pickle(path)
    if not isinstance(ckpt, dict) or fmt not in ckpt:
        raise ConvertError(f"{path} holds {_describe(ckpt)}; a {fmt.upper()} checkpoint is a dict with a '{fmt}' key")
    state = ckpt[fmt]
    if not _is_tensor_dict(state):
        raise ConvertError(f"{path}: ckpt['{fmt}'] holds {_describe(state)}, not tensors")
    prefix = "module.convnet."
    keep, dropped = {}, []
    for k, v in state.items():
        name = k[len(prefix):] if k.startswith(prefix) else None
        if name is None or name.startswith("fc.") or name.endswith("num_batches_tracked"):
            dropped.append(k)
        else:
            keep[name] = v
    if "conv1.weight" not in keep or "layer4.2.conv3.weight" not in keep:
        raise ConvertError(
            f"{path}: ckpt['{fmt}'] has no ResNet-50 under '{prefix}' (keys: {list(state)[:8]})"
        )
    return keep, "resnet50", dropped


def convert(fmt, src, dst, extra_meta=None):
    if fmt not in FORMATS:
        raise ConvertError(f"unknown format '{fmt}'; use one of {', '.join(FORMATS)}")
    if not os.path.isfile(src):
        raise ConvertError(f"checkpoint {src} does not exist")
    if fmt == "clip":
        state, layout, dropped = load_clip(src)
    elif fmt in ("mvp", "vc1", "timm"):
        state, layout, dropped = load_mae(src, fmt)
    else:
        state, layout, dropped = load_resnet(src, fmt)
    torch = _torch()
    from safetensors.torch import save_file

    tensors = {k: v.detach().to(torch.float32).contiguous() for k, v in state.items()}
    meta = {**(extra_meta or {}), "format": "coinbench", "source": fmt, "layout": layout}
    tmp = f"{dst}.tmp{os.getpid()}"
    os.makedirs(os.path.dirname(os.path.abspath(dst)), exist_ok=True)
    save_file(tensors, tmp, metadata=meta)
    os.replace(tmp, dst)
    return {"out": dst, "source": fmt, "layout": layout, "tensors": len(tensors), "dropped": dropped}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("convert", help="official checkpoint -> harness safetensors")
    c.add_argument("--from", dest="fmt", required=True, choices=FORMATS)
    c.add_argument("src")
    c.add_argument("dst")
    c.add_argument("--meta", action="append", default=[], metavar="KEY=VALUE", help="added to the file's metadata")
    args = parser.parse_args(argv)
    try:
        pairs = [m.split("=", 1) for m in args.meta]
        if any(len(p) != 2 for p in pairs):
            raise ConvertError(f"--meta takes KEY=VALUE, got {args.meta}")
        summary = convert(args.fmt, args.src, args.dst, dict(pairs))
    except ConvertError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
