"""MetaWorld v3 (MT1) tasks, rendered from a corner camera turned upright.

Episode seeds pick the object and goal positions: the env's random reset vector is
drawn from its own seeded generator instead of MT1's fixed list of tasks, so that
seed `s + k` gives the same scene everywhere (demos, evaluation, tests).
"""

import numpy as np

from .common import TaskEnv


class Env(TaskEnv):
    def __init__(self, spec, render):
        super().__init__(spec, render)
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS

        name = spec["env_id"]
        if name not in ALL_V3_ENVIRONMENTS:
            raise KeyError(f"metaworld has no env {name!r}")
        self.env = ALL_V3_ENVIRONMENTS[name]()
        # What MT1's task objects would set, without MT1's fixed list of 50 goals:
        # goal in the observation (the scripted experts read it), and a random
        # reset vector drawn from the env's own seeded generator.
        self.env._partially_observable = False
        try:
            del self.env.sawyer_observation_space  # cached for the old observability
        except AttributeError:
            pass
        self.env._set_task_called = True
        self.env._freeze_rand_vec = False
        self.env.seeded_rand_vec = True
        self.env.max_path_length = max(self.env.max_path_length, self.horizon)
        self.model, self.data = self.env.model, self.env.data
        self._last_obs = None
        self._init_renderer(self.model)

    def _reset(self, seed):
        self.env.seed(seed)
        self._last_obs, _ = self.env.reset()

    def _step(self, action):
        self._last_obs, reward, terminated, _, info = self.env.step(action.astype(np.float32))
        return reward, bool(info.get("success", 0.0) > 0.5), terminated

    def _proprio(self):
        return self._last_obs[: self.proprio_dim]

    def _state(self):
        return self._last_obs

    def physics_state(self):
        return np.concatenate([self.data.qpos, self.data.qvel]).astype(np.float64)


def scripted_policy(env_id):
    """The MetaWorld package's own scripted expert for `env_id` (acts on the state vector)."""
    from metaworld import policies

    camel = "".join(part.capitalize() for part in env_id.replace("-v3", "").split("-"))
    cls = getattr(policies, f"Sawyer{camel}V3Policy", None)
    if cls is None:
        raise ValueError(f"metaworld ships no scripted policy for {env_id}")
    return cls()
