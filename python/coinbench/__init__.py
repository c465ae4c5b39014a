"""coinbench in plain PyTorch: load the harness's checkpoints, build its encoders, make its envs.

    import coinbench
    m = coinbench.load_checkpoint("results/checkpoints/smoke/metaworld-drawer-open/<row>/seed100")
    actions = m(frames, proprio)     # frames N×3×256×256×3 uint8 (oldest first), proprio N×P
    features = m.encode(frames[:, -1])   # the encoder alone: N×H×W×3 uint8 → N×D
    env = coinbench.make_env("metaworld-drawer-open")

The modules' state_dict keys are the checkpoint's tensor names (results/README.md, Checkpoints).
"""

from .checkpoint import CheckpointError, CheckpointPolicy, build_encoder, load_checkpoint
from .config import ModelId, UnknownModelError, valid_ids
from .envs import make_env
from .policy import Policy, flare_fuse
from .preprocess import crop_normalize

__all__ = ["load_checkpoint", "CheckpointPolicy", "CheckpointError", "build_encoder", "ModelId",
           "UnknownModelError", "valid_ids", "make_env", "Policy", "flare_fuse", "crop_normalize"]
