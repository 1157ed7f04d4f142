"""What every MuJoCo-based env with causal factors shares: a factor writer and full-state copies.

The locomotion envs (:mod:`galilai_envs.locomotion`) and FetchPush (:mod:`galilai_envs.fetch`)
differ only in their factors, hence in their writer, and in what they keep outside MuJoCo's state.
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import cached_property
from typing import Protocol

import mujoco
import numpy as np

from galilai_envs.factors import CausalFactorsMixin
from galilai_envs.structure import mujoco_structure_id

__all__ = ["FULL_STATE", "EXPERIMENT_KEYFRAME", "ModelFactorWriter", "MujocoFactorsMixin"]

#: What a copy restores: MuJoCo's whole integration state (time, positions, velocities,
#: activations, controls, applied forces, the solver's warm start and the mocap bodies' poses,
#: through which Fetch's gripper is driven).
FULL_STATE = mujoco.mjtState.mjSTATE_INTEGRATION
#: A model's keyframe of this name is where the MuJoCo experiment backend starts every experiment
#: (a model without one starts from ``qpos0`` at rest). A hinge's ``qpos0`` is also its reference
#: angle, so a robot whose resting pose is not its zero pose needs the keyframe.
EXPERIMENT_KEYFRAME = "experiment_start"


class ModelFactorWriter(Protocol):
    """Writes factors into an ``MjModel`` and reads them back (``MujocoFactorWriter``, ``FetchFactorWriter``)."""

    def write(self, model: mujoco.MjModel, data: mujoco.MjData, values: Mapping[str, float]) -> None:
        """Write every factor's value into ``model``; ``data`` is scratch space."""

    def read(self, model: mujoco.MjModel) -> dict[str, float]:
        """Read every factor back from ``model``."""


class MujocoFactorsMixin(CausalFactorsMixin):
    """Causal factors for an env that holds a MuJoCo ``model`` and ``data`` (a Gymnasium ``MujocoEnv``,
    a gymnasium-robotics ``MujocoRobotEnv``).

    The env's ``__init__`` sets ``self._writer`` before calling ``_init_factors``. Factors go into
    ``self.model`` only, so stepping is the base env's own ``step`` and costs nothing extra (but
    the check that refuses a non-finite action).
    Pickles and deep copies restore MuJoCo's :data:`FULL_STATE`. :attr:`structure_id` names the robot.
    """

    model: mujoco.MjModel
    data: mujoco.MjData
    _writer: ModelFactorWriter

    @cached_property
    def structure_id(self) -> str:
        """Which robot this env simulates: a short hash of its model's bodies, joints and actuators
        (names, kinds, connections), the same whatever the causal factors are
        (:func:`~galilai_envs.structure.mujoco_structure_id`); e.g. ``"walker2d-..."``. Computed
        once (factors change values in the model, never its structure)."""
        return mujoco_structure_id(self.model)

    def _write_factors(self, values: Mapping[str, float]) -> None:
        self._writer.write(self.model, self.data, values)

    def _read_factors(self) -> dict[str, float]:
        return self._writer.read(self.model)

    def _get_sim_state(self) -> np.ndarray:
        state = np.empty(mujoco.mj_stateSize(self.model, FULL_STATE))
        mujoco.mj_getState(self.model, self.data, state, FULL_STATE)
        return state

    def _set_sim_state(self, state: np.ndarray) -> None:
        mujoco.mj_setState(self.model, self.data, state, FULL_STATE)
        mujoco.mj_forward(self.model, self.data)  # derived quantities (site positions...) for the next obs
