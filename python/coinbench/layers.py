"""Small building blocks shared by the encoders and the policy (crates/models/src/layers.rs)."""

import torch
import torch.nn as nn
import torch.nn.functional as F


class _WithoutCounter:
    """BatchNorm as libtorch's: the harness's checkpoints hold weight, bias, running_mean
    and running_var, not PyTorch's `num_batches_tracked` (which only matters when
    momentum is None), so the counter is left out of the state_dict, and loading does
    not add it back (PyTorch's BatchNorm fills it in for state_dicts without a version)."""

    def _drop_counter(self):
        self.num_batches_tracked = None

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, *args):
        nn.Module._load_from_state_dict(self, state_dict, prefix, local_metadata, *args)


class BatchNorm1d(_WithoutCounter, nn.BatchNorm1d):
    def __init__(self, channels):
        super().__init__(channels)
        self._drop_counter()


class BatchNorm2d(_WithoutCounter, nn.BatchNorm2d):
    def __init__(self, channels):
        super().__init__(channels)
        self._drop_counter()


def conv_bn_relu(cin, cout, stride):
    """3×3 conv → BN → ReLU, the unit of CoIn's CNN: in an nn.Sequential its conv is
    at index 0 and its BN at 1 (the ReLU has no parameters)."""
    return [nn.Conv2d(cin, cout, 3, stride, 1, bias=False), BatchNorm2d(cout), nn.ReLU(inplace=True)]


def quick_gelu(x):
    return x * torch.sigmoid(1.702 * x)


def resample_grid(grid_tokens, old, new):
    """Bicubic resampling of a positional-embedding grid (1, G·G, D) → (1, h·w, D), as
    timm's `resample_abs_pos_embed` (antialias, align_corners=False)."""
    if tuple(old) == tuple(new):
        return grid_tokens
    d = grid_tokens.shape[-1]
    x = grid_tokens.reshape(1, old[0], old[1], d).permute(0, 3, 1, 2)
    y = F.interpolate(x, size=tuple(new), mode="bicubic", antialias=True, align_corners=False)
    return y.permute(0, 2, 3, 1).reshape(1, new[0] * new[1], d)


class Bottleneck(nn.Module):
    """`up(relu(down(x)))`: an adapter's MLP, no residual of its own."""

    def __init__(self, width, bottleneck):
        super().__init__()
        self.down = nn.Linear(width, bottleneck)
        self.up = nn.Linear(bottleneck, width)
        # AdaptFormer's init: the up-projection starts at zero, so the adapted ViT starts as the plain one.
        nn.init.zeros_(self.up.weight)
        nn.init.zeros_(self.up.bias)

    def forward(self, x):
        return self.up(torch.relu(self.down(x)))
