"""The causal factors of the TriFinger push env (:mod:`galilai_envs.trifinger`).

Like :mod:`galilai_envs.mujoco_factors` and :mod:`galilai_envs.fetch_factors`, kept apart from the
env class, and free of any pybullet import, so that the specifications can be read without the
``manipulation`` extra. pybullet cannot rescale a body in place, so the writing stays in the env.
"""

from __future__ import annotations

from galilai_envs.factors import FactorSpec, specs_by_name

__all__ = ["TRIFINGER_FACTORS"]

TRIFINGER_FACTORS = specs_by_name(
    FactorSpec("block_mass", 0.5, 0.05, 2.0, "kg",
               "mass of the cube (its inertia follows: a solid cube)", "cube: mass, localInertiaDiagonal"),
    FactorSpec("block_size", 0.065, 0.03, 0.1, "m",
               "edge length of the cube (collision and visual shape rebuilt)", "cube: box collision shape"),
    FactorSpec("block_friction", 0.1, 0.0, 2.0, "1",
               "lateral friction coefficient of the cube; bullet multiplies it with the table's 1.0",
               "cube: lateralFriction"),
    FactorSpec("damping", 0.5, 0.0, 2.0, "N m s/rad",
               "viscous damping of each of the nine finger joints, integrated implicitly",
               "env: joint damping torque"),
    FactorSpec("perception_frequency", 1.0, 0.01, 1.0, "refreshes/step",
               "how often the sensors refresh: 1 = every control step, 0.5 = every second step "
               "(the observation is held in between)", "env: observation refresh"),
    FactorSpec("gravity", -9.81, -30.0, 0.0, "m/s^2",
               "vertical gravity (negative pulls down)", "setGravity z"),
)
