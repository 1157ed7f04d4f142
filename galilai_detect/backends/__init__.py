"""Experiment backends: batched open-loop rollouts over copies of environments.

:func:`backend_for` picks the fastest backend that can run an env: ``mujoco.rollout`` for
Gymnasium MuJoCo envs whose action is the actuator control, a pool of worker processes for
pybullet envs, a Python step loop otherwise (``backend="process"`` parallelises any picklable env).
``backend="mujoco-push"`` and ``"pybullet-push"`` run TriFinger's closed-loop force pushes instead of
open-loop torques (:func:`push_backend_for` names the one for an env: GalilAI's calibrated verdict
picks it by default).
"""

from __future__ import annotations

import gymnasium as gym

from galilai_detect.backends.base import ClosedLoopPolicy, ExperimentBackend, Trajectories
from galilai_detect.backends.mujoco_backend import MujocoBackend, MujocoCopy
from galilai_detect.backends.process_pool import PickledCopy, ProcessPoolBackend
from galilai_detect.backends.push_backend import PybulletPushBackend, TriFingerPushBackend
from galilai_detect.backends.step_loop import StepLoopBackend

__all__ = ["ExperimentBackend", "Trajectories", "ClosedLoopPolicy", "MujocoBackend", "MujocoCopy", "StepLoopBackend",
           "PickledCopy", "ProcessPoolBackend", "TriFingerPushBackend", "PybulletPushBackend", "BACKENDS", "backend_for", "check_backend_name",
           "push_backend_for"]

#: By name, in order of preference.
BACKENDS: dict[str, type[ExperimentBackend]] = {
    MujocoBackend.name: MujocoBackend,
    ProcessPoolBackend.name: ProcessPoolBackend,
    StepLoopBackend.name: StepLoopBackend,
    TriFingerPushBackend.name: TriFingerPushBackend,  # asked for by name only
    PybulletPushBackend.name: PybulletPushBackend,  # asked for by name only
}


def check_backend_name(name: object) -> str | None:
    """``name`` checked against :data:`BACKENDS` (``None``: pick per env); ``ValueError`` if unknown."""
    if name is None:
        return None
    if not isinstance(name, str) or name not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}; known: {sorted(BACKENDS)}")
    return name


def backend_for(env: gym.Env, name: str | None = None) -> type[ExperimentBackend]:
    """The backend class to run ``env`` with (``name`` forces one)."""
    name = check_backend_name(name)
    if name is not None:
        if not BACKENDS[name].supports(env):
            raise ValueError(f"backend {name!r} cannot run {type(env.unwrapped).__name__}")
        return BACKENDS[name]
    for cls in BACKENDS.values():
        if cls.prefers(env):
            return cls
    raise ValueError(f"no experiment backend can run {type(env.unwrapped).__name__} "
                     "(experiments need a continuous Box action space)")


def push_backend_for(env: gym.Env) -> str | None:
    """The name of the push backend that runs ``env`` (``"mujoco-push"`` for TriFinger on the
    MuJoCo engine, ``"pybullet-push"`` on pybullet), or ``None`` for an env without pushes."""
    for cls in (TriFingerPushBackend, PybulletPushBackend):  # MuJoCo's first: the stepped one runs either engine
        if cls.supports(env):
            return cls.name
    return None
