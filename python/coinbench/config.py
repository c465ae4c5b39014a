"""Model ids (`vit-b16+coin`, `resnet50`, `vit-l14@clip-proj`, …) and the configurations
they stand for: the grammar and the numbers of crates/models/src/config.rs, so that a
checkpoint's `model` names the same module tree here as in the harness.
"""

import difflib
from dataclasses import dataclass, replace
from typing import Optional, Tuple

TIMM = "timm"  # timm / MAE layout (MVP, VC-1): patch_embed.proj, blocks.N, norm
CLIP = "clip"  # OpenAI CLIP visual tower: conv1, ln_pre, transformer.resblocks.N, ln_post

# Image normalisation of [0, 1] pixels: (mean, std) per RGB channel.
IMAGENET = ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225))
CLIP_NORM = ((0.48145466, 0.4578275, 0.40821073), (0.26862954, 0.26130258, 0.27577711))


@dataclass(frozen=True)
class ViTConfig:
    flavour: str
    width: int
    depth: int
    heads: int
    patch_size: int
    image_size: int = 224
    mlp_hidden: int = 0  # 0: 4 × width
    norm_eps: float = 0.0  # 0: the flavour's (timm 1e-6, CLIP 1e-5)
    # CLIP's `proj` (width → this), applied after ln_post; None keeps the [CLS] feature before it.
    output_proj: Optional[int] = None

    def __post_init__(self):
        if self.mlp_hidden == 0:
            object.__setattr__(self, "mlp_hidden", 4 * self.width)
        if self.norm_eps == 0.0:
            object.__setattr__(self, "norm_eps", 1e-6 if self.flavour == TIMM else 1e-5)

    @property
    def grid(self):
        return self.image_size // self.patch_size

    @property
    def feature_dim(self):
        return self.output_proj or self.width

    @property
    def normalization(self):
        return IMAGENET if self.flavour == TIMM else CLIP_NORM

    @property
    def quick_gelu(self):
        """CLIP's MLPs use QuickGELU (x·σ(1.702x)), as its weights were trained with."""
        return self.flavour == CLIP


# Strides of CoIn's pyramid levels: F1 at 1/8, F2 at 1/16, F3 at 1/32.
LEVEL_STRIDES = {"f1": 8, "f2": 16, "f3": 32}


@dataclass(frozen=True)
class CoinConfig:
    levels: Tuple[str, ...]
    heads: int
    points: int = 4
    value_width: Optional[int] = None  # None: the ViT width
    cnn_channels: int = 64
    # PEFT variant: bottleneck MLPs of this width on the first `peft_blocks` blocks.
    peft_bottleneck: Optional[int] = None
    peft_blocks: int = 2


PARALLEL = "parallel"  # AdaptFormer: beside the MLP, reading its input, scaled
SERIAL = "serial"  # RoboAdapter (Houlsby): after the MLP, with its own residual


@dataclass(frozen=True)
class AdapterConfig:
    placement: str
    bottleneck: int
    scale: float
    blocks: Tuple[int, ...]


@dataclass(frozen=True)
class VitAdapterConfig:
    heads: int
    interactions: Tuple[Tuple[int, int], ...]
    cnn_channels: int = 64
    points: int = 4
    deform_ratio: float = 1.0
    cffn_ratio: float = 0.25
    extra_extractors: int = 1


