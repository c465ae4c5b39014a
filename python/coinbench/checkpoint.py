"""Loading a checkpoint directory written by the harness (crates/run/src/checkpoint.rs):

    results/checkpoints/<preset>/<task>/<row>/seed<S>/
        config.json           the run's config: model, weights, strategy, policy sizes, …
        encoder.safetensors   every encoder tensor, keys `encoder.…`
        policy.safetensors    the BC policy, BatchNorm statistics included, keys `policy.…`

into plain PyTorch modules whose state_dict keys are the files' keys, loaded strictly.
"""

import json
import os

import torch
import torch.nn as nn
from safetensors.torch import load_file

from .config import CLIP, TIMM, ModelId, UnknownModelError
from .policy import HISTORY, Policy, flare_fuse
from .preprocess import CROP, crop_normalize
from .resnet import ResNet50
from .vit import VitEncoder

CHECKPOINT_SCHEMA = "coinbench.checkpoint/1"
ENCODER_FILE = "encoder.safetensors"
POLICY_FILE = "policy.safetensors"


class CheckpointError(ValueError):
    """A directory that is not a checkpoint this loader reads, or files that do not fit the model."""


def build_encoder(model):
    """The encoder a model id names (`vit-b16+coin`, `resnet50`, a ModelId or an
    EncoderConfig), randomly initialised: (B, 3, H, W) normalised images → (B, feature_dim)."""
    if isinstance(model, str):
        model = ModelId.parse(model)
    cfg = model.config() if isinstance(model, ModelId) else model
    return ResNet50() if cfg.vit is None else VitEncoder(cfg)


class CheckpointPolicy(nn.Module):
    """Encoder + Flare fusion + BC policy: what the harness evaluates.

    `forward(frames, proprio)`: `frames` the 3-frame history of each sample, N×3×H×W×3
    uint8 (HWC RGB as rendered, e.g. 256 pixels, oldest first); `proprio` N×P (None or
    N×0 where the domain has none) → actions N×A. Frames are centre-cropped to 224 and
    normalised as the encoder expects (`preprocess`), encoded one by one (`encoder`),
    fused `[e1−e0, e2−e1, e2, proprio]` and passed to `policy`. Returned in eval mode,
    as the harness evaluates (BatchNorm uses its running statistics).
    """

    def __init__(self, encoder, policy, config):
        super().__init__()
        self.encoder = encoder
        self.policy = policy
        self.config = config

    def preprocess(self, frames):
        """N×H×W×3 uint8 frames → the encoder's N×3×224×224 input."""
        # Moved as uint8 before the crop, as the harness does: a quarter of the float copy's bytes.
        return crop_normalize(torch.as_tensor(frames).to(self._device()), self.encoder.normalization, CROP)

    def encode(self, frames):
        """N×H×W×3 uint8 frames → N×feature_dim features."""
        return self.encoder(self.preprocess(frames))

    def forward(self, frames, proprio=None):
        frames = torch.as_tensor(frames)
        if frames.dim() != 5 or frames.shape[1] != HISTORY:
            raise ValueError(
                f"frames must be N×{HISTORY}×H×W×3 (a {HISTORY}-frame history per sample, oldest first), "
                f"got shape {tuple(frames.shape)}")
        n = frames.shape[0]
        features = self.encode(frames.reshape(n * HISTORY, *frames.shape[2:])).view(n, HISTORY, -1)
        return self.policy(flare_fuse(features, self._check_proprio(proprio, n)))

    def _check_proprio(self, proprio, n):
        want = self.policy.proprio_dim
        if want == 0:
            if proprio is not None and torch.as_tensor(proprio).numel() > 0:
                raise ValueError("this policy takes no proprio (its task has none): pass None")
            return None
        if proprio is None:
            raise ValueError(f"this policy takes {want} proprio values per sample: pass proprio of shape {n}×{want}")
        proprio = torch.as_tensor(proprio, dtype=torch.float32, device=self._device())
        if tuple(proprio.shape) != (n, want):
            raise ValueError(f"proprio must be {n}×{want}, got shape {tuple(proprio.shape)}")
        return proprio

    def _device(self):
        return self.policy.input_norm.weight.device


