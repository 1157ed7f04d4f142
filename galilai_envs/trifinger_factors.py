"""The TriFinger push task, shared by both engines: its causal factors, constants and robot files.

Like :mod:`galilai_envs.mujoco_factors` and :mod:`galilai_envs.fetch_factors`, kept apart from the
env classes and free of any simulator import, so that the specifications can be read without the
``manipulation`` extra. :mod:`galilai_envs.trifinger` (pybullet) and
:mod:`galilai_envs.trifinger_mujoco` (MuJoCo) both take their factor table, timing, torque limit,
starting-state distribution and goal from here: the two engines cannot drift apart.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Sequence
from pathlib import Path

import gymnasium as gym

from galilai_envs.factors import FactorSpec, specs_by_name

__all__ = ["TRIFINGER_FACTORS", "check_task_arguments", "SIM_TIMESTEP", "MAX_TORQUE", "REST_POSE", "SPAWN_RADIUS", "GOAL_XY",
           "EXTRA_HINT", "trifinger_assets", "trifinger_urdf"]

TRIFINGER_FACTORS = specs_by_name(
    FactorSpec("block_mass", 0.5, 0.05, 2.0, "kg",
               "mass of the cube (its inertia follows: a solid cube)",
               "pybullet: cube mass, localInertiaDiagonal; MuJoCo: body_mass, body_inertia"),
    FactorSpec("block_size", 0.065, 0.03, 0.1, "m",
               "edge length of the cube (collision and visual shape rebuilt)",
               "pybullet: cube box collision shape; MuJoCo: geom_size, geom_rbound, geom_aabb, body_inertia"),
    FactorSpec("block_friction", 0.1, 0.0, 2.0, "1",
               "lateral friction coefficient of the cube; bullet multiplies it with the table's 1.0",
               "pybullet: cube lateralFriction; MuJoCo: geom_friction of the cube (it has contact priority)"),
    FactorSpec("damping", 0.5, 0.0, 2.0, "N m s/rad",
               "viscous damping of each of the nine finger joints, integrated implicitly",
               "pybullet: env joint damping torque; MuJoCo: dof_damping"),
    FactorSpec("perception_frequency", 1.0, 0.01, 1.0, "refreshes/step",
               "how often the sensors refresh: 1 = every control step, 0.5 = every second step "
               "(the observation is held in between)", "env: observation refresh (both engines)"),
    FactorSpec("gravity", -9.81, -30.0, 0.0, "m/s^2",
               "vertical gravity (negative pulls down)", "pybullet: setGravity z; MuJoCo: opt.gravity[2]"),
)

#: Physics rate of CausalWorld's TriFinger simulation.
SIM_TIMESTEP = 1.0 / 250.0
#: Largest motor torque of a TriFinger joint (CausalWorld's limit; the URDF's 1000 N m is a placeholder).
MAX_TORQUE = 0.36  # N m
#: Joint positions of each finger at reset (upper, middle, lower): fingertips 0.13 m above the table.
REST_POSE = (0.0, 1.0, -2.0)
#: Cube centre at reset: uniform in a disc of this radius around the arena centre, random yaw.
SPAWN_RADIUS = 0.02  # m
#: Where the cube should be pushed to (x, y on the table).
GOAL_XY = (0.1, 0.0)  # m

EXTRA_HINT = 'install the manipulation extra, pip install "galilai[manipulation]"'


def trifinger_assets() -> Path:
    """Directory of the ``robot-properties-fingers`` distribution (its ``urdf/`` and ``meshes/``).

    Located without importing the package. Raises ``DependencyNotInstalled`` if it is missing.
    """
    spec = importlib.util.find_spec("robot_properties_fingers")
    if spec is None or not spec.submodule_search_locations:
        raise gym.error.DependencyNotInstalled(
            f"GalilAI/TriFingerPush-v0 needs the TriFinger model from robot-properties-fingers: {EXTRA_HINT}"
        )
    return Path(next(iter(spec.submodule_search_locations)))


def trifinger_urdf(assets: Path | None = None) -> Path:
    """The TriFinger Pro URDF both engines load (``urdf/pro/trifingerpro.urdf`` of the distribution)."""
    return (trifinger_assets() if assets is None else assets) / "urdf" / "pro" / "trifingerpro.urdf"


def check_task_arguments(action_repeat: object, reset_noise_scale: object, render_mode: object,
                         render_modes: Sequence[str]) -> None:
    """``ValueError`` for a bad constructor argument of either engine's env (before anything is built)."""
    if isinstance(action_repeat, bool) or not isinstance(action_repeat, int) or action_repeat < 1:
        raise ValueError(f"action_repeat must be a positive int, got {action_repeat!r}")
    if not (isinstance(reset_noise_scale, (int, float)) and 0.0 <= reset_noise_scale <= 0.5):
        raise ValueError(f"reset_noise_scale must be in [0, 0.5] rad, got {reset_noise_scale!r}")
    if render_mode not in (None, *render_modes):
        raise ValueError(f"render_mode must be None or one of {list(render_modes)}, got {render_mode!r}")
