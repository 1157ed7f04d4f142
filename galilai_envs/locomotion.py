"""MuJoCo locomotion envs (Gymnasium's v5 Hopper, Walker2d, HalfCheetah) with causal factors."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from types import MappingProxyType
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv
from gymnasium.envs.mujoco.hopper_v5 import HopperEnv
from gymnasium.envs.mujoco.walker2d_v5 import Walker2dEnv

from galilai_envs.factors import FactorSpec, factor_table, intervention_table
from galilai_envs.mujoco_env import EXPERIMENT_KEYFRAME, MujocoFactorsMixin
from galilai_envs.mujoco_factors import (
    LOCOMOTION_FACTORS, SCALE_KINDS, FactorTarget, MujocoFactorWriter, element_plural, model_names,
)

__all__ = ["CausalMujocoMixin", "check_nominals", "CausalHopperEnv", "CausalWalker2dEnv", "CausalHalfCheetahEnv"]


class CausalMujocoMixin(MujocoFactorsMixin):
    """Causal factors for a Gymnasium ``MujocoEnv``: writes them into ``self.model``.

    Put it before the env class in the bases; ``do`` and ``randomize`` are its constructor's own
    arguments, the others go to the env's. Stepping is the base env's own ``step``: interventions
    cost nothing per step. A subclass sets ``factor_specs`` (default: the seven locomotion
    factors), ``factor_targets`` for factors whose name does not say where they are written
    (:class:`~galilai_envs.mujoco_factors.FactorTarget`), and ``experiment_qpos`` for a robot
    whose experiments should not start from ``qpos0``.
    """

    factor_specs = LOCOMOTION_FACTORS
    #: Factor name -> where it is written, for names :meth:`FactorTarget.of` cannot place.
    factor_targets: ClassVar[Mapping[str, FactorTarget]] = MappingProxyType({})
    #: ``model -> qpos`` of the keyframe :data:`~galilai_envs.mujoco_env.EXPERIMENT_KEYFRAME` the
    #: env's model gets (where the MuJoCo backend starts every experiment); ``None``: no keyframe
    #: (experiments start from ``qpos0``, at rest) unless the model's XML has one.
    experiment_qpos: ClassVar[Callable[[mujoco.MjModel], np.ndarray] | None] = None

    def __init__(self, do: Mapping[str, float] | None = None,
                 randomize: Mapping[str, tuple[float, float]] | None = None, **kwargs: Any) -> None:
        super().__init__(**kwargs)  # the base env's constructor: next in the MRO
        gym.utils.EzPickle.__init__(self, do=do, randomize=randomize, **kwargs)  # pickles rebuild from these
        self._writer = MujocoFactorWriter(self.model, self.factor_specs, self.factor_targets)
        check_nominals(self._writer, self.model, self.factor_specs)
        self._init_factors(do, randomize)

    def _spec(self, name: object) -> FactorSpec:
        try:
            return super()._spec(name)
        except ValueError as err:
            kind = name.partition(":")[0] if isinstance(name, str) and ":" in name else None
            if kind not in SCALE_KINDS:
                raise
            element = SCALE_KINDS[kind]
            raise ValueError(f"{err}. A factor on a named element is declared when the env class is made "
                             f"(galilai_envs.custom.causal_mujoco_env(..., factors=[..., {name!r}])); this model's "
                             f"{element_plural(element)}: {[n for n in model_names(self.model, element) if n]}") from None

    def _initialize_simulation(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        """The base env's model, with the experiment keyframe added if the class gives one."""
        model, data = super()._initialize_simulation()  # type: ignore[misc]
        make_qpos = type(self).experiment_qpos
        if make_qpos is None or EXPERIMENT_KEYFRAME in [model.key(k).name for k in range(model.nkey)]:
            return model, data
        # A keyframe cannot be added to a compiled model: the same XML is compiled again with it.
        spec = mujoco.MjSpec.from_file(self.fullpath)  # type: ignore[attr-defined]
        spec.add_key(name=EXPERIMENT_KEYFRAME, qpos=np.asarray(make_qpos(model), np.float64).tolist())
        keyed = spec.compile()
        keyed.vis.global_.offwidth = model.vis.global_.offwidth
        keyed.vis.global_.offheight = model.vis.global_.offheight
        return keyed, mujoco.MjData(keyed)


