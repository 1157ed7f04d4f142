"""A TriFinger robot pushing a cube (pybullet), after CausalWorld's pushing task, with causal factors.

Needs the ``manipulation`` extra (``pip install "galilai[manipulation]"``): pybullet, and the
TriFinger Pro URDF and meshes from the ``robot-properties-fingers`` distribution. That package is
located with :func:`importlib.util.find_spec` and never imported (importing it pulls in pinocchio).
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from galilai_envs.factors import CausalFactorsMixin, check_action, factor_table, intervention_table
from galilai_envs.perception import refresh
from galilai_envs.quiet import import_without_notices
from galilai_envs.structure import hash_structure
from galilai_envs.trifinger_factors import (
    EXTRA_HINT,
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

try:
    pb = import_without_notices("pybullet", ("pybullet build time",))  # printed on every import
except ImportError as err:  # pragma: no cover - exercised in a subprocess by the tests
    raise gym.error.DependencyNotInstalled(
        f"{err}. GalilAI/TriFingerPush-v0 needs pybullet and robot-properties-fingers: {EXTRA_HINT}"
    ) from err

__all__ = ["TRIFINGER_FACTORS", "CausalTriFingerPushEnv", "trifinger_assets", "SIM_TIMESTEP", "MAX_TORQUE",
           "REST_POSE", "SPAWN_RADIUS", "GOAL_XY"]

#: Cube bodies an env makes (one per reset) before it rebuilds its whole scene (see ``_reset_episode``).
SCENE_REBUILD_PERIOD = 256


def _cube_quat(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0))


class _Client:
    """One pybullet physics server in DIRECT mode, disconnected on ``close`` or garbage collection.

    Held by the env so that an env rebuilt by unpickling (which takes over another instance's
    attributes) keeps the server alive exactly as long as some env refers to it.
    """

    def __init__(self) -> None:
        self.id: int = pb.connect(pb.DIRECT)

    def close(self) -> None:
        if self.id >= 0:
            if pb.isConnected(self.id):
                pb.disconnect(self.id)
            self.id = -1

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: the module may already be gone
            pass


class CausalTriFingerPushEnv(CausalFactorsMixin, gym.Env[np.ndarray, np.ndarray]):
    # __doc__ is set below the class, from the factor table.

    factor_specs = TRIFINGER_FACTORS
    metadata = {"render_modes": ["rgb_array"], "render_fps": 25}
    #: Frames a GalilAI experiment holds each action: the paper's CausalWorld protocol (6 x 33 = 198).
    experiment_hold = 33

    def __init__(self, do: Mapping[str, float] | None = None,
                 randomize: Mapping[str, tuple[float, float]] | None = None,
                 action_repeat: int = 10, reset_noise_scale: float = 0.05,
                 render_mode: str | None = None, width: int = 320, height: int = 240) -> None:
        check_task_arguments(action_repeat, reset_noise_scale, render_mode, self.metadata["render_modes"])
        self.action_repeat = action_repeat
        self.reset_noise_scale = float(reset_noise_scale)
        self.render_mode = render_mode
        self.width, self.height = int(width), int(height)
        self.dt = SIM_TIMESTEP * action_repeat
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / self.dt))}

        # The factors the simulation reads from the env, nominal until _init_factors writes them.
        self._block_mass = TRIFINGER_FACTORS["block_mass"].nominal
        self._block_friction = TRIFINGER_FACTORS["block_friction"].nominal
        self._damping = TRIFINGER_FACTORS["damping"].nominal
        self._perception_frequency = TRIFINGER_FACTORS["perception_frequency"].nominal

        self._assets = trifinger_assets()
        self._client = _Client()
        self._build_scene()
        self._structure_id = self._scene_structure()  # taken at nominal factors: they cannot change it

        self.action_space = spaces.Box(-1.0, 1.0, shape=(9,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(31,), dtype=np.float64)

        self._phase = 0.0  # the fraction of a sensor refresh accumulated since the last one
        self._held = self._measure()
        gym.utils.EzPickle.__init__(self, do=do, randomize=randomize, action_repeat=action_repeat,
                                    reset_noise_scale=reset_noise_scale, render_mode=render_mode,
                                    width=width, height=height)
        self._init_factors(do, randomize)

    # -- the scene --------------------------------------------------------------------------------
    @property
    def client_id(self) -> int:
        """The pybullet physics client this env owns (``-1`` once closed)."""
        return self._client.id

    @property
    def structure_id(self) -> str:
        """Which robot this env simulates: a short hash of its bullet bodies' names, joints (names,
        types, links, parents) and collision shape types, the same whatever the causal factors are
        (a resized cube is another body of the same kind); ``"trifingerpro-..."``."""
        return self._structure_id

    def _scene_structure(self) -> str:
        cid = self._client.id
        bodies = []
        for i in range(pb.getNumBodies(physicsClientId=cid)):
            body = pb.getBodyUniqueId(i, physicsClientId=cid)
            base, name = (n.decode() for n in pb.getBodyInfo(body, physicsClientId=cid))
            joints = [(info[1].decode(), info[2], info[12].decode(), info[16]) for info in
                      (pb.getJointInfo(body, j, physicsClientId=cid) for j in range(pb.getNumJoints(body, physicsClientId=cid)))]
            shapes = [shape[2] for shape in pb.getCollisionShapeData(body, -1, physicsClientId=cid)]
            bodies.append([base, name, joints, shapes])
        return hash_structure(bodies[0][1], bodies)

    def _build_scene(self) -> None:
        cid = self._client.id
        # Sorted overlapping pairs: the same scene steps the same in every client.
        pb.setPhysicsEngineParameter(fixedTimeStep=SIM_TIMESTEP, deterministicOverlappingPairs=1,
                                     physicsClientId=cid)
        pb.setGravity(0.0, 0.0, TRIFINGER_FACTORS["gravity"].nominal, physicsClientId=cid)
        flags = 0 if self.render_mode else pb.URDF_IGNORE_VISUAL_SHAPES  # visuals cost ~40 ms to load
        self._robot = pb.loadURDF(str(trifinger_urdf(self._assets)), useFixedBase=True,
                                  flags=flags, physicsClientId=cid)
        joints, lower, upper = [], [], []
        for j in range(pb.getNumJoints(self._robot, physicsClientId=cid)):
            info = pb.getJointInfo(self._robot, j, physicsClientId=cid)
            if info[2] == pb.JOINT_REVOLUTE:
                joints.append(j)
                lower.append(info[8])
                upper.append(info[9])
        self._joints = joints
        self.joint_lower, self.joint_upper = np.array(lower), np.array(upper)
        # Free the joints from pybullet's default velocity motors: pure torque control.
        pb.setJointMotorControlArray(self._robot, joints, pb.VELOCITY_CONTROL, forces=[0.0] * len(joints),
                                     physicsClientId=cid)
        # The table: a plane at z = 0 for collisions (the table mesh only for the camera: as a
        # concave trimesh it would cost several times the whole simulation).
        visual = -1
        if self.render_mode:
            visual = pb.createVisualShape(pb.GEOM_MESH, physicsClientId=cid, visualFramePosition=[0, 0, -0.002],
                                          fileName=str(self._assets / "meshes" / "trifinger_table_without_border.stl"),
                                          rgbaColor=[0.8, 0.8, 0.8, 1.0])
        self._table = pb.createMultiBody(0.0, pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=cid),
                                         visual, physicsClientId=cid)
        pb.changeDynamics(self._table, -1, lateralFriction=1.0, physicsClientId=cid)
        self._cube = -1
        self._cube_shapes: dict[float, int] = {}
        self._cube_serial = 0  # bodies created for the cube so far (see _set_sim_state)
        self._cube_size = TRIFINGER_FACTORS["block_size"].nominal
        self._make_cube(self._cube_size, (0.0, 0.0, self._cube_size / 2), _cube_quat(0.0))

    def _make_cube(self, size: float, pos: Any, orn: Any, lin: Any = (0, 0, 0), ang: Any = (0, 0, 0)) -> None:
        """(Re)create the cube body: pybullet cannot resize a collision shape in place."""
        cid = self._client.id
        if self._cube >= 0:
            pb.removeBody(self._cube, physicsClientId=cid)
        half = [size / 2.0] * 3
        # bullet keeps a shape alive after its body is gone: one shape per size, reused.
        if size not in self._cube_shapes:
            self._cube_shapes[size] = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        visual = -1
        if self.render_mode:
            visual = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=[0.9, 0.2, 0.2, 1.0],
                                          physicsClientId=cid)
        self._cube = pb.createMultiBody(TRIFINGER_FACTORS["block_mass"].nominal, self._cube_shapes[size], visual,
                                        basePosition=pos, baseOrientation=orn, physicsClientId=cid)
        pb.resetBaseVelocity(self._cube, lin, ang, physicsClientId=cid)
        self._cube_size = size
        self._cube_serial += 1
        self._apply_cube_dynamics()

    def _apply_cube_dynamics(self) -> None:
        inertia = self._block_mass * self._cube_size ** 2 / 6.0  # solid cube, about any axis through its centre
        pb.changeDynamics(self._cube, -1, mass=self._block_mass, localInertiaDiagonal=[inertia] * 3,
                          lateralFriction=self._block_friction, physicsClientId=self._client.id)

    def _cube_pose(self) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        cid = self._client.id
        pos, orn = pb.getBasePositionAndOrientation(self._cube, physicsClientId=cid)
        lin, ang = pb.getBaseVelocity(self._cube, physicsClientId=cid)
        return pos, orn, lin, ang

    # -- causal factors ---------------------------------------------------------------------------
    def _write_factors(self, values: Mapping[str, float]) -> None:
        self._block_mass = values["block_mass"]
        self._block_friction = values["block_friction"]
        if values["block_size"] != self._cube_size:
            pos, orn, lin, ang = self._cube_pose()
            lift = (values["block_size"] - self._cube_size) / 2.0  # a resting cube keeps resting
            self._make_cube(values["block_size"], (pos[0], pos[1], pos[2] + lift), orn, lin, ang)
        else:
            self._apply_cube_dynamics()
        pb.setGravity(0.0, 0.0, values["gravity"], physicsClientId=self._client.id)
        self._damping = values["damping"]
        self._perception_frequency = values["perception_frequency"]

    def _read_factors(self) -> dict[str, float]:
        cid = self._client.id
        dynamics = pb.getDynamicsInfo(self._cube, -1, physicsClientId=cid)
        shape = pb.getCollisionShapeData(self._cube, -1, physicsClientId=cid)[0]
        return {
            "block_mass": float(dynamics[0]),
            "block_size": float(shape[3][0]),  # a box's dimensions are its full extents
            "block_friction": float(dynamics[1]),
            "damping": float(self._damping),
            "perception_frequency": float(self._perception_frequency),
            "gravity": float(pb.getPhysicsEngineParameters(physicsClientId=cid)["gravityAccelerationZ"]),
        }

    # -- the Gymnasium API ----------------------------------------------------------------------------
    def _measure(self) -> np.ndarray:
        """What the sensors read now: joint positions, velocities, cube pose and velocity."""
        q, qvel = self._joint_state()
        pos, orn, lin, ang = self._cube_pose()
        return np.array([*q, *qvel, *pos, *orn, *lin, *ang], dtype=np.float64)

    def _joint_state(self) -> tuple[list[float], list[float]]:
        states = pb.getJointStates(self._robot, self._joints, physicsClientId=self._client.id)
        return [s[0] for s in states], [s[1] for s in states]

    def _damped(self, torque: np.ndarray, mass: np.ndarray, gain: np.ndarray) -> np.ndarray:
        """Motor torque plus joint damping -d qdot, integrated implicitly over the next physics step.

        With M the joint-space inertia, h the step and f the other known joint forces (gravity,
        Coriolis: minus pybullet's inverse dynamics at zero acceleration), implicit Euler has
        (M + h d I) qdot' = M qdot + h (torque + f); the damping torque applied is -d qdot'. Stable
        at any d, equal to -d qdot while h d is small against M, and a constant torque reaches the
        joint speed torque / d. (pybullet's own ``jointDamping`` is explicit: it diverges on these
        light links above about 0.2 N m s/rad at 250 Hz.)
        """
        q, qvel = self._joint_state()
        bias = np.array(pb.calculateInverseDynamics(self._robot, q, qvel, [0.0] * 9,
                                                    physicsClientId=self._client.id))
        return torque - gain @ (mass @ np.asarray(qvel) + SIM_TIMESTEP * (torque - bias))

    def _goal_distance(self) -> float:
        pos, _ = pb.getBasePositionAndOrientation(self._cube, physicsClientId=self._client.id)
        return math.hypot(pos[0] - GOAL_XY[0], pos[1] - GOAL_XY[1])

    def _reset_episode(self) -> tuple[np.ndarray, dict[str, Any]]:
        """Fingers and a fresh cube at their starting state, drawn from ``self.np_random``."""
        rng = self.np_random
        cid = self._client.id
        # A non-finite world (a NaN that reached bullet some other way than an action) survives
        # resetting the joints and the cube: only a fresh scene clears it.
        poisoned = not np.isfinite(self._measure()).all()
        if poisoned or self._cube_serial >= SCENE_REBUILD_PERIOD:
            # A copy must recreate its cube as often as this env has (see _set_sim_state), and
            # bullet keeps every cube shape: a fresh scene now and then bounds both (~0.1 s).
            pb.resetSimulation(physicsClientId=cid)
            self._build_scene()
            self._write_factors(self._in_force)
        noise = rng.uniform(-self.reset_noise_scale, self.reset_noise_scale, size=9)
        qpos = np.clip(np.tile(REST_POSE, 3) + noise, self.joint_lower, self.joint_upper)
        for joint, q in zip(self._joints, qpos, strict=True):
            pb.resetJointState(self._robot, joint, float(q), 0.0, physicsClientId=cid)
        radius = SPAWN_RADIUS * math.sqrt(rng.uniform())
        angle, yaw = rng.uniform(-math.pi, math.pi, size=2)
        # A fresh cube body every episode: it drops bullet's cached contacts (warm starts) of the
        # last episode, so reset(seed=s) gives the same episode whatever came before.
        self._make_cube(self._cube_size, (radius * math.cos(angle), radius * math.sin(angle), self._cube_size / 2),
                        _cube_quat(float(yaw)))
        self._phase = 0.0
        self._held = self._measure()
        return self._held.copy(), {"distance": self._goal_distance()}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        """Hold the joint torques ``action * 0.36 N m`` for ``action_repeat`` physics steps.

        Raises:
            ValueError: the action holds NaN or infinity (``np.clip`` would pass it on to bullet,
                whose state it would poison); the env is left as it was.
        """
        torque = np.clip(check_action(action).reshape(9), -1.0, 1.0) * MAX_TORQUE
        cid, robot, joints = self._client.id, self._robot, self._joints
        damping = self._damping
        mass = gain = None
        if damping > 0.0:  # the inertia changes little in one control step (40 ms)
            mass = np.array(pb.calculateMassMatrix(robot, self._joint_state()[0], physicsClientId=cid))
            gain = damping * np.linalg.inv(mass + SIM_TIMESTEP * damping * np.eye(9))
        for _ in range(self.action_repeat):
            applied = torque if mass is None else self._damped(torque, mass, gain)
            pb.setJointMotorControlArray(robot, joints, pb.TORQUE_CONTROL, forces=applied, physicsClientId=cid)
            pb.stepSimulation(physicsClientId=cid)
        # Sensors refresh perception_frequency times per control step on average.
        fresh, self._phase = refresh(self._phase, self._perception_frequency)
        if fresh:
            self._held = self._measure()
        distance = self._goal_distance()
        return self._held.copy(), -distance, False, False, self._report_intervention({"distance": distance})

    def _write_factors_mid_episode(self, values: Mapping[str, float]) -> None:
        # pybullet's dynamics writes leave the world's state alone (a resized cube keeps its pose
        # and velocity): no snapshot of the world needed
        self._write_factors(values)

    def render(self) -> np.ndarray | None:
        """An RGB image of the scene (true state, not the held observation) in ``rgb_array`` mode."""
        if self.render_mode != "rgb_array":
            return None
        cid = self._client.id
        view = pb.computeViewMatrixFromYawPitchRoll([0, 0, 0.12], 0.8, 45, -30, 0, 2, physicsClientId=cid)
        proj = pb.computeProjectionMatrixFOV(60, self.width / self.height, 0.01, 3.0, physicsClientId=cid)
        _, _, rgba, _, _ = pb.getCameraImage(self.width, self.height, view, proj, renderer=pb.ER_TINY_RENDERER,
                                             physicsClientId=cid)
        return np.asarray(rgba, dtype=np.uint8).reshape(self.height, self.width, 4)[:, :, :3].copy()

    def close(self) -> None:
        """Disconnect this env's physics client (idempotent)."""
        self._client.close()

    def clone(self) -> CausalTriFingerPushEnv:
        """A fresh env (own physics client) in the same state: factors, episode, generator."""
        import copy
        return copy.deepcopy(self)

    # -- copies: the full bullet state, contacts included ---------------------------------------
    def _get_sim_state(self) -> dict[str, Any]:
        cid = self._client.id
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "state.bullet")
            pb.saveBullet(path, physicsClientId=cid)
            blob = Path(path).read_bytes()
        return {"bullet": blob, "cube_serial": self._cube_serial, "phase": self._phase, "held": self._held.copy()}

    def _set_sim_state(self, state: dict[str, Any]) -> None:
        # bullet restores contacts only onto bodies made the same way: its bookkeeping counts the
        # bodies created so far, so the copy recreates its cube until it has made as many (at most
        # SCENE_REBUILD_PERIOD times, ~0.4 ms each).
        while self._cube_serial < state["cube_serial"]:
            pos, orn, lin, ang = self._cube_pose()
            self._make_cube(self._cube_size, pos, orn, lin, ang)
        with tempfile.TemporaryDirectory() as tmp:
            path = os.path.join(tmp, "state.bullet")
            Path(path).write_bytes(state["bullet"])
            pb.restoreState(fileName=path, physicsClientId=self._client.id)
        self._phase = state["phase"]
        self._held = np.array(state["held"], dtype=np.float64)