def load_checkpoint(directory, device="cpu"):
    """The checkpoint in `directory` (…/seed<S>/) as a CheckpointPolicy in eval mode on `device`."""
    config = read_config(directory)
    tensors = {}
    for name in (ENCODER_FILE, POLICY_FILE):
        path = os.path.join(directory, name)
        if not os.path.isfile(path):
            raise CheckpointError(f"{path} is missing: the checkpoint is incomplete; save it again with coinbench")
        tensors.update(load_file(path, device=str(device)))
    model_id = checkpoint_model_id(config, tensors)
    p = config["policy"]
    # Built without memory or initialisation (the meta device): every tensor comes from the files.
    with torch.device("meta"):
        encoder = build_encoder(model_id)
        policy = Policy(p["feature_dim"], p["proprio_dim"], p["action_dim"], tuple(p["hidden"]))
    if p["feature_dim"] != encoder.feature_dim:
        raise CheckpointError(
            f"{directory}: config.json's policy reads {p['feature_dim']}-d features, but {model_id} gives "
            f"{encoder.feature_dim}-d ones: the config belongs to another model")
    model = CheckpointPolicy(encoder, policy, config)
    model.model_id = model_id
    load_strictly(model, tensors, directory)
    return model.to(device).eval()


def read_config(directory):
    path = os.path.join(directory, "config.json")
    if not os.path.isfile(path):
        parent, name = os.path.split(os.path.normpath(directory))
        staged = [s for s in (f".{name}.partial", f".{name}.old") if os.path.isdir(os.path.join(parent, s))]
        hint = (f"; {staged[0]} beside it is a replacement a crash interrupted: run `coinbench evaluate` on "
                f"{directory} once, which finishes it") if staged else ""
        raise CheckpointError(f"{directory} is not a checkpoint (no config.json); checkpoints are saved under "
                              f"results/checkpoints/<preset>/<task>/<row>/seed<S>/{hint}")
    with open(path) as f:
        try:
            config = json.load(f)
        except json.JSONDecodeError as e:
            raise CheckpointError(f"{path} is not valid JSON ({e}): the checkpoint is damaged") from None
    if config.get("schema") != CHECKPOINT_SCHEMA:
        raise CheckpointError(f"{path}: checkpoint schema {config.get('schema')!r}, this loader reads "
                              f"{CHECKPOINT_SCHEMA!r}; load it with the coinbench that wrote it")
    missing = [k for k in ("model", "weights", "strategy", "policy") if k not in config]
    if missing:
        raise CheckpointError(f"{path} lacks {', '.join(missing)}: it is not a checkpoint config")
    return config


def weights_kind(weights):
    """The kind of a run's `--weights` (`clip:PATH` → "clip", `x.safetensors` → "safetensors",
    `none` → None), as crates/core/src/weights.rs parses it."""
    s = (weights or "").strip()
    if s.lower() in ("", "none", "random"):
        return None
    kind, sep, _ = s.partition(":")
    kinds = {"clip": "clip", "mvp": "mvp", "vc1": "vc1", "vc-1": "vc1", "r3m": "r3m", "vip": "vip",
             "safetensors": "safetensors"}
    if sep and kind.lower() in kinds:
        return kinds[kind.lower()]
    if s.endswith(".safetensors"):
        return "safetensors"
    raise CheckpointError(f"config.json's weights {weights!r} has a format coinbench does not know")


def checkpoint_model_id(config, tensors):
    """The model as the run built it (crates/run/src/checkpoint.rs `RunConfig::model_id`):
    the id's layout switched to what the weights need, CoIn's PEFT variant for PEFT runs.
    A harness safetensors file of weights recorded its layout in its own header, which a
    copied checkpoint may not have beside it: its encoder file shows the same layout."""
    try:
        model_id = ModelId.parse(config["model"])
    except UnknownModelError as e:
        raise CheckpointError(f"config.json: {e}") from None
    kind = weights_kind(config["weights"])
    if kind == "safetensors":
        kind = CLIP if "encoder.conv1.weight" in tensors else TIMM if "encoder.patch_embed.proj.weight" in tensors \
            else None
    model_id = model_id.with_weights_kind(kind)
    return model_id.peft_variant() if config["strategy"] == "peft" else model_id


def load_strictly(model, tensors, directory):
    """Copies `tensors` into `model`, every key, shape and dtype matching, nothing left over."""
    expected = model.state_dict()
    problems = [f"missing {k}" for k in expected if k not in tensors]
    problems += [f"unexpected {k}" for k in tensors if k not in expected]
    for k, t in tensors.items():
        if k in expected and t.shape != expected[k].shape:
            problems.append(f"{k}: shape {list(t.shape)} in the file, {list(expected[k].shape)} in the model")
        elif k in expected and t.dtype != expected[k].dtype:
            problems.append(f"{k}: {t.dtype} in the file, {expected[k].dtype} in the model")
    if problems:
        shown = "; ".join(problems[:8]) + (f" and {len(problems) - 8} more" if len(problems) > 8 else "")
        raise CheckpointError(
            f"{directory} does not fit {model.model_id} ({shown}): it belongs to another model or coinbench "
            "version; load it with the coinbench (and its python/coinbench) that wrote it")
    # assign: the module takes the loaded tensors themselves (it was built on the meta device).
    model.load_state_dict(tensors, strict=True, assign=True)
