"""TriFinger's force-controlled pushes as experiments: the MuJoCo backend, run closed loop.

``backend="mujoco-push"`` makes a detector's experiments pushes instead of open-loop torques: a
plan's pieces are pushes (direction, force, height; :mod:`galilai_envs.trifinger_pushes`), and
each copy runs the push controller on what its own sensors show. Searches, views, calibration
and saves are the MuJoCo backend's: only what a plan means changes. For TriFinger on the MuJoCo
engine only (``gym.make("GalilAI/TriFingerPush-v0", engine="mujoco")``).
"""

from __future__ import annotations

from collections.abc import Sequence
import gymnasium as gym
import numpy as np

from galilai_detect.backends.base import Trajectories
from galilai_detect.backends.mujoco_backend import MujocoBackend, MujocoCopy

__all__ = ["TriFingerPushBackend", "PUSH_FRAMES"]

#: Env steps of one push (behind the cube, down, push: 3.96 s, half of the paper's 198-step
#: experiment). Shorter pushes reach small cubes too late: with 33 steps a push moved a 0.5 kg cube
#: 28 mm at 47 mm and 104 mm at 87 mm (99 steps: 71 and 88 mm), and caught 7 of 15 shifted masses
#: where 99-step pushes caught 11 and 14 (``benchmarks/trifinger_push_study.py``).
PUSH_FRAMES = 99


def _is_trifinger_mujoco(env: gym.Env) -> bool:
    from galilai_envs.trifinger_mujoco import CausalTriFingerPushMujocoEnv

    return isinstance(env.unwrapped, CausalTriFingerPushMujocoEnv)


class TriFingerPushBackend(MujocoBackend):
    """Force-controlled pushes in MuJoCo copies of TriFinger (see the module docstring).

    Actions are pushes, ``(plans, steps, 3)``: direction (rad), force (N), height (m), within
    :attr:`action_bounds`. A push starts (behind, down, push) every :data:`PUSH_FRAMES` steps with
    the row of its first step: TriFinger's default plans (6 pieces of 33 steps) are two pushes,
    of their first and fourth pieces; ``CEMConfig(n_actions=2, hold=99)`` searches only what is used.
    """

    name = "mujoco-push"

    def __init__(self, copies: Sequence[MujocoCopy], n_workers: int | None = None) -> None:
        super().__init__(copies, n_workers)
        from galilai_envs.trifinger_pushes import PUSH_HIGH, PUSH_LOW, TriFingerPushes

        self._low, self._high = PUSH_LOW.copy(), PUSH_HIGH.copy()
        self._policy = TriFingerPushes().mujoco_policy(self.copies[0].model, PUSH_FRAMES)

    @classmethod
    def supports(cls, env: gym.Env) -> bool:
        return MujocoBackend.supports(env) and _is_trifinger_mujoco(env)

    @classmethod
    def prefers(cls, env: gym.Env) -> bool:
        return False  # asked for by name: open-loop torques stay every env's default

    @staticmethod
    def signature(copy_: MujocoCopy) -> tuple:
        return ("mujoco-push", *MujocoBackend.signature(copy_)[1:])

    @property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self._low, self._high

    def rollout(self, actions: np.ndarray) -> Trajectories:
        actions = np.asarray(actions, dtype=np.float64)
        if actions.ndim != 3 or actions.shape[2] != len(self._low) or not np.isfinite(actions).all():
            raise ValueError(f"pushes must be finite, (plans, steps, {len(self._low)}), got shape {actions.shape}")
        starts = np.arange(actions.shape[1]) // PUSH_FRAMES * PUSH_FRAMES  # each push keeps its first row
        return self.rollout_closed_loop(self._policy, np.clip(actions[:, starts], self._low, self._high))
