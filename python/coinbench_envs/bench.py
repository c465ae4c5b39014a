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


def compare_viewport(spec, render, frames, seed=1):
    """The frames of a `crop_viewport` renderer against the centre crop of the full
    render, for the same states: one env, both renderers drawing its state after a
    reset at `seed` and after each of `frames − 1` steps of `wave`.

    Per channel (RGB) the largest and the mean absolute difference in grey levels over
    all frames, the share of pixel values that differ at all, and, as a control that
    the comparison sees a misplaced crop, the mean difference against the crop one
    pixel down and right of the centre.
    """
    from .common import FrameRenderer

    crop = int(render["crop_viewport"])
    full_settings = {k: v for k, v in render.items() if k != "crop_viewport"}
    env = make(spec, full_settings)
    viewport = FrameRenderer(env.model, render, spec["camera"], spec["rotate_180"])
    try:
        env.reset(seed)
        top, left = round((int(render["height"]) - crop) / 2), round((int(render["width"]) - crop) / 2)
        diffs, shifted = [], []
        for t in range(frames):
            full = env.frames.render(env.data).astype(np.int16)
            narrow = viewport.render(env.data).astype(np.int16)
            diffs.append(np.abs(full[top : top + crop, left : left + crop] - narrow))
            shifted.append(np.abs(full[top + 1 : top + 1 + crop, left + 1 : left + 1 + crop] - narrow))
            if t + 1 < frames:
                env.step(wave(env.action_dim, t))
        diffs, shifted = np.stack(diffs), np.stack(shifted)
        return {
            "frames": frames,
            "frame_shape": list(narrow.shape),
            "max_abs_diff": diffs.max(axis=(0, 1, 2)).tolist(),
            "mean_abs_diff": diffs.mean(axis=(0, 1, 2)).tolist(),
            "share_differing": float((diffs > 0).mean()),
            "mean_abs_diff_one_pixel_off": shifted.mean(axis=(0, 1, 2)).tolist(),
        }
    finally:
        viewport.close()
        env.close()