def vit_adapter_config(vit):
    """The harness's comparison preset: four interactions over the blocks in quarters."""
    d = vit.depth
    q = max(d // 4, 1)
    last = min(3, d - 1)
    interactions = tuple((i * q, d - 1 if i == last else (i + 1) * q - 1) for i in range(min(4, d)))
    return VitAdapterConfig(heads=vit.heads, interactions=interactions)


@dataclass(frozen=True)
class EncoderConfig:
    """A ViT with an optional add-on, or ResNet-50 (`vit` None)."""
    vit: Optional[ViTConfig]
    coin: Optional[CoinConfig] = None
    adapters: Optional[AdapterConfig] = None
    vit_adapter: Optional[VitAdapterConfig] = None

    @property
    def normalization(self):
        # R3M and VIP normalise [0, 1] pixels with ImageNet's statistics.
        return self.vit.normalization if self.vit else IMAGENET

    @property
    def feature_dim(self):
        return self.vit.feature_dim if self.vit else 2048


# (width, depth, heads, patch) per backbone; None: ResNet-50.
BACKBONES = {
    "vit-b16": (768, 12, 12, 16),
    "vit-l14": (1024, 24, 16, 14),
    "vit-l16": (1024, 24, 16, 16),
    "vit-s16": (384, 12, 6, 16),
    "vit-ti16": (192, 12, 3, 16),
    "resnet50": None,
}
ADDONS = ("coin", "coin-f2", "coin-peft", "adaptformer64", "roboadapter64", "roboadapter192", "vitadapter")
# OpenAI's embedding width for `@clip-proj`; backbones without a CLIP release get a square projection.
CLIP_EMBED = {"vit-b16": 512, "vit-l14": 768, "vit-l16": 768}


class UnknownModelError(ValueError):
    pass


def valid_ids():
    ids = []
    for backbone, sizes in BACKBONES.items():
        ids.append(backbone)
        if sizes is not None:
            ids.extend(f"{backbone}+{addon}" for addon in ADDONS)
    return ids


@dataclass(frozen=True)
class ModelId:
    backbone: str
    addon: Optional[str] = None
    flavour: str = TIMM
    clip_proj: bool = False

    @staticmethod
    def parse(text):
        s = text.strip()
        body, flavour, clip_proj = s, None, False
        if "@" in s:
            body, suffix = s.rsplit("@", 1)
            layouts = {"clip": (CLIP, False), "clip-proj": (CLIP, True), "timm": (TIMM, False), "mae": (TIMM, False)}
            if suffix not in layouts:
                raise UnknownModelError(
                    f"unknown layout suffix '@{suffix}' in model id '{s}' (use @clip, @clip-proj or @timm)")
            flavour, clip_proj = layouts[suffix]
        backbone, _, addon = body.partition("+")
        backbone, addon = backbone.lower(), addon.lower() or None
        # The nearest valid id, as the harness's ModelId::parse offers it.
        close = difflib.get_close_matches(body.lower(), valid_ids(), n=1, cutoff=0.75)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        invalid = UnknownModelError(
            f"unknown model id '{s}'{hint}; valid ids: {', '.join(valid_ids())} "
            "(optionally with @clip, @clip-proj or @timm)")
        if backbone not in BACKBONES or (addon is not None and addon not in ADDONS):
            raise invalid
        if backbone == "resnet50" and (addon is not None or flavour == CLIP):
            raise invalid
        return ModelId(backbone, addon, flavour or TIMM, clip_proj)

    def with_weights_kind(self, kind):
        """The layout the run's weights imposed (the harness's `ModelId::with_weights`):
        CLIP weights build the CLIP tree, MVP / VC-1 the timm one; `kind` is the
        layout itself for a harness safetensors file (TIMM or CLIP), None otherwise."""
        if self.backbone == "resnet50":
            return self
        flavour = {"clip": CLIP, "mvp": TIMM, "vc1": TIMM, TIMM: TIMM, CLIP: CLIP}.get(kind)
        if flavour is None:
            return self
        return replace(self, flavour=flavour, clip_proj=self.clip_proj and flavour == CLIP)

    def peft_variant(self):
        """PEFT runs train CoIn with its bottleneck MLPs (`+coin-peft`)."""
        return replace(self, addon="coin-peft") if self.addon == "coin" else self

    def config(self):
        sizes = BACKBONES[self.backbone]
        if sizes is None:
            return EncoderConfig(vit=None)
        width, depth, heads, patch = sizes
        proj = CLIP_EMBED.get(self.backbone, width) if self.clip_proj and self.flavour == CLIP else None
        vit = ViTConfig(self.flavour, width, depth, heads, patch, output_proj=proj)
        return addon_config(self.addon, vit)

    def __str__(self):
        text = self.backbone + (f"+{self.addon}" if self.addon else "")
        if self.flavour == CLIP:
            text += "@clip-proj" if self.clip_proj else "@clip"
        return text


def addon_config(addon, vit):
    """The encoder config of `vit` with the add-on named after `+` in a model id."""
    all_blocks = tuple(range(vit.depth))
    coin = CoinConfig(levels=("f1", "f2", "f3"), heads=vit.heads)
    if addon is None:
        return EncoderConfig(vit)
    if addon == "coin":
        return EncoderConfig(vit, coin=coin)
    if addon == "coin-f2":
        return EncoderConfig(vit, coin=replace(coin, levels=("f2",)))
    if addon == "coin-peft":
        return EncoderConfig(vit, coin=replace(coin, peft_bottleneck=64))
    if addon.startswith("adaptformer"):
        return EncoderConfig(vit, adapters=AdapterConfig(PARALLEL, int(addon[len("adaptformer"):]), 0.1, all_blocks))
    if addon.startswith("roboadapter"):
        return EncoderConfig(vit, adapters=AdapterConfig(SERIAL, int(addon[len("roboadapter"):]), 1.0, all_blocks))
    if addon == "vitadapter":
        return EncoderConfig(vit, vit_adapter=vit_adapter_config(vit))
    raise UnknownModelError(f"unknown add-on '+{addon}'; valid: {', '.join(ADDONS)}")

