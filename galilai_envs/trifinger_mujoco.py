"""The TriFinger push task on MuJoCo: the same robot, task and causal factors as :mod:`galilai_envs.trifinger`.

Built with ``gym.make("GalilAI/TriFingerPush-v0", engine="mujoco")``. The robot is the TriFinger Pro
URDF of ``robot-properties-fingers`` (located with :func:`importlib.util.find_spec`, never imported),
compiled by MuJoCo's URDF importer (collision meshes become convex hulls, as bullet also makes
them), with a table plane, a cube on a free joint and nine torque motors added. The env is a
Gymnasium ``MujocoEnv``: its action is the actuators' control held for ``frame_skip`` physics
steps, so the detectors run its experiments through ``mujoco.rollout``
(:class:`~galilai_detect.backends.MujocoBackend`). Needs ``mujoco`` (a core dependency) and the
robot files of the ``manipulation`` extra, not pybullet.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv

from galilai_envs.factors import check_action, factor_table, intervention_table
from galilai_envs.mujoco_env import EXPERIMENT_KEYFRAME, MujocoFactorsMixin
from galilai_envs.perception import refresh
from galilai_envs.trifinger_factors import (
    GOAL_XY,
    MAX_TORQUE,
    REST_POSE,
    SIM_TIMESTEP,
    SPAWN_RADIUS,
    TRIFINGER_FACTORS,
    check_task_arguments,
    trifinger_assets,
    trifinger_urdf,
)

__all__ = ["CausalTriFingerPushMujocoEnv", "TriFingerMujocoWriter", "build_trifinger_model", "CUBE", "TABLE",
           "MIN_FRICTION"]

#: Names of the bodies and geoms the build adds to the robot.
CUBE, TABLE = "cube", "table"
#: The smallest cube friction MuJoCo models as such; below it the cube's contacts are frictionless
#: (a friction of 1e-3 decelerates a sliding cube by 0.01 m/s^2: nothing within an episode).
MIN_FRICTION = 1e-3
#: Contact bits: the fingers touch the cube and the table, never each other (pybullet's default
#: for the links of one body).
_FINGER_BITS = (0, 1)  # contype, conaffinity
_WORLD_BITS = (1, 1)


def _compile_urdf(assets: Path) -> mujoco.MjSpec:
    """The URDF as an ``MjSpec``, its ``package://`` mesh paths pointed at the distribution's files."""
    text = trifinger_urdf(assets).read_text()
    # MuJoCo knows no ROS packages: the meshes are files under the distribution's own directory.
    text = text.replace("package://robot_properties_fingers/", f"{assets.as_posix()}/")
    return mujoco.MjSpec.from_string(text)


