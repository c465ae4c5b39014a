"""Frames as the simulator renders them (N×H×W×3 uint8) → encoder input, as
crates/models/src/preprocess.rs `crop_normalize` does."""

import torch

# The protocol's centre crop (crates/core/src/protocol.rs CROP).
CROP = 224


def crop_normalize(frames, normalization, crop=CROP):
    """Centre-crops `crop`×`crop` (offsets round((H−crop)/2), round((W−crop)/2) with
    Python's round, halves to even, as torchvision's CenterCrop and the harness's
    `crop_offset` place them; 256 → 224 crops 16 pixels a side), scales to [0, 1] and
    normalises with `normalization` = (mean, std): N×3×crop×crop float32. Frames already
    `crop` pixels square are only normalised."""
    frames = torch.as_tensor(frames)
    if frames.dim() != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be N×H×W×3 (HWC, RGB), got shape {tuple(frames.shape)}")
    if frames.dtype != torch.uint8:
        raise ValueError(f"frames must be uint8 as rendered, got {frames.dtype}")
    _, h, w, _ = frames.shape
    if h < crop or w < crop:
        raise ValueError(f"frames {h}×{w} are smaller than the crop {crop}: render at least {crop} pixels")
    top, left = round((h - crop) / 2), round((w - crop) / 2)
    x = frames[:, top:top + crop, left:left + crop].permute(0, 3, 1, 2).float()
    mean, std = normalization
    # (x/255 − mean)/std computed as the harness does: (x − 255·mean) / (255·std), in float32.
    mean = torch.tensor(mean, dtype=torch.float32, device=x.device).view(1, 3, 1, 1) * 255.0
    std = torch.tensor([s * 255.0 for s in std], dtype=torch.float32, device=x.device).view(1, 3, 1, 1)
    return (x - mean) / std
