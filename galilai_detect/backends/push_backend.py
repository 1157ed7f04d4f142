"""TriFinger's force-controlled pushes as experiments: the MuJoCo backend or a step loop, run closed loop.

``backend="mujoco-push"`` (TriFinger on the MuJoCo engine) and ``backend="pybullet-push"`` (on
the pybullet engine, or any TriFinger env, stepped in Python in worker processes) make a
detector's experiments pushes instead of open-loop torques: a plan's pieces are pushes
(direction, force, height; :mod:`galilai_envs.trifinger_pushes`), and each copy runs the push
controller on what its own sensors show. Searches, views, calibration and saves are those of the backend underneath: only
what a plan means changes.
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np

from galilai_detect.backends.base import ClosedLoopPolicy, Trajectories
from galilai_detect.backends.mujoco_backend import MujocoBackend, MujocoCopy
from galilai_detect.backends.process_pool import PickledCopy, ProcessPoolBackend

__all__ = ["TriFingerPushBackend", "PybulletPushBackend", "PUSH_FRAMES"]

#: Env steps of one push (behind the cube, down, push: 3.96 s, half of the paper's 198-step
#: experiment). Shorter pushes reach small cubes too late: with 33 steps a push moved a 0.5 kg cube
#: 28 mm at 47 mm and 104 mm at 87 mm (99 steps: 71 and 88 mm), and caught 7 of 15 shifted masses
#: where 99-step pushes caught 11 and 14 (``benchmarks/trifinger_push_study.py``).
PUSH_FRAMES = 99


def _is_trifinger(env: gym.Env, engine: str | None = None) -> bool:
    base = type(env.unwrapped)
    names = {"mujoco": ("CausalTriFingerPushMujocoEnv",), "pybullet": ("CausalTriFingerPushEnv",)}
    wanted = names[engine] if engine else sum(names.values(), ())
    return base.__module__.startswith("galilai_envs.trifinger") and base.__name__ in wanted


class _Pushes:
    """What both push backends share: push bounds, and a push keeping its first row's parameters."""

    _low: np.ndarray
    _high: np.ndarray
    _policy: ClosedLoopPolicy

    def _pushes(self) -> None:
        from galilai_envs.trifinger_pushes import PUSH_HIGH, PUSH_LOW

        self._low, self._high = PUSH_LOW.copy(), PUSH_HIGH.copy()

    @property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self._low, self._high

    def rollout(self, actions: np.ndarray) -> Trajectories:
        actions = np.asarray(actions, dtype=np.float64)
        if actions.ndim != 3 or actions.shape[2] != len(self._low) or not np.isfinite(actions).all():
            raise ValueError(f"pushes must be finite, (plans, steps, {len(self._low)}), got shape {actions.shape}")
        starts = np.arange(actions.shape[1]) // PUSH_FRAMES * PUSH_FRAMES  # each push keeps its first row
        return self.rollout_closed_loop(self._policy, np.clip(actions[:, starts], self._low, self._high))  # type: ignore[attr-defined]


class TriFingerPushBackend(_Pushes, MujocoBackend):
    """Force-controlled pushes in MuJoCo copies of TriFinger (see the module docstring).

    Actions are pushes, ``(plans, steps, 3)``: direction (rad), force (N), height (m), within
    :attr:`action_bounds`. A push starts (behind, down, push) every :data:`PUSH_FRAMES` steps with
    the row of its first step: TriFinger's default plans (6 pieces of 33 steps) are two pushes,
    of their first and fourth pieces; ``CEMConfig(n_actions=2, hold=99)`` searches only what is used.
    """

    name = "mujoco-push"

    def __init__(self, copies: Sequence[MujocoCopy], n_workers: int | None = None) -> None:
        super().__init__(copies, n_workers)
        from galilai_envs.trifinger_pushes import TriFingerPushes

        self._pushes()
        self._policy = TriFingerPushes().mujoco_policy(self.copies[0].model, PUSH_FRAMES)

    @classmethod
    def supports(cls, env: gym.Env) -> bool:
        return MujocoBackend.supports(env) and _is_trifinger(env, "mujoco")

    @classmethod
    def prefers(cls, env: gym.Env) -> bool:
        return False  # backend_for's own pick stays open-loop torques; GalilAI's calibrated verdict asks for pushes

    @staticmethod
    def signature(copy_: MujocoCopy) -> tuple:
        return ("mujoco-push", *MujocoBackend.signature(copy_)[1:])


class PybulletPushBackend(_Pushes, ProcessPoolBackend):
    """The same pushes in copies of a TriFinger env stepped in Python (its own observations), for
    the pybullet engine, whose envs only a step loop runs: the plans are split over ``n_workers``
    processes as :class:`~galilai_detect.backends.process_pool.ProcessPoolBackend` splits them."""

    name = "pybullet-push"

    def __init__(self, copies: Sequence[PickledCopy], n_workers: int | None = None) -> None:
        super().__init__(copies, n_workers)
        from galilai_envs.trifinger_pushes import TriFingerPushes

        self._pushes()
        self._policy = TriFingerPushes().observation_policy(PUSH_FRAMES)

    @classmethod
    def supports(cls, env: gym.Env) -> bool:
        return ProcessPoolBackend.supports(env) and _is_trifinger(env)

    @classmethod
    def prefers(cls, env: gym.Env) -> bool:
        return False

    @staticmethod
    def signature(copy_: PickledCopy) -> tuple:
        return ("pybullet-push", *ProcessPoolBackend.signature(copy_)[1:])
