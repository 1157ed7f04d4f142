"""gymnasium-robotics' FetchPush (MuJoCo) with causal factors, working on mujoco 3.x and 4.x.

Needs the ``manipulation`` extra (``pip install "galilai[manipulation]"``) for gymnasium-robotics.

gymnasium-robotics 1.4.2 cannot build its Fetch envs on mujoco 4: its ``mujoco_utils`` checks a
joint's type with ``model.jnt_type[j] in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE)``.
Membership tests compare ``enum == numpy.int32``; mujoco 4's enums answer ``False`` to that (where
``numpy.int32 == enum`` is still ``True``), so the assertion fails for every hinge and slide joint.
The env reaches those helpers through its ``_utils`` attribute, which it sets to the
``mujoco_utils`` module. :class:`FetchMujoco4CompatMixin` turns that attribute into a per-instance
view of the module whose four joint accessors (and ``robot_get_obs``, which calls them) compare
joint types as plain ints. Nothing global is patched: ``gymnasium_robotics`` itself is untouched.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from types import ModuleType
from typing import Any, SupportsFloat

import gymnasium as gym
import mujoco
import numpy as np

from galilai_envs.factors import factor_table, intervention_table
from galilai_envs.fetch_factors import FETCH_FACTORS, FetchFactorWriter
from galilai_envs.mujoco_env import MujocoFactorsMixin
from galilai_envs.quiet import import_without_notices

try:
    # gymnasium-robotics prints a notice about its AdroitHand envs' rewards on import (none is used here)
    MujocoFetchPushEnv = import_without_notices("gymnasium_robotics.envs.fetch.push",
                                                ("AdroitHand",)).MujocoFetchPushEnv
except ImportError as err:  # pragma: no cover - exercised in a subprocess by the tests
    raise gym.error.DependencyNotInstalled(
        f"{err}. GalilAI/FetchPush-v0 needs gymnasium-robotics: "
        'install the manipulation extra, pip install "galilai[manipulation]"'
    ) from err

__all__ = ["FETCH_FACTORS", "CausalFetchPushEnv", "FetchMujoco4CompatMixin", "JointTypeSafeUtils"]

# Address width of a joint in qpos and in qvel, by joint type (free, ball, slide, hinge).
_QPOS_WIDTH = {int(mujoco.mjtJoint.mjJNT_FREE): 7, int(mujoco.mjtJoint.mjJNT_BALL): 4,
               int(mujoco.mjtJoint.mjJNT_SLIDE): 1, int(mujoco.mjtJoint.mjJNT_HINGE): 1}
_QVEL_WIDTH = {int(mujoco.mjtJoint.mjJNT_FREE): 6, int(mujoco.mjtJoint.mjJNT_BALL): 3,
               int(mujoco.mjtJoint.mjJNT_SLIDE): 1, int(mujoco.mjtJoint.mjJNT_HINGE): 1}


def _write(buffer: np.ndarray, where: slice, name: str, value: Any) -> None:
    """Write a joint's value into ``buffer[where]``; a non-scalar must have the joint's width."""
    value = np.asarray(value)
    if value.size > 1 and value.shape != (where.stop - where.start,):
        raise ValueError(f"Value has incorrect shape {name}: {value}")
    buffer[where] = value


class JointTypeSafeUtils:
    """gymnasium-robotics' ``mujoco_utils`` module with joint-type checks that work on mujoco 4.

    Every attribute is the module's own, except the joint accessors, which read a joint's type as
    an ``int``. Values are those of the module's functions (on mujoco versions where they work).
    """

    def __init__(self, module: ModuleType) -> None:
        self._module = module

    def __getattr__(self, name: str) -> Any:
        return getattr(self._module, name)

    @staticmethod
    def _joint(model: mujoco.MjModel, name: str) -> int:
        joint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)
        if joint < 0:
            raise ValueError(f"Joint with name '{name}' is not part of the model!")
        return int(joint)

    def _qpos_slice(self, model: mujoco.MjModel, name: str) -> slice:
        joint = self._joint(model, name)
        start = int(model.jnt_qposadr[joint])
        return slice(start, start + _QPOS_WIDTH[int(model.jnt_type[joint])])

    def _qvel_slice(self, model: mujoco.MjModel, name: str) -> slice:
        joint = self._joint(model, name)
        start = int(model.jnt_dofadr[joint])
        return slice(start, start + _QVEL_WIDTH[int(model.jnt_type[joint])])

    def get_joint_qpos(self, model: mujoco.MjModel, data: mujoco.MjData, name: str) -> np.ndarray:
        return data.qpos[self._qpos_slice(model, name)].copy()

    def get_joint_qvel(self, model: mujoco.MjModel, data: mujoco.MjData, name: str) -> np.ndarray:
        return data.qvel[self._qvel_slice(model, name)].copy()

    def set_joint_qpos(self, model: mujoco.MjModel, data: mujoco.MjData, name: str, value: Any) -> None:
        _write(data.qpos, self._qpos_slice(model, name), name, value)

    def set_joint_qvel(self, model: mujoco.MjModel, data: mujoco.MjData, name: str, value: Any) -> None:
        _write(data.qvel, self._qvel_slice(model, name), name, value)

    def robot_get_obs(self, model: mujoco.MjModel, data: mujoco.MjData,
                      joint_names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """Positions and velocities of the joints whose names start with ``robot``."""
        names = [n for n in joint_names if n.startswith("robot")]
        if data.qpos is None or not names:
            return np.zeros(0), np.zeros(0)
        return (np.squeeze(np.array([self.get_joint_qpos(model, data, n) for n in names])),
                np.squeeze(np.array([self.get_joint_qvel(model, data, n) for n in names])))


class FetchMujoco4CompatMixin:
    """Put before a gymnasium-robotics ``MujocoRobotEnv`` class: its ``_utils`` become :class:`JointTypeSafeUtils`.

    The base class assigns ``self._utils = mujoco_utils`` in ``__init__``; this property wraps
    whatever is assigned, for this instance only.
    """

    @property
    def _utils(self) -> Any:
        return self.__dict__["_galilai_utils"]

    @_utils.setter
    def _utils(self, module: ModuleType) -> None:
        wrapped = module if isinstance(module, JointTypeSafeUtils) else JointTypeSafeUtils(module)
        self.__dict__["_galilai_utils"] = wrapped


class CausalFetchPushEnv(MujocoFactorsMixin, FetchMujoco4CompatMixin, MujocoFetchPushEnv):
    # __doc__ is set below the class, from the factor table.

    factor_specs = FETCH_FACTORS
    _writer: FetchFactorWriter

    def __init__(self, do: Mapping[str, float] | None = None,
                 randomize: Mapping[str, tuple[float, float]] | None = None,
                 reward_type: str = "sparse", **kwargs: Any) -> None:
        MujocoFetchPushEnv.__init__(self, reward_type=reward_type, **kwargs)
        gym.utils.EzPickle.__init__(self, do=do, randomize=randomize, reward_type=reward_type, **kwargs)
        self._writer = FetchFactorWriter(self.model)
        # Where the block starts and where goals are drawn (its resting centre), at nominal size.
        block = self._model_names.joint_name2id["object0:joint"]
        self._object_z = int(self.model.jnt_qposadr[block]) + 2  # a free joint's qpos: x, y, z, quaternion
        self._nominal_start_z = float(self.initial_qpos[self._object_z])
        self._nominal_height_offset = float(self.height_offset)
        self._init_factors(do, randomize)

    def _write_factors(self, values: Mapping[str, float]) -> None:
        super()._write_factors(values)
        lift = self._writer.half_edge_change(values)  # the block rests on the table whatever its size
        self.initial_qpos[self._object_z] = self._nominal_start_z + lift
        self.height_offset = self._nominal_height_offset + lift

    # The goal is drawn at reset and kept outside MuJoCo's state: copies carry it beside that state.
    def _get_sim_state(self) -> dict[str, np.ndarray]:  # type: ignore[override]
        return {"mujoco": super()._get_sim_state(), "goal": np.array(self.goal, dtype=np.float64)}

    def _set_sim_state(self, state: dict[str, np.ndarray]) -> None:  # type: ignore[override]
        super()._set_sim_state(state["mujoco"])
        self.goal = np.array(state["goal"], dtype=np.float64)

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], SupportsFloat, bool, bool, dict[str, Any]]:
        """The base env's step, with a Python ``float`` reward and ``bool`` flags."""
        obs, reward, terminated, truncated, info = super().step(action)
        return obs, float(reward), bool(terminated), bool(truncated), info


