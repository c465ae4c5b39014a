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

    Each observation's `pixels` is the caller's to keep: the harness's adapters render
    into one buffer per env (its Rust side reads that buffer in place), which a list of
    frames taken straight from them would find overwritten by the next step.
    """
    # Before the simulator: the EGL renderer (Mesa's llvmpipe here) and Triton, which
    # PyTorch's optimisers import through torch._dynamo, each bring their own LLVM, and
    # Triton's segfaults while it loads if Mesa's came first (seen with dm-control:
    # `torch.optim.Adam(...)` after a reacher env was made).
    import torch._dynamo  # noqa: F401
    import coinbench_envs  # imports mujoco: only when an env is wanted

    spec = task if isinstance(task, dict) else load_spec(task)
    return _OwnFrames(coinbench_envs.make(spec, None if render is None else render_settings(render, size)))


class _OwnFrames:
    """An adapter whose observations hold a copy of the rendered frame; anything else
    (`horizon`, `physics_state()`, `close()`, …) is the adapter's own."""

    def __init__(self, env):
        self._env = env

    def __getattr__(self, name):
        return getattr(self._env, name)

    @staticmethod
    def _own(obs):
        if obs.get("pixels") is not None:
            obs = dict(obs, pixels=obs["pixels"].copy())
        return obs

    def reset(self, seed):
        return self._own(self._env.reset(seed))

    def step(self, action):
        obs, *rest = self._env.step(action)
        return (self._own(obs), *rest)
