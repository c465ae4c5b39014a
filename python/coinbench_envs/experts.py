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




class ReacherScripted:
    """dm-control reacher: inverse kinematics of the two-link arm to the target, then PD.

    State (dm-control's observation, flattened): joint angles q (2), target − finger (2),
    joint velocities (2). Both links are 0.12 long (reacher.xml); the motors are weak
    (gear 0.05), so the gains saturate far from the goal and settle near it.
    """

    name = "reacher-scripted"
    LINK = 0.12
    KP, KD = 20.0, 2.0

    def __init__(self, spec):
        self.spec = spec

    def act(self, state):
        q, to_target, dq = state[0:2], state[2:4], state[4:6]
        l = self.LINK
        finger = np.array([l * np.cos(q[0]) + l * np.cos(q[0] + q[1]), l * np.sin(q[0]) + l * np.sin(q[0] + q[1])])
        target = finger + to_target
        r2 = float(target @ target)
        cos_q2 = np.clip((r2 - 2 * l * l) / (2 * l * l), -1.0, 1.0)
        # Of the two elbow solutions, the one nearer the current wrist angle.
        candidates = [np.arccos(cos_q2), -np.arccos(cos_q2)]
        q2 = min(candidates, key=lambda c: abs(_wrap(c - q[1])))
        q1 = np.arctan2(target[1], target[0]) - np.arctan2(l * np.sin(q2), l + l * np.cos(q2))
        error = np.array([_wrap(q1 - q[0]), _wrap(q2 - q[1])])
        return np.clip(self.KP * error - self.KD * dq, -1.0, 1.0).astype(np.float32)


def _wrap(angle):
    return (angle + np.pi) % (2 * np.pi) - np.pi


EXPERTS = {"metaworld-scripted": MetaWorldScripted, "reacher-scripted": ReacherScripted}


def make(spec):
    cls = EXPERTS.get(spec["expert"])
    return None if cls is None else cls(spec)


def act_all(experts, states):
    """One action per (expert, state) pair, as a list of float lists (one call from Rust)."""
    return [expert.act(np.asarray(state)).tolist() for expert, state in zip(experts, states)]