CausalFetchPushEnv.__doc__ = f"""## Description

gymnasium-robotics' `FetchPush-v4` (MuJoCo): a Fetch arm with a blocked gripper pushes a block to a
goal on the table. It is `MujocoFetchPushEnv` with intervenable causal factors: every keyword
argument of that class keeps working, and with no intervention the env steps exactly like
`FetchPush-v4` (same observations and rewards for the same seed and actions). It also builds on
mujoco 4, where gymnasium-robotics 1.4.2's own Fetch envs fail (see `galilai_envs.fetch`). An
episode is 50 steps of 0.04 s (the registration's `max_episode_steps`, as `FetchPush-v4`).

## Action space

`Box(-1, 1, (4,), float32)`: the gripper's displacement (x, y, z, up to 5 cm per step, through a
mocap weld) and the gripper opening (ignored: the gripper is blocked). An action holding NaN or
infinity raises `ValueError` and leaves the env as it was. `structure_id` names the robot (a hash
of the model's bodies, joints and actuators; no factor changes it).

## Observation space

A goal-env `Dict` (as `FetchPush-v4`):

* `observation`, `Box(-inf, inf, (25,), float64)`: gripper position (3), block position (3), block
  position relative to the gripper (3), finger joint positions (2), block rotation (3, Euler
  angles), block linear velocity relative to the gripper (3) and angular velocity (3), both times
  the step time, gripper linear velocity (3) and finger velocities (2), both times the step time;
* `achieved_goal`, `Box(-inf, inf, (3,), float64)`: the block's position;
* `desired_goal`, `Box(-inf, inf, (3,), float64)`: the goal position.

No factor is observed directly; the block's resting height is half its edge above the table.

## Rewards, termination

Those of `FetchPush-v4`: with `reward_type="sparse"`, -1 while the block is more than 5 cm from the
goal, else 0; with `"dense"`, minus that distance. `compute_reward` is the goal-env function.
Returned as a Python `float`; never terminates; truncated by the time limit.
`info["is_success"]` as in the base env.

## Causal factors

{factor_table(FETCH_FACTORS)}

Values apply to the nominal (compiled) model, never compounding; after mass or size changes
MuJoCo's derived constants are recomputed (`mj_setConst`). `block_size` scales the block's box
(its collision bounds with it) and its inertia; its starting height and the height at which goals
are drawn move with its half-edge, so it starts resting on the table and goals stay reachable.
`block_friction` is written into the block's and the table's geoms, since MuJoCo takes the larger
friction of two geoms in contact; contacts of the block with the gripper see `max(1, value)`.
`damping` scales the seven arm joints' damping (the arm follows the mocap target through them).

## Interventions

{intervention_table('GalilAI/FetchPush-v0', '"block_mass": 4.0', '"block_friction": 0.3', '"block_mass": (1.0, 3.0)')}

Unknown factors or option keys, values out of bounds, NaN or infinity and wrong types raise
`ValueError` and leave the env as it was. Pickling and `copy.deepcopy` keep factors, episode and goal.

## Arguments

| argument | default | meaning |
|---|---|---|
| `do` | `None` | factor values set at construction |
| `randomize` | `None` | factor name -> `(low, high)` range drawn at every reset |
| `reward_type` | `"sparse"` | `"sparse"` or `"dense"`, as `FetchPush-v4` |
| `**kwargs` | | passed to `MujocoFetchPushEnv` (`render_mode`, `width`, `height`, ...) |

## Version history

* v0: initial release, on gymnasium-robotics' `FetchPush-v4`.
"""
