"""The behaviour-cloning policy and Flare fusion (crates/train/src/policy.rs).

The policy is mjrl's BatchNormMLP as CortexBench uses it: BatchNorm1d on the fused
input (`input_norm`), then linear layers `fc0 … fcN` with ReLU between them and a
linear output of the action size. Module paths are the checkpoint's keys below `policy.`.
"""

import torch
import torch.nn as nn

from .layers import BatchNorm1d

# Frames per history (crates/core/src/protocol.rs HISTORY).
HISTORY = 3


def flare_fuse(features, proprio=None):
    """Flare fusion of a history's features `N × 3 × D` (frames t−2, t−1, t) and the
    proprio of step t `N × P`: `[e1 − e0, e2 − e1, e2, proprio]`, `N × (3D + P)`.
    No proprio (None, or P = 0) appends nothing."""
    e0, e1, e2 = features[:, 0], features[:, 1], features[:, 2]
    parts = [e1 - e0, e2 - e1, e2]
    if proprio is not None and proprio.shape[-1] > 0:
        parts.append(proprio.to(device=e2.device, dtype=e2.dtype))
    return torch.cat(parts, 1)


class Policy(nn.Module):
    """BatchNorm1d → (Linear → ReLU) × hidden → Linear, from `config.json`'s `policy`
    (feature_dim, proprio_dim, action_dim, hidden)."""

    def __init__(self, feature_dim, proprio_dim, action_dim, hidden=(256, 256, 256)):
        super().__init__()
        self.feature_dim, self.proprio_dim, self.action_dim = feature_dim, proprio_dim, action_dim
        self.input_dim = HISTORY * feature_dim + proprio_dim
        self.input_norm = BatchNorm1d(self.input_dim)
        widths = [self.input_dim, *hidden, action_dim]
        self.layers = len(widths) - 1
        for i in range(self.layers):
            self.add_module(f"fc{i}", nn.Linear(widths[i], widths[i + 1]))

    def forward(self, fused):
        """Actions for fused inputs `N × input_dim`."""
        x = self.input_norm(fused)
        for i in range(self.layers):
            x = getattr(self, f"fc{i}")(x)
            if i < self.layers - 1:
                x = torch.relu(x)
        return x
