"""Reading CortexBench demonstration pickles for `coinbench demos import`.

A CortexBench pickle is a list of path dicts, one per episode:
  images        T x H x W x 3 uint8
  actions       T x A
  rewards       T
  observations  T x S (the task's full state vector)
  env_infos     a dict of per-step arrays (or a list of per-step dicts), carrying the
                suite's proprio under CortexBench's `proprio_key` (Adroit: 'proprio',
                MetaWorld: 'gripper_proprio'; older Adroit pickles: 'qp') and success flags
                ('goal_achieved' for Adroit, 'success' for MetaWorld) where the suite has them.

This module only converts one path at a time into contiguous numpy arrays of fixed
dtypes; the store itself (cropping, checks, checksums) is written by the Rust side.
"""

import pickle

import numpy as np

SUCCESS_KEYS = ("success", "goal_achieved")


def load_paths(path):
    """The list of path dicts in the pickle at `path`."""
    with open(path, "rb") as f:
        paths = pickle.load(f)
    if isinstance(paths, dict) and "paths" in paths:
        paths = paths["paths"]
    if not isinstance(paths, (list, tuple)):
        raise ValueError(
            f"{path}: expected a list of path dicts (CortexBench layout), got {type(paths).__name__}"
        )
    return list(paths)


def _env_info(path, key, steps):
    """`env_infos[key]` as an array with one row per step, or None when absent."""
    infos = path.get("env_infos")
    if infos is None:
        return None
    if isinstance(infos, dict):
        if key not in infos:
            return None
        values = np.asarray(infos[key])
    else:
        if not infos or key not in infos[0]:
            return None
        values = np.stack([np.asarray(step[key]) for step in infos])
    if len(values) != steps:
        raise ValueError(f"env_infos['{key}'] has {len(values)} rows for {steps} steps")
    return values


def _proprio(path, sources, proprio_dim, observations, steps, index):
    """The first of `sources` ((kind, key) pairs) the path holds, cut to `proprio_dim`
    columns, and a description of where it came from."""
    tried = []
    for kind, key in sources:
        if kind == "none":
            return np.zeros((steps, 0), dtype=np.float32), "none"
        if kind == "env_info":
            source, where = _env_info(path, key, steps), f"env_infos['{key}']"
        elif kind == "observations":
            source, where = observations, "observations"
        else:
            raise ValueError(f"unknown proprio source {kind!r}")
        if source is None:
            tried.append(where)
            continue
        source = np.asarray(source).reshape(steps, -1)
        if source.shape[1] < proprio_dim:
            raise ValueError(f"path {index}: {where} has {source.shape[1]} columns, need {proprio_dim}")
        return np.ascontiguousarray(source[:, :proprio_dim], dtype=np.float32), where
    raise KeyError(f"path {index} has no proprio: tried {', '.join(tried)}")


def episode_arrays(path, proprio_sources, proprio_dim, index):
    """One path dict as contiguous arrays: images u8, actions/proprio/rewards f32,
    success bool (per step), init_state (a list of floats) and where the proprio came from."""
    for key in ("images", "actions", "rewards", "observations"):
        if key not in path:
            raise KeyError(f"path {index} has no '{key}' (keys: {sorted(path)})")
    images = np.ascontiguousarray(path["images"], dtype=np.uint8)
    steps = len(images)
    actions = np.ascontiguousarray(path["actions"], dtype=np.float32).reshape(steps, -1)
    rewards = np.ascontiguousarray(path["rewards"], dtype=np.float32).reshape(steps)
    observations = np.asarray(path["observations"], dtype=np.float64).reshape(steps, -1)
    proprio, proprio_source = _proprio(path, proprio_sources, proprio_dim, observations, steps, index)

    success = np.zeros(steps, dtype=bool)
    for key in SUCCESS_KEYS:
        flags = _env_info(path, key, steps)
        if flags is not None:
            success = np.ascontiguousarray(np.asarray(flags).reshape(steps) != 0)
            break

    return {
        "images": images,
        "actions": actions,
        "proprio": proprio,
        "rewards": rewards,
        "success": success,
        "init_state": [float(v) for v in observations[0]],
        "proprio_source": proprio_source,
    }