def _build(assets: Path) -> mujoco.MjModel:
    spec = _compile_urdf(assets)
    spec.option.timestep = SIM_TIMESTEP
    spec.option.gravity = [0.0, 0.0, TRIFINGER_FACTORS["gravity"].nominal]
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER  # joint damping integrated implicitly
    for geom in spec.geoms:
        geom.contype, geom.conaffinity = _FINGER_BITS
    world = spec.worldbody
    world.add_geom(name=TABLE, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.0, 0.0, 0.05],
                   friction=[1.0, 0.005, 0.0001], contype=_WORLD_BITS[0], conaffinity=_WORLD_BITS[1],
                   rgba=[0.8, 0.8, 0.8, 1.0])
    world.add_light(pos=[0.0, 0.0, 1.0], dir=[0.0, 0.0, -1.0])
    size = TRIFINGER_FACTORS["block_size"].nominal
    cube = world.add_body(name=CUBE, pos=[0.0, 0.0, size / 2.0])
    cube.add_freejoint(name=CUBE)
    # Priority: the cube's friction is that of every contact it makes (bullet's product with the
    # table's 1.0 is the cube's own coefficient, too).
    cube.add_geom(name=CUBE, type=mujoco.mjtGeom.mjGEOM_BOX, size=[size / 2.0] * 3,
                  mass=TRIFINGER_FACTORS["block_mass"].nominal, priority=1,
                  friction=[TRIFINGER_FACTORS["block_friction"].nominal, 0.005, 0.0001],
                  contype=_WORLD_BITS[0], conaffinity=_WORLD_BITS[1], rgba=[0.9, 0.2, 0.2, 1.0])
    for joint in [j for j in spec.joints if j.type == mujoco.mjtJoint.mjJNT_HINGE]:
        motor = spec.add_actuator(name=joint.name, target=joint.name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        motor.set_to_motor()
        motor.gear = [MAX_TORQUE, 0, 0, 0, 0, 0]
        motor.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        motor.ctrlrange = [-1.0, 1.0]
    # Where every experiment of the MuJoCo backend starts: the fingers' rest pose, the cube resting
    # at the arena centre (not qpos0: a hinge's qpos0 is its reference angle, which moves the links).
    spec.add_key(name=EXPERIMENT_KEYFRAME, qpos=[*np.tile(REST_POSE, 3), 0.0, 0.0, size / 2.0, 1.0, 0.0, 0.0, 0.0])
    model = spec.compile()
    # (set here, not in the spec: a joint's spec damping is a scalar on mujoco 3, a polynomial on 4)
    model.dof_damping[:9] = TRIFINGER_FACTORS["damping"].nominal
    return model


_MODELS: dict[Path, mujoco.MjModel] = {}


def build_trifinger_model(assets: Path | None = None) -> mujoco.MjModel:
    """A fresh copy of the compiled nominal model (compiled once per process, ~50 ms).

    Bodies: the nine finger links (fixed links fused into their parents), the ``cube`` (a free
    joint); geoms: the links' convex hulls, the ``table`` plane at z = 0 and the cube's box;
    actuators: one torque motor per finger joint, control in [-1, 1] times 0.36 N m.
    """
    assets = trifinger_assets() if assets is None else assets
    if assets not in _MODELS:
        _MODELS[assets] = _build(assets)
    return copy.copy(_MODELS[assets])  # an independent deep copy


class TriFingerMujocoWriter:
    """Writes the TriFinger factors into the MuJoCo build, relative to its nominal model.

    Writes never compound. ``perception_frequency`` is not a model field: the env holds it.
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        self.body = model.body(CUBE).id
        self.geom = model.geom(CUBE).id
        joint = model.joint(CUBE)
        self.cube_qpos, self.cube_dof = int(joint.qposadr[0]), int(joint.dofadr[0])
        self.finger_dofs = np.array([model.jnt_dofadr[j] for j in range(model.njnt)
                                     if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE])
        self.key = model.key(EXPERIMENT_KEYFRAME).id
        self.edge = 2.0 * float(model.geom_size[self.geom, 0])
        self.geom_size = model.geom_size[self.geom].copy()
        self.geom_rbound = float(model.geom_rbound[self.geom])
        self.geom_aabb = model.geom_aabb[self.geom].copy()

    def write(self, model: mujoco.MjModel, data: mujoco.MjData, values: Mapping[str, float]) -> None:
        """Write the model's factors of ``values`` (every TriFinger factor) into ``model``."""
        size = values["block_size"] / self.edge
        mass = values["block_mass"]
        model.body_mass[self.body] = mass
        model.body_inertia[self.body] = mass * values["block_size"] ** 2 / 6.0  # a solid cube
        model.geom_size[self.geom] = self.geom_size * size
        model.geom_rbound[self.geom] = self.geom_rbound * size  # the collision bounds scale with it
        model.geom_aabb[self.geom] = self.geom_aabb * size
        model.geom_friction[self.geom, 0] = values["block_friction"]
        # Below MIN_FRICTION the contacts are normal-only: there MuJoCo's pyramidal cone degenerates
        # and a resting cube is thrown off the table.
        model.geom_condim[self.geom] = 3 if values["block_friction"] >= MIN_FRICTION else 1
        model.dof_damping[self.finger_dofs] = values["damping"]
        model.opt.gravity[:] = (0.0, 0.0, values["gravity"])
        model.key_qpos[self.key, self.cube_qpos + 2] = values["block_size"] / 2.0  # experiments start resting
        mujoco.mj_setConst(model, data)

    def read(self, model: mujoco.MjModel) -> dict[str, float]:
        """Read the model's factors back from its fields (``perception_frequency`` is the env's)."""
        return {
            "block_mass": float(model.body_mass[self.body]),
            "block_size": 2.0 * float(model.geom_size[self.geom, 0]),
            "block_friction": float(model.geom_friction[self.geom, 0]),
            "damping": float(model.dof_damping[self.finger_dofs].mean()),
            "gravity": float(model.opt.gravity[2]),
        }


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0)])  # MuJoCo's w, x, y, z


