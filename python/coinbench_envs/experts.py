"""Experts that make the demonstrations: each acts on the task's full state vector.

    expert = make(spec)             # None where the harness has no expert for the task
    action = expert.act(state)      # float32[action_dim] in the task's action range
"""

import warnings

import numpy as np


class MetaWorldScripted:
    """The metaworld package's own scripted policy for the task."""

    name = "metaworld-scripted"

    def __init__(self, spec):
        from .metaworld_tasks import scripted_policy

        # The scripted policies warn that their gains exceed the action range; the env
        # clips, and so does `act`.
        warnings.filterwarnings("ignore", message=".*Constant\\(s\\) may be too high.*")
        self.policy = scripted_policy(spec["env_id"])

    def act(self, state):
        action = self.policy.get_action(np.asarray(state, dtype=np.float64))
        return np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)


EXPERTS = {"metaworld-scripted": MetaWorldScripted}


def make(spec):
    cls = EXPERTS.get(spec["expert"])
    return None if cls is None else cls(spec)


def act_all(experts, states):
    """One action per (expert, state) pair, as a list of float lists (one call from Rust)."""
    return [expert.act(state).tolist() for expert, state in zip(experts, states)]
