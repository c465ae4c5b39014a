"""Adroit hand tasks (gymnasium-robotics), rendered from `vil_camera`."""

import warnings

import numpy as np

from .common import TaskEnv


class Env(TaskEnv):
    def __init__(self, spec, render):
        super().__init__(spec, render)
        # gymnasium-robotics prints (to stderr, in every worker) a notice about reward
        # changes of the *Dense* variants, which this harness does not use; the notice
        # comes from farama_notifications' table, so its entry is dropped before import.
        warnings.filterwarnings("ignore", message=".*reward functions were updated.*")
        try:
            import farama_notifications

            farama_notifications.notifications.pop("gymnasium_robotics", None)
        except ImportError:
            pass
        import gymnasium as gym
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        # The adapter enforces the protocol's horizon itself, so gymnasium's own
        # time limit (200 steps) must not end an episode first.
        self.env = gym.make(spec["env_id"], max_episode_steps=10**6).unwrapped
        self.model, self.data = self.env.model, self.env.data
        self._last_obs = None
        self._init_renderer(self.model)

    def _reset(self, seed):
        self._last_obs, _ = self.env.reset(seed=seed)

    def _step(self, action):
        self._last_obs, reward, terminated, _, info = self.env.step(action.astype(np.float32))
        return reward, bool(info.get("success", False)), terminated

    def _proprio(self):
        return self.data.qpos[: self.proprio_dim]

    def _state(self):
        return self._last_obs

    def physics_state(self):
        return np.concatenate([self.data.qpos, self.data.qvel]).astype(np.float64)