class CausalTriFingerPushMujocoEnv(MujocoFactorsMixin, MujocoEnv):
    # __doc__ is set below the class, from the factor table.

    factor_specs = TRIFINGER_FACTORS
    metadata = {"render_modes": ["human", "rgb_array", "depth_array"], "render_fps": 25}
    #: Frames a GalilAI experiment holds each action: the paper's CausalWorld protocol (6 x 33 = 198).
    experiment_hold = 33
    _writer: TriFingerMujocoWriter

    def __init__(self, do: Mapping[str, float] | None = None,
                 randomize: Mapping[str, tuple[float, float]] | None = None,
                 action_repeat: int = 10, reset_noise_scale: float = 0.05,
                 render_mode: str | None = None, width: int = 320, height: int = 240) -> None:
        check_task_arguments(action_repeat, reset_noise_scale, render_mode, self.metadata["render_modes"])
        self.action_repeat = action_repeat
        self.reset_noise_scale = float(reset_noise_scale)
        self._assets = trifinger_assets()
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / (SIM_TIMESTEP * action_repeat)))}
        observation_space = spaces.Box(-np.inf, np.inf, shape=(31,), dtype=np.float64)
        MujocoEnv.__init__(self, str(trifinger_urdf(self._assets)), action_repeat, observation_space,
                           render_mode=render_mode, width=int(width), height=int(height),
                           default_camera_config={"distance": 0.8, "elevation": -30.0, "azimuth": 45.0,
                                                  "lookat": np.array([0.0, 0.0, 0.12])})
        gym.utils.EzPickle.__init__(self, do=do, randomize=randomize, action_repeat=action_repeat,
                                    reset_noise_scale=reset_noise_scale, render_mode=render_mode,
                                    width=width, height=height)
        self._writer = TriFingerMujocoWriter(self.model)
        self.joint_lower, self.joint_upper = self.model.jnt_range[:9, 0].copy(), self.model.jnt_range[:9, 1].copy()
        self._perception_frequency = TRIFINGER_FACTORS["perception_frequency"].nominal
        self._phase = 0.0  # the fraction of a sensor refresh accumulated since the last one
        self._held = self._measure()
        self._init_factors(do, randomize)

    def _initialize_simulation(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        model = build_trifinger_model(self._assets)
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        return model, mujoco.MjData(model)

    @property
    def sensor_rate(self) -> float:
        """Sensor refreshes per control step (the observation hold), which copies of the simulator
        for experiments replay (:func:`~galilai_envs.perception.held_steps`)."""
        return self._perception_frequency

    # -- causal factors -----------------------------------------------------------------------------
    def _write_factors(self, values: Mapping[str, float]) -> None:
        super()._write_factors(values)
        self._perception_frequency = values["perception_frequency"]

    def _read_factors(self) -> dict[str, float]:
        return {**self._writer.read(self.model), "perception_frequency": float(self._perception_frequency)}

    def _write_factors_mid_episode(self, values: Mapping[str, float]) -> None:
        # mj_setConst uses the data as scratch: keep the state around the write
        state = self._get_sim_state()
        before = self._writer.read(self.model)["block_size"]
        self._write_factors(values)
        self._set_sim_state(state)
        self.data.qpos[self._writer.cube_qpos + 2] += (values["block_size"] - before) / 2.0  # still resting
        mujoco.mj_forward(self.model, self.data)

    # -- the Gymnasium API ----------------------------------------------------------------------------
    def _measure(self) -> np.ndarray:
        """What the sensors read now, in the pybullet engine's layout: joint positions, velocities,
        cube position, orientation (x, y, z, w), linear and angular velocity (both in the world frame)."""
        qpos, qvel = self.data.qpos, self.data.qvel
        c, v = self._writer.cube_qpos, self._writer.cube_dof
        quat = qpos[c + 3 : c + 7]
        angular = np.empty(3)
        mujoco.mju_rotVecQuat(angular, qvel[v + 3 : v + 6], quat)  # a free joint's angular velocity is local
        return np.concatenate([qpos[:9], qvel[:9], qpos[c : c + 3], quat[[1, 2, 3, 0]], qvel[v : v + 3], angular])

    def _goal_distance(self) -> float:
        c = self._writer.cube_qpos
        return math.hypot(self.data.qpos[c] - GOAL_XY[0], self.data.qpos[c + 1] - GOAL_XY[1])

    def reset_model(self) -> np.ndarray:
        """Fingers and the cube at their starting state, drawn from ``self.np_random`` in the same
        order as the pybullet engine draws them."""
        rng = self.np_random
        noise = rng.uniform(-self.reset_noise_scale, self.reset_noise_scale, size=9)
        qpos = self.model.key_qpos[self._writer.key].copy()
        qpos[:9] = np.clip(np.tile(REST_POSE, 3) + noise, self.joint_lower, self.joint_upper)
        radius = SPAWN_RADIUS * math.sqrt(rng.uniform())
        angle, yaw = rng.uniform(-math.pi, math.pi, size=2)
        c = self._writer.cube_qpos
        size = 2.0 * float(self.model.geom_size[self._writer.geom, 0])
        qpos[c : c + 3] = (radius * math.cos(angle), radius * math.sin(angle), size / 2.0)
        qpos[c + 3 : c + 7] = _yaw_quat(float(yaw))
        self.set_state(qpos, np.zeros(self.model.nv))
        self._phase = 0.0
        self._held = self._measure()
        return self._held.copy()

    def _get_reset_info(self) -> dict[str, Any]:
        return {"distance": self._goal_distance()}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Hold the joint torques ``action * 0.36 N m`` for ``action_repeat`` physics steps.

        Raises:
            ValueError: the action holds NaN or infinity; the env is left as it was.
        """
        control = np.clip(check_action(action).reshape(9), -1.0, 1.0)
        self.do_simulation(control, self.frame_skip)
        fresh, self._phase = refresh(self._phase, self._perception_frequency)
        if fresh:
            self._held = self._measure()
        distance = self._goal_distance()
        if self.render_mode == "human":
            self.render()
        return self._held.copy(), -distance, False, False, self._report_intervention({"distance": distance})

    def clone(self) -> CausalTriFingerPushMujocoEnv:
        """A fresh env in the same state: factors, episode, generator."""
        return copy.deepcopy(self)

    # -- copies: MuJoCo's state plus the sensor's ------------------------------------------------------
    def _get_sim_state(self) -> dict[str, Any]:  # type: ignore[override]
        return {"mujoco": super()._get_sim_state(), "phase": self._phase, "held": self._held.copy()}

    def _set_sim_state(self, state: dict[str, Any]) -> None:  # type: ignore[override]
        super()._set_sim_state(state["mujoco"])
        self._phase = float(state["phase"])
        self._held = np.array(state["held"], dtype=np.float64)


CausalTriFingerPushMujocoEnv.__doc__ = f"""## Description

The TriFinger push task of `GalilAI/TriFingerPush-v0` on MuJoCo, built by
`gym.make("GalilAI/TriFingerPush-v0", engine="mujoco")`. The robot is the same TriFinger Pro URDF
and meshes (of `robot-properties-fingers`), compiled by MuJoCo's URDF importer: collision meshes
become their convex hulls, fixed links are fused into their parents, visual meshes are dropped
(`render()` draws the collision hulls). Added to it: a table plane at z = 0, a cube on a free joint
and one torque motor per joint. The physics runs at 250 Hz (`opt.timestep` 0.004 s, Euler
integration, implicit in the joint damping); each control step holds its torques for
`action_repeat` = 10 physics steps (25 Hz); an episode is 250 control steps (10 s). Task,
spaces, reward, starting-state distribution and factors are those of the pybullet engine, read from
one specification (`galilai_envs.trifinger_factors`).

The env is a Gymnasium `MujocoEnv` (action = actuator control held `frame_skip` steps), so the
detectors run its experiments through `mujoco.rollout` on threads. Contact models differ between
the engines (MuJoCo's soft convex contacts against bullet's rigid ones): the same actions give
similar, not equal, outcomes; the environments page measures how close.

## Action space

`Box(-1, 1, (9,), float32)`: joint torques as a fraction of the motors' 0.36 N m (the actuators'
gear; the control range clips), fingers in the order 0, 120, 240 degrees, joints upper, middle,
lower. Joint limits are the URDF's (MuJoCo's soft limits). Nothing compensates gravity. An action
holding NaN or infinity raises `ValueError` and leaves the env as it was. `structure_id` names the
robot (a hash of the model's bodies, joints and actuators; no factor changes it; it differs from
the pybullet engine's).

## Observation space

`Box(-inf, inf, (31,), float64)`, in the pybullet engine's layout: joint positions (9, rad), joint
velocities (9, rad/s), cube position (3, m), cube orientation (4, quaternion x y z w), cube linear
velocity (3, m/s) and angular velocity (3, rad/s, world frame). No factor is observed directly.
Between sensor refreshes (`perception_frequency` < 1) the last observation is returned again.

## Rewards, termination

Reward: minus the distance (m) from the cube's centre to the goal `{GOAL_XY}` in the table plane,
from the true state. Never terminates; truncated by the registration's time limit.
`info["distance"]` is that distance.

## Starting state

Fingers at joint positions `{REST_POSE}` each, plus uniform noise of `reset_noise_scale` rad;
cube resting on the table, its centre uniform in a disc of radius {SPAWN_RADIUS} m around the arena
centre, random yaw; the same draws from the env's seeded generator as the pybullet engine. The
model's keyframe `experiment_start` (where every `mujoco.rollout` experiment starts) is the rest
pose with the cube resting at the centre.

## Causal factors

{factor_table(TRIFINGER_FACTORS)}

All but `perception_frequency` are model fields (the table's `field` column in the docs names
them); they are written relative to the compiled model, never compounding, and `mj_setConst`
recomputes what depends on them. The cube's geom has contact priority, so `block_friction` is the
friction of every contact the cube makes (cube-table exactly, as in bullet; bullet gives the
fingers' contacts with the cube half of it). Below 0.001 the cube's contacts are frictionless
(MuJoCo's friction cone degenerates there and would throw the cube off the table). `damping` is the finger joints' `dof_damping`.
`block_size` resizes the box where it is, lifted so that a resting cube still rests.

## Interventions

{intervention_table('GalilAI/TriFingerPush-v0', '"block_mass": 0.9', '"block_size": 0.08', '"block_mass": (0.1, 0.9)')}

Pass `engine="mujoco"` to `gym.make` with these. Unknown factors or option keys, values out of
bounds, NaN or infinity and wrong types raise `ValueError` and leave the env as it was. Pickling,
`copy.deepcopy` and `env.unwrapped.clone()` continue the episode identically.

## Arguments

| argument | default | meaning |
|---|---|---|
| `do` | `None` | factor values set at construction |
| `randomize` | `None` | factor name -> `(low, high)` range drawn at every reset |
| `action_repeat` | `10` | physics steps (of 4 ms) per control step (`frame_skip`) |
| `reset_noise_scale` | `0.05` | half-width (rad) of the uniform noise on the initial joint positions |
| `render_mode` | `None` | `"rgb_array"`, `"depth_array"` or `"human"` (Gymnasium's MuJoCo renderer) |
| `width`, `height` | `320`, `240` | image size |

## Version history

* v0: initial release of the MuJoCo engine.
"""
