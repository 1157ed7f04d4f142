"""The other eight Gymnasium MuJoCo v5 robots with causal factors, from one table.

:data:`ROBOTS` holds, per robot, its v5 base class, its factor table (the standard factors that
mean something for it, and its own), where each factor is written when its name does not say,
why a standard factor is left out, and the keyframe its experiments start from when that is not
``qpos0``. Each public class (``CausalAntEnv``...) is the base class with
:class:`~galilai_envs.locomotion.CausalMujocoMixin` and its row of the table; nothing else.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from types import MappingProxyType

import mujoco
import numpy as np
from gymnasium.envs.mujoco.ant_v5 import AntEnv
from gymnasium.envs.mujoco.humanoid_v5 import HumanoidEnv
from gymnasium.envs.mujoco.humanoidstandup_v5 import HumanoidStandupEnv
from gymnasium.envs.mujoco.inverted_double_pendulum_v5 import InvertedDoublePendulumEnv
from gymnasium.envs.mujoco.inverted_pendulum_v5 import InvertedPendulumEnv
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from gymnasium.envs.mujoco.pusher_v5 import PusherEnv
from gymnasium.envs.mujoco.reacher_v5 import ReacherEnv
from gymnasium.envs.mujoco.swimmer_v5 import SwimmerEnv

from galilai_envs.factors import FactorSpec, factor_table, intervention_table, specs_by_name
from galilai_envs.locomotion import CausalMujocoMixin, refusals_and_arguments
from galilai_envs.mujoco_factors import FLUID_FACTORS, LOCOMOTION_FACTORS, FactorTarget

__all__ = ["Robot", "ROBOTS", "robot_docstring", "CausalAntEnv", "CausalHumanoidEnv", "CausalHumanoidStandupEnv",
           "CausalSwimmerEnv", "CausalReacherEnv", "CausalPusherEnv", "CausalInvertedPendulumEnv",
           "CausalInvertedDoublePendulumEnv"]

_STANDARD = {**LOCOMOTION_FACTORS, **FLUID_FACTORS}


def _factors(*entries: str | FactorSpec, **changes: dict) -> Mapping[str, FactorSpec]:
    """Standard factors by name (``changes[name]``: fields that differ for this robot) and own specs."""
    specs = []
    for entry in entries:
        spec = entry if isinstance(entry, FactorSpec) else _STANDARD[entry]
        specs.append(replace(spec, **changes.get(spec.name, {})))
    return specs_by_name(*specs)


@dataclass(frozen=True)
class Robot:
    """One Gymnasium MuJoCo robot with causal factors: a row of :data:`ROBOTS`.

    Attributes:
        name: the robot's name: ``GalilAI/<name>-v0`` on the ``<name>-v5`` base env.
        base: the v5 base env class.
        summary: one sentence on what the robot is and does.
        factors: its factor table.
        left_out: standard factor -> why this robot does not have it.
        steps: episode length (the base env's).
        targets: where factors are written whose names do not say (see ``FactorTarget``).
        experiment_qpos: ``model -> qpos`` of its experiment keyframe, when that is not ``qpos0``.
        keyframe_note: why the experiments start where they do (the keyframe, or ``qpos0``).
        notes: what else is special, for its docstring.
    """

    name: str
    base: type[MujocoEnv]
    summary: str
    factors: Mapping[str, FactorSpec]
    left_out: Mapping[str, str]
    steps: int = 1000
    targets: Mapping[str, FactorTarget] = field(default_factory=dict)
    experiment_qpos: Callable[[mujoco.MjModel], np.ndarray] | None = None
    keyframe_note: str = ""
    notes: str = ""

    def __post_init__(self) -> None:
        overlap = set(self.left_out) & set(self.factors)
        if overlap:
            raise ValueError(f"{self.name}: {sorted(overlap)} are both factors and left out")

    @property
    def env_id(self) -> str:
        return f"GalilAI/{self.name}-v0"

    @property
    def base_id(self) -> str:
        return f"{self.name}-v5"


#: Pusher's object, 0.2 m from the goal towards the arm: a start the env itself draws (its reset
#: puts the object 0.17 to 0.42 m from the goal); qpos0 has it on the goal, where it never starts.
PUSHER_OBJECT_START = (-0.2, 0.0)


def _pusher_start(model: mujoco.MjModel) -> np.ndarray:
    qpos = model.qpos0.copy()
    qpos[-4:-2] = PUSHER_OBJECT_START  # obj_slidey, obj_slidex; the goal stays at qpos0 (the env's own goal)
    return qpos


_NO_CONTACT = "no contact is possible: every geom of the model has contype or conaffinity 0"
_AIR = "air on the robot"

#: name -> robot. The three locomotion robots are in :mod:`galilai_envs.locomotion`.
ROBOTS: Mapping[str, Robot] = MappingProxyType({r.name: r for r in (
    Robot("Ant", AntEnv, "A four-legged 3D robot that walks in any direction on a plane.",
          _factors(*LOCOMOTION_FACTORS), {},
          keyframe_note="its `qpos0` holds the torso 0.5 m above the floor (the env's own start too): it lands "
                        "within 0.35 s, and with its motors off its legs then sag slowly for seconds, so there is "
                        "no resting pose to start from but this one"),
    Robot("Humanoid", HumanoidEnv, "A 3D two-legged humanoid that walks forward without falling.",
          _factors(*LOCOMOTION_FACTORS), {},
          keyframe_note="its `qpos0` stands 0.1 m above the floor (the env's own start too) and no standing pose "
                        "is at rest: it falls within a second under any experiment, and that fall is what the "
                        "experiments compare",
          notes="The largest model (23 degrees of freedom, 17 actuators, a 0.003 s timestep): strong shifts "
                "make it fall within a few steps."),
    Robot("HumanoidStandup", HumanoidStandupEnv, "The 3D humanoid, lying on the ground, that must stand up.",
          _factors(*LOCOMOTION_FACTORS), {},
          notes="It starts lying on the floor (`qpos0`), its resting pose: experiments start there."),
    Robot("Swimmer", SwimmerEnv, "A three-link planar robot that swims forward in a viscous fluid.",
          _factors("mass", "gravity_x", "wind", "fluid_density", "fluid_viscosity", "actuator_strength",
                   wind={"description": "speed of the fluid along +x (a current), in the Swimmer's own fluid",
                         "unit": "m/s", "low": -5.0, "high": 5.0},
                   fluid_density={"nominal": 4000.0},
                   fluid_viscosity={"nominal": 0.1, "high": 1.0},
                   gravity_x={"description": "gravity along +x, in the swimmer's plane (a tilted pool)"}),
          {"friction": _NO_CONTACT + " (the swimmer swims through its fluid, touching nothing).",
           "gravity": "the swimmer moves in the horizontal plane (slides along x and y, hinges about z): "
                      "vertical gravity acts on no degree of freedom.",
           "damping": "its actuated joints have no damping (nominal 0) to scale."},
          notes="Its fluid is its own (density 4000, viscosity 0.1): `wind` is a current of that fluid, not "
                "air, and `fluid_density`/`fluid_viscosity` change the fluid itself."),
    Robot("Reacher", ReacherEnv, "A two-jointed planar arm that reaches for a random target.",
          _factors("mass", "damping", "actuator_strength"),
          {"friction": _NO_CONTACT + ".",
           "gravity": "the arm's hinges are vertical: vertical gravity exerts no torque on them.",
           "gravity_x": "a horizontal pull would slide the target (on unactuated, undamped slide joints) to the "
                        "edge of its range: it would change the task, not the arm.",
           "wind": "air drag on the 2 cm thick links is about 0.2 N m at the strongest wind, against motors of "
                   "200 N m."},
          steps=50,
          notes="Its joints' armature (1 kg m^2) dominates the links' own inertia, so `mass` changes the arm's "
                "motion only a little; `damping` and `actuator_strength` change it a lot."),
    Robot("Pusher", PusherEnv, "A seven-jointed arm that pushes an object on a table to a goal.",
          _factors("mass",
                   FactorSpec("object_mass", 1.0, 0.05, 1e4, "x nominal",
                              "scale of the pushed object's mass and inertia", "body_mass, body_inertia (object)"),
                   "gravity", "damping", "actuator_strength",
                   mass={"description": "scale of the arm's bodies' mass and inertia (not the object's)",
                         "field": "body_mass, body_inertia (arm)"},
                   gravity={"nominal": 0.0, "description": "vertical gravity: the base env has none; "
                            "negative pulls the arm and the object down"}),
          {"friction": "every contact of the model is frictionless (condim 1): friction acts on nothing.",
           "gravity_x": "the base env has no gravity; `gravity` adds it, and a sideways pull would only repeat "
                        "that in another direction.",
           "wind": "the object weighs 8 mg (density 0.01 kg/m^3, less than air's): a wind's drag would outweigh "
                   "everything else acting on it, a change of task more than of dynamics."},
          steps=100,
          targets={"mass": FactorTarget("mass", exclude=("object", "goal")),
                   "object_mass": FactorTarget("mass", ("object",))},
          experiment_qpos=_pusher_start,
          keyframe_note=f"the object at {PUSHER_OBJECT_START} from the goal (a start the env itself draws; "
                        "`qpos0` has the object on the goal, where the env never starts it)",
          notes="The object weighs 8 mg at nominal (density 0.01): its motion is set by its joints' damping "
                "more than by its mass until `object_mass` is in the thousands."),
    Robot("InvertedPendulum", InvertedPendulumEnv, "A cart on a rail that balances a pole upright.",
          _factors("mass", "gravity", "gravity_x", "wind", "damping", "actuator_strength"),
          {"friction": _NO_CONTACT + "."},
          notes="`damping` scales the cart's slider (the actuated joint), not the pole's hinge."),
    Robot("InvertedDoublePendulum", InvertedDoublePendulumEnv, "A cart on a rail that balances two poles upright.",
          _factors("mass", "gravity", "gravity_x", "wind", "damping", "actuator_strength",
                   gravity_x={"nominal": 1e-5}),
          {"friction": _NO_CONTACT + " (the floor is 3 m below)."},
          notes="Its XML has a horizontal gravity of 1e-5 m/s^2, which is `gravity_x`'s nominal value. "
                "`damping` scales the cart's slider (the actuated joint), not the poles' hinges."),
)})


def robot_docstring(robot: Robot) -> str:
    """The class docstring of a robot of :data:`ROBOTS` (the page of the API reference)."""
    base = robot.base_id
    left = "\n".join(f"* `{name}`: {why}" for name, why in robot.left_out.items()) or "None: all seven apply."
    start = (f"Its model has the keyframe `experiment_start`, where the detectors' MuJoCo backend starts every "
             f"experiment: {robot.keyframe_note}." if robot.experiment_qpos is not None else
             "The detectors' MuJoCo backend starts every experiment from `qpos0` at rest, the base env's own "
             "start without its reset noise" + (f": {robot.keyframe_note}." if robot.keyframe_note else "."))
    example = next(iter(robot.factors))
    spec = robot.factors[example]
    value = f"{(spec.nominal + spec.high) / 2:g}"
    return f"""## Description

{robot.summary} It is Gymnasium's `{base}` with intervenable causal factors: every keyword argument
of `{base}` keeps working, and with no intervention the env steps exactly like `{base}` (same
observations and rewards for the same seed and actions). {robot.notes}

## Action and observation spaces, rewards, termination

Those of `{base}`, unchanged. The causal factors are never part of the observation. An action
holding NaN or infinity raises `ValueError` and leaves the env as it was. `structure_id` names the
robot (a hash of its model's bodies, joints and actuators; no factor changes it). {start}

## Causal factors

{factor_table(robot.factors)}

Scale factors apply to the nominal (compiled) model, never compounding; masses and inertias scale
together and MuJoCo's derived constants are recomputed (`mj_setConst`).

Left out:

{left}

## Interventions

{intervention_table(robot.env_id, f'"{example}": {value}', f'"{example}": {value}',
                    f'"{example}": ({spec.nominal:g}, {value})')}

{refusals_and_arguments(base)}

## Version history

* v0: initial release, on Gymnasium's `{base}`.
"""


class _RobotMixin(CausalMujocoMixin):
    """Reads a class's factors, targets and keyframe from its row of :data:`ROBOTS`."""

    robot: Robot

    def __init_subclass__(cls, **kwargs: object) -> None:
        super().__init_subclass__(**kwargs)
        row = cls.__dict__.get("robot")
        if row is not None:
            cls.factor_specs = row.factors
            cls.factor_targets = MappingProxyType(dict(row.targets))
            cls.experiment_qpos = staticmethod(row.experiment_qpos) if row.experiment_qpos else None
            cls.__doc__ = robot_docstring(row)


class CausalAntEnv(_RobotMixin, AntEnv):
    robot = ROBOTS["Ant"]


class CausalHumanoidEnv(_RobotMixin, HumanoidEnv):
    robot = ROBOTS["Humanoid"]


class CausalHumanoidStandupEnv(_RobotMixin, HumanoidStandupEnv):
    robot = ROBOTS["HumanoidStandup"]


class CausalSwimmerEnv(_RobotMixin, SwimmerEnv):
    robot = ROBOTS["Swimmer"]


class CausalReacherEnv(_RobotMixin, ReacherEnv):
    robot = ROBOTS["Reacher"]


class CausalPusherEnv(_RobotMixin, PusherEnv):
    robot = ROBOTS["Pusher"]


class CausalInvertedPendulumEnv(_RobotMixin, InvertedPendulumEnv):
    robot = ROBOTS["InvertedPendulum"]


class CausalInvertedDoublePendulumEnv(_RobotMixin, InvertedDoublePendulumEnv):
    robot = ROBOTS["InvertedDoublePendulum"]
