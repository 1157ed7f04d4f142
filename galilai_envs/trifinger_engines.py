"""``GalilAI/TriFingerPush-v0`` on either engine: ``gym.make(..., engine="pybullet" | "mujoco")``.

The registration's entry point. It imports the chosen engine's module only when an env is built,
so the MuJoCo engine needs no pybullet, and reading the factor table (``factor_specs``) needs
neither.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym

from galilai_envs.factors import FactorSpec
from galilai_envs.trifinger_factors import TRIFINGER_FACTORS

__all__ = ["ENGINES", "make_trifinger_push"]

#: The engines, the default (the paper-faithful reference, after CausalWorld) first.
ENGINES = ("pybullet", "mujoco")


def make_trifinger_push(engine: str = "pybullet", **kwargs: Any) -> gym.Env:
    """The TriFinger push env on ``engine``; ``kwargs`` go to its class (``do``, ``randomize``, ...).

    Both engines take the same arguments and share one factor table, task and spaces:
    :class:`~galilai_envs.trifinger.CausalTriFingerPushEnv` (pybullet) and
    :class:`~galilai_envs.trifinger_mujoco.CausalTriFingerPushMujocoEnv` (MuJoCo).

    Raises:
        ValueError: ``engine`` is not one of :data:`ENGINES`.
    """
    if engine == "pybullet":
        from galilai_envs.trifinger import CausalTriFingerPushEnv
        return CausalTriFingerPushEnv(**kwargs)
    if engine == "mujoco":
        from galilai_envs.trifinger_mujoco import CausalTriFingerPushMujocoEnv
        return CausalTriFingerPushMujocoEnv(**kwargs)
    raise ValueError(f"engine must be one of {list(ENGINES)}, got {engine!r}")


#: Read by :func:`~galilai_envs.factors.env_factor_specs` from the entry point, as from an env class.
make_trifinger_push.factor_specs: Mapping[str, FactorSpec] = TRIFINGER_FACTORS  # type: ignore[attr-defined]
#: The class each engine builds, for tables of the registered envs.
make_trifinger_push.env_class_names: Mapping[str, str] = {  # type: ignore[attr-defined]
    "pybullet": "CausalTriFingerPushEnv", "mujoco": "CausalTriFingerPushMujocoEnv"}
