"""Experiment backends: batched open-loop rollouts over copies of environments.

:func:`backend_for` picks the fastest backend that can run an env: ``mujoco.rollout`` for
Gymnasium MuJoCo envs whose action is the actuator control, a pool of worker processes for
pybullet envs, a Python step loop otherwise (``backend="process"`` parallelises any picklable env).
"""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym

from galilai_detect.backends.base import ExperimentBackend, Trajectories
from galilai_detect.backends.mujoco_backend import MujocoBackend, MujocoCopy
from galilai_detect.backends.process_pool import PickledCopy, ProcessPoolBackend
from galilai_detect.backends.step_loop import StepLoopBackend

__all__ = ["ExperimentBackend", "Trajectories", "MujocoBackend", "MujocoCopy", "StepLoopBackend",
           "PickledCopy", "ProcessPoolBackend", "BACKENDS", "backend_for", "check_backend_name"]

#: By name, in order of preference.
BACKENDS: dict[str, type[ExperimentBackend]] = {
    MujocoBackend.name: MujocoBackend,
    ProcessPoolBackend.name: ProcessPoolBackend,
    StepLoopBackend.name: StepLoopBackend,
}
#: Names of earlier releases (0.1 called the process pool "pybullet" when it ran pybullet envs).
_OLD_NAMES = {"pybullet": ProcessPoolBackend.name}


def check_backend_name(name: object) -> str | None:
    """The backend's current name for ``name`` (``None``: pick per env); ``ValueError`` if unknown."""
    if name is None:
        return None
    if not isinstance(name, str) or _OLD_NAMES.get(name, name) not in BACKENDS:
        raise ValueError(f"unknown backend {name!r}; known: {sorted(BACKENDS)}")
    return _OLD_NAMES.get(name, name)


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


def __getattr__(name: str) -> Any:
    if name == "PybulletBackend":  # 0.1's name of the process pool picked for pybullet envs
        warnings.warn("PybulletBackend is now ProcessPoolBackend (the same class); the old name goes away in "
                      "galilai 0.3", DeprecationWarning, stacklevel=2)
        return ProcessPoolBackend
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
