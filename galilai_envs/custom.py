"""Causal factors for the user's own MuJoCo robot: a Gymnasium ``MujocoEnv`` subclass or an XML file.

:func:`causal_mujoco_env` is a class factory: it returns a class whose ``factor_specs`` are known
before any env is built, so the class can be registered with ``gym.make``, described by a
:class:`~galilai_envs.distribution.TaskDistribution` and run by every detector and the benchmark
harness exactly as the ``GalilAI/*`` envs are (they read the factors from the class and the
physics from ``env.unwrapped.model``). A wrapper could do neither: its factors would live outside
the env the detectors copy.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

from galilai_envs.factors import FactorSpec, specs_by_name
from galilai_envs.locomotion import CausalMujocoMixin, check_nominals
from galilai_envs.mujoco_env import EXPERIMENT_KEYFRAME
from galilai_envs.mujoco_factors import FLUID_FACTORS, LOCOMOTION_FACTORS, SCALE_KINDS, FactorTarget, MujocoFactorWriter

__all__ = ["causal_mujoco_env", "named_factor", "MujocoXmlEnv", "TWO_LINK_LEG_XML", "register_causal_env"]

#: The small robot of the docs and tests: a torso on two slides and a two-link leg (thigh, shin).
TWO_LINK_LEG_XML = Path(__file__).with_name("assets") / "two_link_leg.xml"

_STANDARD = {**LOCOMOTION_FACTORS, **FLUID_FACTORS}
_WHAT = {"mass": "mass and inertia of body", "friction": "friction of geom", "damping": "damping of joint",
         "actuator_strength": "gear of actuator"}
_FIELD = {"mass": "body_mass, body_inertia", "friction": "geom_friction", "damping": "dof_damping",
          "actuator_strength": "actuator_gear[:, 0]"}


def named_factor(name: str, low: float | None = None, high: float | None = None) -> FactorSpec:
    """The specification of a factor on one named element, e.g. ``named_factor("mass:torso")``.

    A scale (``x nominal``, nominal 1) with the bounds of the standard factor of its kind unless
    ``low``/``high`` are given. Kinds: ``mass:<body>`` (mass and inertia), ``friction:<geom>``,
    ``damping:<joint>``, ``actuator_strength:<actuator>``.
    """
    target = FactorTarget.of(name)
    if target.names is None:
        raise ValueError(f"{name!r} names no element: write '<kind>:<name>', e.g. 'mass:torso'")
    kind, element = target.kind, target.names[0]
    spec = LOCOMOTION_FACTORS[kind]
    return FactorSpec(name, 1.0, spec.low if low is None else low, spec.high if high is None else high,
                      "x nominal", f"scale of the {_WHAT[kind]} `{element}`", f"{_FIELD[kind]} ({element})")


def _spec_of(entry: str | FactorSpec) -> FactorSpec:
    if isinstance(entry, FactorSpec):
        return entry
    if not isinstance(entry, str):
        raise ValueError(f"a factor is a name or a FactorSpec, got {type(entry).__name__} {entry!r}")
    if entry in _STANDARD:
        return _STANDARD[entry]
    if ":" in entry:
        return named_factor(entry)
    raise ValueError(f"unknown factor {entry!r}: the standard factors are {sorted(_STANDARD)}, and a factor on "
                     f"a named element is '<kind>:<name>' with kind one of {sorted(SCALE_KINDS)}; give a "
                     "FactorSpec (and its FactorTarget in targets=) for any other")


class MujocoXmlEnv(MujocoEnv, gym.utils.EzPickle):
    """A Gymnasium ``MujocoEnv`` around any MuJoCo XML file: the action is the actuators' control.

    The observation is ``[qpos, qvel]``; the reward is 0 and episodes never end (give the id a
    ``max_episode_steps``): it is a test bed for detectors, not a task. Every reset starts from
    the model's keyframe ``experiment_start`` if it has one, else from ``qpos0``, at rest, plus
    uniform noise of ``reset_noise_scale`` (drawn from the env's seeded generator).

    Args:
        xml_file: path of the MuJoCo XML file.
        frame_skip: physics steps per env step.
        reset_noise_scale: half-width of the uniform noise added to the start's positions and velocities.
        **kwargs: passed to ``MujocoEnv`` (``render_mode``, ``width``, ``height``, ``camera_name``...).
    """

    metadata = {"render_modes": ["human", "rgb_array", "depth_array", "rgbd_tuple"]}

    def __init__(self, xml_file: str | os.PathLike, frame_skip: int = 4, reset_noise_scale: float = 0.0,
                 **kwargs: Any) -> None:
        gym.utils.EzPickle.__init__(self, xml_file, frame_skip, reset_noise_scale, **kwargs)
        self._reset_noise_scale = float(reset_noise_scale)
        MujocoEnv.__init__(self, str(Path(xml_file).resolve()), frame_skip, observation_space=None, **kwargs)
        size = self.model.nq + self.model.nv
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (size,), np.float64)
        self.metadata = {**type(self).metadata, "render_fps": int(np.round(1.0 / self.dt))}

    def _get_obs(self) -> np.ndarray:
        return np.concatenate([self.data.qpos, self.data.qvel]).astype(np.float64)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self.do_simulation(action, self.frame_skip)
        if self.render_mode == "human":
            self.render()
        return self._get_obs(), 0.0, False, False, {}

    def reset_model(self) -> np.ndarray:
        m = self.model
        keys = [m.key(k).name for k in range(m.nkey)]
        qpos = m.key(EXPERIMENT_KEYFRAME).qpos.copy() if EXPERIMENT_KEYFRAME in keys else m.qpos0.copy()
        noise = self._reset_noise_scale
        qpos += self.np_random.uniform(-noise, noise, m.nq)
        qvel = self.np_random.uniform(-noise, noise, m.nv)
        self.set_state(qpos, qvel)
        return self._get_obs()


def causal_mujoco_env(base: type[MujocoEnv] | str | os.PathLike,
                      factors: Sequence[str | FactorSpec] = tuple(LOCOMOTION_FACTORS), *,
                      name: str = "CausalRobotEnv", targets: Mapping[str, FactorTarget] | None = None,
                      experiment_qpos: Callable[[mujoco.MjModel], np.ndarray] | None = None,
                      module: str | None = None) -> type:
    """A Gymnasium MuJoCo env class with causal factors, from a ``MujocoEnv`` subclass or an XML file.

    The class is ``base`` (or :class:`MujocoXmlEnv` on the XML file) with the causal-factor mixin
    every ``GalilAI/*`` MuJoCo robot has: ``do=``, ``randomize=``, ``reset(options=...)``,
    ``intervene``, ``causal_factors``, ``info["causal_factors"]`` read back from the simulator,
    ``structure_id``, pickles and deep copies. With no intervention it steps exactly like ``base``.

    Args:
        base: a Gymnasium ``MujocoEnv`` subclass (its keyword arguments all pass through), or the
            path of a MuJoCo XML file.
        factors: names or specifications: the standard factors (``"mass"``, ``"friction"``,
            ``"gravity"``, ``"gravity_x"``, ``"wind"``, ``"damping"``, ``"actuator_strength"``,
            ``"fluid_density"``, ``"fluid_viscosity"``) and factors on named elements of the
            model, ``"mass:<body>"``, ``"friction:<geom>"``, ``"damping:<joint>"``,
            ``"actuator_strength:<actuator>"`` (scales with the standard bounds; give a
            :class:`~galilai_envs.factors.FactorSpec`, e.g. :func:`named_factor` with bounds, for
            others). A named factor multiplies on top of its kind's standard one.
        name: the class's name. Assign the class to a module-level variable of that name so that
            it pickles (as ``collections.namedtuple`` needs).
        targets: where factors are written whose names do not say (factor name ->
            :class:`~galilai_envs.mujoco_factors.FactorTarget`).
        experiment_qpos: ``model -> qpos`` of a keyframe ``experiment_start`` to add to the model,
            where the detectors' MuJoCo backend starts every experiment (default ``qpos0``).
        module: the module the class says it belongs to (default: the caller's).

    Raises:
        ValueError: a factor's name or spec is malformed or repeated, or (for an XML file, here;
            for a class, when the first env is built) names an element the model does not have
            (the message lists the model's names), has nothing to scale, or has a nominal value
            the model does not have (e.g. ``gravity`` in a model without gravity).
    """
    specs = [_spec_of(f) for f in factors]
    names = [s.name for s in specs]
    if len(set(names)) != len(names) or not names:
        raise ValueError(f"factors must be distinct and at least one, got {names}")
    targets = dict(targets or {})
    for spec in specs:
        target = targets.get(spec.name) or FactorTarget.of(spec.name)
        if target.kind in SCALE_KINDS and spec.nominal != 1.0:
            raise ValueError(f"factor {spec.name!r} scales the nominal model: its nominal must be 1.0, got {spec.nominal}")
    if isinstance(base, type):
        if not issubclass(base, MujocoEnv):
            raise ValueError(f"base must be a Gymnasium MujocoEnv subclass or an XML path, got {base.__name__}")
        bases: tuple[type, ...] = (CausalMujocoMixin, base)
        defaults: dict[str, Any] = {}
    else:
        path = Path(base).resolve()
        if not path.is_file():
            raise ValueError(f"no MuJoCo XML file at {path}")
        model = mujoco.MjModel.from_xml_path(str(path))
        spec_map = specs_by_name(*specs)
        # unknown element names, nothing to scale, a nominal the model does not have: now, not at gym.make
        check_nominals(MujocoFactorWriter(model, spec_map, targets), model, spec_map)
        bases, defaults = (CausalMujocoMixin, MujocoXmlEnv), {"xml_file": str(path)}

    def __init__(self: Any, do: Mapping[str, float] | None = None,
                 randomize: Mapping[str, tuple[float, float]] | None = None, **kwargs: Any) -> None:
        CausalMujocoMixin.__init__(self, do=do, randomize=randomize, **{**defaults, **kwargs})

    namespace = {
        "factor_specs": specs_by_name(*specs), "factor_targets": MappingProxyType(targets),
        "experiment_qpos": staticmethod(experiment_qpos) if experiment_qpos else None,
        "__doc__": f"{bases[-1].__name__} with the causal factors {names} (made by causal_mujoco_env).",
        "__module__": module or sys._getframe(1).f_globals.get("__name__", __name__),
    }
    if defaults:
        namespace["__init__"] = __init__
    return type(name, bases, namespace)


def register_causal_env(env_id: str, entry_point: type | str, max_episode_steps: int | None = None,
                        **kwargs: Any) -> None:
    """``gym.register`` with what the ``GalilAI/*`` ids have: :class:`~galilai_envs.wrappers.CheckedReset`
    outermost, so that a refused reset is refused before Gymnasium's wrappers count it."""
    checked = gym.envs.registration.WrapperSpec("CheckedReset", "galilai_envs.wrappers:CheckedReset", {})
    gym.register(id=env_id, entry_point=entry_point, max_episode_steps=max_episode_steps,
                 additional_wrappers=(checked,), **kwargs)

