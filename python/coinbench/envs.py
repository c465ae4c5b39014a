"""The task envs, as the harness makes them (crates/sim/src/env.rs): a task spec from
envs/<task>.json and render settings, handed to `coinbench_envs.make`."""

import json
import os

# The protocol's frame size (crates/core/src/protocol.rs FRAME_SIZE).
FRAME_SIZE = 256


def root():
    """The checkout holding envs/ and python/: COINBENCH_ROOT, else the one this package is in."""
    here = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    return os.environ.get("COINBENCH_ROOT", here)


def task_ids():
    envs = os.path.join(root(), "envs")
    return sorted(f[:-len(".json")] for f in os.listdir(envs) if f.endswith(".json"))


def load_spec(task):
    """The parsed spec envs/<task>.json."""
    path = os.path.join(root(), "envs", f"{task}.json")
    if not os.path.isfile(path):
        raise ValueError(f"unknown task `{task}`; valid tasks: {', '.join(task_ids())}")
    with open(path) as f:
        return json.load(f)


def render_settings(render="full", size=FRAME_SIZE):
    """The harness's RenderSettings as a dict: "full" (the simulators' own quality, the
    paper preset), "fast" (shadows, reflections and multisampling off: the smoke preset),
    or a dict as a checkpoint's config.json records it (`config["render"]`)."""
    if isinstance(render, dict):
        return render
    if render == "full":
        return {"width": size, "height": size, "shadows": True, "reflections": True,
                "shadow_size": None, "offsamples": None}
    if render == "fast":
        return {"width": size, "height": size, "shadows": False, "reflections": False,
                "shadow_size": None, "offsamples": 0}
    raise ValueError(f"render {render!r}: use 'full', 'fast' or a dict of render settings")


def make_env(task, render="full", size=FRAME_SIZE):
    """The env of `task` (an id such as "metaworld-drawer-open", or a parsed spec such as a
    checkpoint's `config["task"]`, which holds the horizon its preset ran), rendering
    `size`×`size` frames (`render`: "full", "fast", a dict, or None for state only).

        env = coinbench.make_env("metaworld-drawer-open")
        obs = env.reset(seed)   # {"pixels": uint8 H×W×3, "proprio": float32[P], "state": float64[S]}
        obs, reward, done, info = env.step(action)
    """
    import coinbench_envs  # imports mujoco: only when an env is wanted

    spec = task if isinstance(task, dict) else load_spec(task)
    return coinbench_envs.make(spec, None if render is None else render_settings(render, size))