def check_nominals(writer: MujocoFactorWriter, model: mujoco.MjModel, specs: Mapping[str, FactorSpec]) -> None:
    """Raise ``ValueError`` unless every factor reads back from the compiled ``model`` as its nominal
    value: with no intervention, the env must be its base env (a model without gravity cannot have
    ``gravity``'s nominal -9.81)."""
    read = writer.read(model)
    for name, spec in specs.items():
        if read[name] != spec.nominal:
            raise ValueError(f"factor {name!r}: its nominal is {spec.nominal:g}, the model's value is {read[name]:g}; "
                             f"give it a FactorSpec with nominal {read[name]:g} (dataclasses.replace(spec, nominal=...))")


def refusals_and_arguments(base: str) -> str:
    """The docstring sections every causal MuJoCo env shares: what it refuses, and its arguments
    (the base env ``base``'s own passed through)."""
    return f"""Unknown factors or option keys, values out of bounds, NaN or infinity and wrong types raise
`ValueError` and leave the env as it was.

## Arguments

| argument | default | meaning |
|---|---|---|
| `do` | `None` | factor values set at construction |
| `randomize` | `None` | factor name -> `(low, high)` range drawn at every reset |
| `**kwargs` | | passed to `{base}` |"""


def _docstring(name: str, base: str, summary: str) -> str:
    return f"""## Description

{summary} It is Gymnasium's `{base}` with intervenable causal factors: every keyword argument of
`{base}` keeps working, and with no intervention the env steps exactly like `{base}` (same
observations and rewards for the same seed and actions).

## Action and observation spaces, rewards, termination

Those of `{base}`, unchanged. The causal factors are never part of the observation. An action
holding NaN or infinity raises `ValueError` and leaves the env as it was (MuJoCo itself would
restart the episode). `structure_id` names the robot (a hash of its model's bodies, joints and
actuators; no factor changes it).

## Causal factors

{factor_table(LOCOMOTION_FACTORS)}

Scale factors apply to the nominal (compiled) model, never compounding; masses and inertias
scale together and MuJoCo's derived constants are recomputed (`mj_setConst`). `wind` uses
MuJoCo's fluid model with air's density and viscosity while it is non-zero (the base env has no
air, so `wind=0` is exactly the base physics). `gravity_x` is what the GalilAI paper's MuJoCo
experiments called wind.

## Interventions

{intervention_table(f"GalilAI/{name}-v0", '"gravity": -19.6', '"mass": 1.5', '"mass": (0.2, 2.0)')}

{refusals_and_arguments(base)}

## Version history

* v0: initial release, on Gymnasium's v5 MuJoCo envs.
"""


class CausalHopperEnv(CausalMujocoMixin, HopperEnv):
    __doc__ = _docstring("Hopper", "Hopper-v5", "A one-legged robot that hops forward.")


class CausalWalker2dEnv(CausalMujocoMixin, Walker2dEnv):
    __doc__ = _docstring("Walker2d", "Walker2d-v5", "A two-legged planar robot that walks forward.")


class CausalHalfCheetahEnv(CausalMujocoMixin, HalfCheetahEnv):
    __doc__ = _docstring("HalfCheetah", "HalfCheetah-v5", "A planar cat-like robot that runs forward.")

    def __init__(self, do: Mapping[str, float] | None = None,
                 randomize: Mapping[str, tuple[float, float]] | None = None, **kwargs: Any) -> None:
        # Gymnasium's half_cheetah.xml sets the compiler's deprecated `settotalmass`, and MuJoCo
        # warns at every compile: once per env, hundreds of times in a sweep. The model it
        # compiles is unchanged; only that one message is dropped.
        with mujoco_warnings_dropped("'settotalmass' is deprecated"):
            super().__init__(do=do, randomize=randomize, **kwargs)


@contextmanager
def mujoco_warnings_dropped(*fragments: str) -> Iterator[None]:
    """Drop MuJoCo's warnings that contain one of ``fragments`` while the block runs; pass the
    others on (to the handler installed before, or printed as MuJoCo prints them)."""
    previous = mujoco.get_mju_user_warning()

    def handler(message: str) -> None:
        if any(f in message for f in fragments):
            return
        if previous is not None:
            previous(message)
        else:
            print(f"WARNING: {message}\n", flush=True)

    mujoco.set_mju_user_warning(handler)
    try:
        yield
    finally:
        mujoco.set_mju_user_warning(previous)
