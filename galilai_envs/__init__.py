"""Gymnasium environments with intervenable causal factors.

Importing the package registers the ``GalilAI/*`` ids::

    import gymnasium as gym
    import galilai_envs  # noqa: F401

    env = gym.make("GalilAI/Hopper-v0", do={"gravity": -19.6})
"""

from __future__ import annotations

import gymnasium as gym

from galilai_envs.distribution import LazyEnvs, TaskDistribution
from galilai_envs.factors import CausalFactorsMixin, FactorSpec, factor_table
from galilai_envs.locomotion import CausalHalfCheetahEnv, CausalHopperEnv, CausalWalker2dEnv
from galilai_envs.robots import (
    ROBOTS, CausalAntEnv, CausalHumanoidEnv, CausalHumanoidStandupEnv, CausalInvertedDoublePendulumEnv,
    CausalInvertedPendulumEnv, CausalPusherEnv, CausalReacherEnv, CausalSwimmerEnv,
)
from galilai_envs.wrappers import CheckedReset, ScheduledIntervention

__all__ = [
    "CausalFactorsMixin", "FactorSpec", "factor_table", "ENV_IDS", "TaskDistribution", "LazyEnvs",
    "CausalHopperEnv", "CausalWalker2dEnv", "CausalHalfCheetahEnv", "ScheduledIntervention", "CheckedReset",
    "ROBOTS", "CausalAntEnv", "CausalHumanoidEnv", "CausalHumanoidStandupEnv", "CausalSwimmerEnv", "CausalReacherEnv",
    "CausalPusherEnv", "CausalInvertedPendulumEnv", "CausalInvertedDoublePendulumEnv",
]
__version__ = "0.1.0"

#: Registered id -> (entry point, max episode steps), the same limits as the base envs. Entry
#: points are strings, loaded by ``gym.make``: importing this package imports neither pybullet nor
#: gymnasium_robotics (the optional ``manipulation`` extra), and a missing one is named on ``gym.make``.
_REGISTRY = {
    "GalilAI/Hopper-v0": ("galilai_envs.locomotion:CausalHopperEnv", 1000),
    "GalilAI/Walker2d-v0": ("galilai_envs.locomotion:CausalWalker2dEnv", 1000),
    "GalilAI/HalfCheetah-v0": ("galilai_envs.locomotion:CausalHalfCheetahEnv", 1000),
    **{robot.env_id: (f"galilai_envs.robots:Causal{name}Env", robot.steps) for name, robot in ROBOTS.items()},
    "GalilAI/TriFingerPush-v0": ("galilai_envs.trifinger_engines:make_trifinger_push", 250),  # 10 s at 25 Hz
    "GalilAI/FetchPush-v0": ("galilai_envs.fetch:CausalFetchPushEnv", 50),  # as FetchPush-v4
}
ENV_IDS = tuple(_REGISTRY)
#: Outermost on every id (``gym.make`` applies a spec's additional wrappers last): reset options
#: are checked before ``TimeLimit`` and the others record a reset (see :class:`CheckedReset`).
_CHECKED_RESET = gym.envs.registration.WrapperSpec("CheckedReset", "galilai_envs.wrappers:CheckedReset", {})

for _id, (_entry, _steps) in _REGISTRY.items():
    if _id not in gym.registry:  # re-importing (e.g. in a subprocess) must not warn
        gym.register(id=_id, entry_point=_entry, max_episode_steps=_steps, additional_wrappers=(_CHECKED_RESET,))
