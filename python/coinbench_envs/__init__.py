"""Thin simulator adapters that give every coinbench task the same interface.

    env = make(spec, render)          # spec: a parsed envs/TASK.json, render: RenderSettings dict
    obs = env.reset(seed)             # {"pixels": uint8 H×W×3, "proprio": float32[P], "state": float64[S]}
    obs, reward, done, info = env.step(action)   # info["success"]: bool for this step

`pixels` is always the same array (the env's frame buffer), overwritten in place
by every reset/step, so that callers can borrow it without copying.
"""

import os

# Off-screen rendering must be chosen before mujoco is first imported; a user's own
# choice (e.g. MUJOCO_GL=osmesa) wins.
os.environ.setdefault("MUJOCO_GL", "egl")

from .common import make, DOMAINS  # noqa: E402

__all__ = ["make", "DOMAINS"]