CausalTriFingerPushEnv.__doc__ = f"""## Description

The TriFinger Pro robot (three fingers of three joints each, hanging from a holder 0.29 m above a
table) pushes a cube towards a goal on the table, in pybullet, after CausalWorld's pushing task.
The robot's URDF and meshes are those of the `robot-properties-fingers` distribution. The
physics runs at 250 Hz; each control step holds its torques for `action_repeat` = 10 physics
steps (25 Hz control, as CausalWorld); an episode is 250 control steps (10 s, the registration's
`max_episode_steps`). Each env owns its own pybullet physics client (`pybullet.DIRECT`).

The table is a plane at z = 0 (friction 1.0; the table mesh is drawn but does not collide). There
is no arena wall: CausalWorld's boundary mesh as a concave collision shape would cost more than
the rest of the simulation. The fingers do not collide with each other (pybullet's default).

## Action space

`Box(-1, 1, (9,), float32)`: joint torques as a fraction of the motors' 0.36 N m, fingers in the
order 0, 120, 240 degrees, joints upper, middle, lower. Joint limits are the URDF's. Nothing
compensates gravity: a zero action lets the fingers sink. An action holding NaN or infinity raises
`ValueError` and leaves the env as it was (bullet would carry the NaN into every later state); a
world made non-finite some other way is rebuilt at the next reset. `structure_id` names the robot
(a hash of the bullet bodies' joints and links; no factor changes it).

## Observation space

`Box(-inf, inf, (31,), float64)`: joint positions (9, rad), joint velocities (9, rad/s), cube
position (3, m), cube orientation (4, quaternion x y z w), cube linear velocity (3, m/s) and
angular velocity (3, rad/s). No factor is observed directly; the cube's resting height is half its
edge, as on the real robot. Between sensor refreshes (`perception_frequency` < 1) the last
observation is returned again.

## Rewards, termination

Reward: minus the distance (m) from the cube's centre to the goal `{GOAL_XY}` in the table plane,
computed from the true state. Never terminates; truncated by the registration's time limit.
`info["distance"]` is that distance.

## Starting state

Fingers at joint positions `{REST_POSE}` each, plus uniform noise of `reset_noise_scale` rad;
cube resting on the table, its centre uniform in a disc of radius {SPAWN_RADIUS} m around the arena
centre, random yaw. All draws come from the env's seeded generator (`reset(seed=...)`), the same
one the `randomize` draws come from. Each reset builds a fresh cube body, which drops bullet's
cached contacts: `reset(seed=s)` gives the same episode whatever ran before. Every
{SCENE_REBUILD_PERIOD} episodes the env rebuilds its whole scene (about 0.1 s; the physics is the same).

## Causal factors

{factor_table(TRIFINGER_FACTORS)}

`block_size` rebuilds the cube (pybullet cannot resize a shape) at the same place, lifted so that
a resting cube still rests. `block_friction` is the cube's coefficient; bullet multiplies the
coefficients of the two bodies in contact, so it is the cube-table friction exactly (the fingers'
links keep their 0.5). `damping` is applied by the env each physics step (implicitly integrated, so
it stays stable at every value in bounds), on top of the joints' own zero damping. `perception_frequency`
is what the GalilAI paper calls the perception (frame-rate) defect. The nominal values are those of
the paper's CausalWorld experiments: `block_mass` 0.5 and `damping` 0.5 (its in-distribution
values), `block_friction` 0.1 (the value its authors' experiments held friction at). At that
friction one finger pushes cubes of 0.1 to 0.9 kg by distances that fall with the mass; at 0.5 a
single finger's 0.36 N m cannot move a 0.5 kg cube at all.

## Interventions

{intervention_table('GalilAI/TriFingerPush-v0', '"block_mass": 0.9', '"block_size": 0.08', '"block_mass": (0.1, 0.9)')}

Unknown factors or option keys, values out of bounds, NaN or infinity and wrong types raise
`ValueError` and leave the env as it was. Pickling, `copy.deepcopy` and `env.unwrapped.clone()`
give an env with its own physics client that continues the episode identically (the bullet state
is saved with its contacts).

## Arguments

| argument | default | meaning |
|---|---|---|
| `do` | `None` | factor values set at construction |
| `randomize` | `None` | factor name -> `(low, high)` range drawn at every reset |
| `action_repeat` | `10` | physics steps (of 4 ms) per control step |
| `reset_noise_scale` | `0.05` | half-width (rad) of the uniform noise on the initial joint positions |
| `render_mode` | `None` | `"rgb_array"` for `render()` images (pybullet's CPU renderer) |
| `width`, `height` | `320`, `240` | image size |

## Version history

* v0: initial release.
"""
