"""DeepMind Control suite tasks, rendered from camera 0, with action repeat."""

import numpy as np

from .common import TaskEnv


class Env(TaskEnv):
    def __init__(self, spec, render):
        super().__init__(spec, render)
        from dm_control import suite

        domain, task = spec["env_id"].split("-", 1)
        self.env = suite.load(domain, task)
        self.action_repeat = int(spec["action_repeat"])
        physics = self.env.physics
        self.model, self.data = physics.model.ptr, physics.data.ptr
        self._last_ts = None
        self._init_renderer(self.model)

    def _reset(self, seed):
        # The task draws its initial state from its own RandomState; reseeding it
        # per episode makes episode `seed` reproducible without reloading the env.
        self.env.task._random = np.random.RandomState(seed)
        self._last_ts = self.env.reset()

    def _step(self, action):
        total = 0.0
        for _ in range(self.action_repeat):
            self._last_ts = self.env.step(action)
            total += float(self._last_ts.reward or 0.0)
            if self._last_ts.last():
                break
        # The suite's tasks end only by their time limit, where the discount stays 1:
        # that is the horizon, not a termination (the value after it is not zero).
        terminated = self._last_ts.last() and self._last_ts.discount == 0.0
        return total, False, terminated

    def _proprio(self):
        return np.zeros(0, dtype=np.float32)

    def _state(self):
        return np.concatenate([np.asarray(v, dtype=np.float64).reshape(-1) for v in self._last_ts.observation.values()])

    def physics_state(self):
        return np.asarray(self.env.physics.get_state(), dtype=np.float64)
