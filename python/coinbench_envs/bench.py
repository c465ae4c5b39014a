"""The adapter timed from Python itself: the reference for the bridge's overhead."""

import time

import numpy as np

from .common import make


def wave(action_dim, t):
    """The fixed action sequence the Rust side also uses."""
    return np.sin(t * 0.3 + np.arange(action_dim)) * 0.8


def time_adapter(spec, render, steps, seed=1):
    """Median seconds per full step (physics + render), per physics-only step and per
    render, each measured over `steps` calls on one env of this process."""
    env = make(spec, render)
    try:
        env.reset(seed)
        full, physics, draw = [], [], []
        for t in range(steps):
            a = wave(env.action_dim, t)
            start = time.perf_counter()
            _, _, done, _ = env.step(a)
            full.append(time.perf_counter() - start)
            if done:
                env.reset(seed)
        env.reset(seed)
        for t in range(steps):
            a = wave(env.action_dim, t)
            start = time.perf_counter()
            env._step(np.asarray(a, dtype=np.float64))
            physics.append(time.perf_counter() - start)
            start = time.perf_counter()
            env.frames.render(env.data)
            draw.append(time.perf_counter() - start)
        return {
            "step_s": float(np.median(full)),
            "physics_s": float(np.median(physics)),
            "render_s": float(np.median(draw)),
        }
    finally:
        env.close()
