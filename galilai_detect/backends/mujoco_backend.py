"""MuJoCo experiments with ``mujoco.rollout``: every (plan, env) pair of a batch in one threaded C call."""

from __future__ import annotations

import copy
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.envs.mujoco.mujoco_env import MujocoEnv
from mujoco import rollout as mj_rollout

from galilai_detect.backends.base import (ClosedLoopPolicy, ExperimentBackend, Trajectories, check_compatible,
                                          npz_bytes)
from galilai_envs.mujoco_env import EXPERIMENT_KEYFRAME
from galilai_envs.perception import held_steps
from galilai_envs.structure import mujoco_structure_id

__all__ = ["MujocoCopy", "MujocoBackend"]

_STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS
#: The names of a copy's files: ``train_<i>.mjb`` and ``train_<i>.npz``.
_COPY_FILE = re.compile(r"train_\d+\.(mjb|npz)")
#: The first int32 of every MJB file (MuJoCo's ``ID`` in its binary model format).
_MJB_MAGIC = 54321


def model_bytes(model: mujoco.MjModel, name: str = "the model") -> bytes:
    """``model`` as MuJoCo's binary model file, checked to read back as the same model.

    ``mj_saveModel`` only warns when it cannot write a file: serialised to memory and read back
    here, a model that was not written raises ``OSError`` naming ``name`` instead."""
    buffer = np.zeros(mujoco.mj_sizeModel(model), np.uint8)
    try:
        mujoco.mj_saveModel(model, None, buffer)
    except Exception as exc:  # mujoco.FatalError: a buffer MuJoCo cannot write
        raise OSError(f"could not write {name}: MuJoCo's mj_saveModel failed ({exc})") from exc
    data = buffer.tobytes()
    if len(data) < 4 or int(np.frombuffer(data[:4], np.int32)[0]) != _MJB_MAGIC:
        raise OSError(f"could not write {name}: MuJoCo's mj_saveModel wrote no model")
    try:
        back = mujoco.MjModel.from_binary_path(name, {name: data})
    except Exception as exc:
        raise OSError(f"could not write {name}: the model MuJoCo wrote does not read back ({exc})") from exc
    again = np.zeros(mujoco.mj_sizeModel(back), np.uint8)
    mujoco.mj_saveModel(back, None, again)
    if again.tobytes() != data:
        raise OSError(f"could not write {name}: the model MuJoCo wrote reads back as another model")
    return data


@dataclass
class MujocoCopy:
    """A black-box copy of a MuJoCo env: its compiled model, initial state and control timing."""

    model: mujoco.MjModel
    initial_state: np.ndarray  # full physics state, as mujoco.rollout takes it
    frame_skip: int
    action_low: np.ndarray
    action_high: np.ndarray
    #: Sensor refreshes per env step: an env that holds its observations between refreshes
    #: (``sensor_rate`` < 1) shows the same held frames in its experiments.
    sensor_rate: float = 1.0


class MujocoBackend(ExperimentBackend):
    """Rollouts of Gymnasium ``MujocoEnv``s (action = ``ctrl``, held for ``frame_skip`` substeps).

    The observation of a frame is the physical state after the env step, ``[qpos, qvel]``: the
    env's own observation plus what it hides, notably the root's absolute position, which the
    paper found decisive. An env whose sensors refresh only on some steps (its ``sensor_rate``,
    e.g. TriFinger's ``perception_frequency``) shows the state of its last refresh in between, as
    its own observations do (:func:`~galilai_envs.perception.held_steps`). Every experiment
    starts from the model's initial state (``qpos0``, at rest, or its keyframe
    :data:`~galilai_envs.mujoco_env.EXPERIMENT_KEYFRAME` if it has one), so results depend on
    nothing but the model and the actions.
    """

    name = "mujoco"
    signature_fields = ("backend", "nq (position coordinates)", "nv (velocity coordinates)", "nu (actuators)",
                        "na (actuator activations)", "action low", "action high", "control timing", "structure id")

    def __init__(self, copies: Sequence[MujocoCopy], n_workers: int | None = None) -> None:
        super().__init__(copies, n_workers)
        check_compatible(type(self), self.copies)
        first = self.copies[0]
        self._frame_skip = first.frame_skip
        m = first.model
        time_size = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_TIME)
        self._time = slice(0, time_size)
        self._qpos_qvel = slice(time_size, time_size + m.nq + m.nv)
        self._timestep = np.array([c.model.opt.timestep for c in self.copies])
        self._nthread = max(1, n_workers or os.cpu_count() or 1)
        self._datas = [mujoco.MjData(m) for _ in range(self._nthread)]
        self._pool: mj_rollout.Rollout | None = None

    # -- copies ------------------------------------------------------------------------------
    @classmethod
    def supports(cls, env: gym.Env) -> bool:
        return isinstance(env.unwrapped, MujocoEnv)

    @classmethod
    def copy_env(cls, env: gym.Env) -> MujocoCopy:
        base = env.unwrapped
        if not isinstance(base, MujocoEnv):
            raise ValueError(f"{type(base).__name__} is not a Gymnasium MujocoEnv")
        model = copy.copy(base.model)  # an independent deep copy of the compiled model
        data = mujoco.MjData(model)  # fresh data: the model's initial state, at rest
        if EXPERIMENT_KEYFRAME in [model.key(k).name for k in range(model.nkey)]:
            mujoco.mj_resetDataKeyframe(model, data, model.key(EXPERIMENT_KEYFRAME).id)
        state = np.empty(mujoco.mj_stateSize(model, _STATE))
        mujoco.mj_getState(model, data, state, _STATE)
        box = base.action_space
        return MujocoCopy(model, state, int(base.frame_skip), np.asarray(box.low, np.float64).copy(),
                          np.asarray(box.high, np.float64).copy(), float(getattr(base, "sensor_rate", 1.0)))

    @classmethod
    def dump_copies(cls, copies: Sequence[MujocoCopy]) -> dict[str, bytes]:
        """Each copy as ``train_<i>.mjb`` (MuJoCo's binary model, checked to read back as the copy's
        model) and ``train_<i>.npz`` (state, timing)."""
        files = {}
        for i, c in enumerate(copies):
            files[f"train_{i}.mjb"] = model_bytes(c.model, f"train_{i}.mjb")
            files[f"train_{i}.npz"] = npz_bytes({"initial_state": c.initial_state, "frame_skip": c.frame_skip,
                                                 "action_low": c.action_low, "action_high": c.action_high,
                                                 "sensor_rate": c.sensor_rate})
        return files

    @classmethod
    def copy_files(cls, n: int) -> list[str]:
        return [f"train_{i}.{ext}" for i in range(n) for ext in ("mjb", "npz")]

    @classmethod
    def is_copy_file(cls, name: str) -> bool:
        return _COPY_FILE.fullmatch(name) is not None

    @classmethod
    def load_copies(cls, directory: Path, n: int) -> list[MujocoCopy]:
        copies = []
        for i in range(n):
            name = f"train_{i}.npz"
            with np.load(directory / name, allow_pickle=False) as z:
                missing = {"initial_state", "frame_skip", "action_low", "action_high"} - set(z.files)
                if missing:
                    raise ValueError(f"{name} lacks {sorted(missing)}")
                initial, frame_skip, low, high = z["initial_state"], z["frame_skip"], z["action_low"], z["action_high"]
                rate = z["sensor_rate"] if "sensor_rate" in z.files else np.float64(1.0)  # older saves: every step
            try:
                model = mujoco.MjModel.from_binary_path(str(directory / f"train_{i}.mjb"))
            except Exception as exc:  # MuJoCo's own message says little: name the file
                raise ValueError(f"train_{i}.mjb is not a MuJoCo model ({exc})") from exc
            size = mujoco.mj_stateSize(model, _STATE)
            if initial.shape != (size,) or not np.isfinite(initial).all():
                raise ValueError(f"{name}: the initial state must be {size} finite numbers, got shape {initial.shape}")
            if frame_skip.shape != () or not np.issubdtype(frame_skip.dtype, np.integer) or int(frame_skip) < 1:
                raise ValueError(f"{name}: frame_skip must be a positive integer, got {frame_skip!r}")
            for bound in (low, high):
                if bound.shape != (model.nu,) or not np.isfinite(bound).all():
                    raise ValueError(f"{name}: action bounds must be {model.nu} finite numbers, got shape {bound.shape}")
            if not (low <= high).all():
                raise ValueError(f"{name}: an action's lower bound exceeds its upper bound")
            if rate.shape != () or not 0.0 < float(rate) <= 1.0:
                raise ValueError(f"{name}: sensor_rate must be a number in (0, 1], got {rate!r}")
            copies.append(MujocoCopy(model, initial, int(frame_skip), low, high, float(rate)))
        return copies

    @staticmethod
    def signature(copy_: MujocoCopy) -> tuple:
        m = copy_.model
        # The robot's structure too: equal sizes and bounds do not make the same robot.
        return ("mujoco", m.nq, m.nv, m.nu, m.na, tuple(copy_.action_low.tolist()), tuple(copy_.action_high.tolist()),
                ("frame_skip", copy_.frame_skip), mujoco_structure_id(m))

    @property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.copies[0].action_low, self.copies[0].action_high

    # -- experiments ---------------------------------------------------------------------------
    def rollout_inputs(self, actions: np.ndarray) -> tuple[list[mujoco.MjModel], np.ndarray, np.ndarray]:
        """The models, initial states and substep controls of one batch, row = plan * envs + env."""
        # Rounded to the env's float32 actions, so a rollout here equals stepping the env itself.
        actions = self._check_actions(actions).astype(np.float32).astype(np.float64)
        plans = actions.shape[0]
        models = [c.model for c in self.copies] * plans
        initial = np.tile(np.stack([c.initial_state for c in self.copies]), (plans, 1))
        control = np.repeat(actions, self._frame_skip, axis=1)  # hold each action for frame_skip substeps
        control = np.repeat(control, self.n_envs, axis=0)  # (plans * envs, substeps, nu)
        return models, initial, control

    def rollout(self, actions: np.ndarray) -> Trajectories:
        models, initial, control = self.rollout_inputs(actions)
        plans, steps = actions.shape[0], actions.shape[1]
        if self._pool is None:
            self._pool = mj_rollout.Rollout(nthread=self._nthread)
        state, _ = self._pool.rollout(models, self._datas, initial, control)
        frames = state[:, self._frame_skip - 1 :: self._frame_skip]  # state after each env step
        obs = np.ascontiguousarray(frames[..., self._qpos_qvel]).reshape(plans, self.n_envs, steps, -1)
        start = initial[:, self._qpos_qvel].reshape(plans, self.n_envs, -1)
        for e, c in enumerate(self.copies):
            if c.sensor_rate < 1.0:  # the env's observation hold: frame t shows the state of its last refresh
                held = held_steps(c.sensor_rate, steps)
                with_start = np.concatenate([start[:, e, None], obs[:, e]], axis=1)
                obs[:, e] = with_start[:, held]
        return Trajectories(obs=obs, valid=self._valid(initial, frames, plans), initial=start)

    def _valid(self, initial: np.ndarray, frames: np.ndarray, plans: int) -> np.ndarray:
        """``(plans, envs)``: whether each row's states after every env step stayed finite and on time.

        MuJoCo resets a diverging simulation to its initial state and carries on, so a jump back
        in time marks instability as surely as a NaN does."""
        steps = frames.shape[1]
        dt = np.tile(self._timestep, plans)[:, None] * self._frame_skip
        expected = initial[:, None, 0] + dt * np.arange(1, steps + 1)
        on_time = np.isclose(frames[..., self._time.start], expected, rtol=0, atol=1e-9)
        finite = np.isfinite(frames).all(axis=2)
        return (on_time & finite).all(axis=1).reshape(plans, self.n_envs)

    def rollout_closed_loop(self, policy: ClosedLoopPolicy, params: np.ndarray) -> Trajectories:
        """Closed-loop experiments: ``mujoco.rollout`` one env step at a time for every (plan, copy)
        pair at once, the policy's actions computed between steps from what each copy's sensors
        show (its observation hold included). Every step starts with a zero solver warm start, so
        results depend on neither threads nor batch order."""
        params = self._check_params(params)
        plans, steps = params.shape[:2]
        rows = plans * self.n_envs
        models = [c.model for c in self.copies] * plans
        initial = np.tile(np.stack([c.initial_state for c in self.copies]), (plans, 1))
        per_row = np.repeat(params, self.n_envs, axis=0)  # row = plan * envs + env
        low, high = self.copies[0].action_low, self.copies[0].action_high  # the actuators' (a subclass's plans may differ)
        nu = len(low)
        # the step each row's sensors last refreshed at, after every step (0: the start)
        shown_at = np.stack([held_steps(c.sensor_rate, steps) if c.sensor_rate < 1.0 else np.arange(1, steps + 1)
                             for c in self.copies])
        shown_at = np.tile(shown_at, (plans, 1))  # (rows, steps)
        history = np.empty((rows, steps + 1, self._qpos_qvel.stop - self._qpos_qvel.start))
        history[:, 0] = initial[:, self._qpos_qvel]
        frames = np.empty((rows, steps, initial.shape[1]))
        warmstart = np.zeros((rows, self.copies[0].model.nv))
        if self._pool is None:
            self._pool = mj_rollout.Rollout(nthread=self._nthread)
        state, seen, everyone = initial, history[:, 0], np.arange(rows)
        for t in range(steps):
            action = np.asarray(policy(seen, per_row[:, t], t), dtype=np.float64)
            if action.shape != (rows, nu):
                raise ValueError(f"the policy returned actions of shape {action.shape}, expected {(rows, nu)}")
            # a diverged row's actions are meaningless (the row is marked invalid below): keep them finite
            action = np.clip(np.nan_to_num(action, nan=0.0, posinf=0.0, neginf=0.0), low, high)
            control = np.repeat(action.astype(np.float32).astype(np.float64)[:, None], self._frame_skip, axis=1)
            out, _ = self._pool.rollout(models, self._datas, state, control, initial_warmstart=warmstart)
            state = out[:, -1]
            frames[:, t] = state
            history[:, t + 1] = state[:, self._qpos_qvel]
            seen = history[everyone, shown_at[:, t]]
        obs = np.ascontiguousarray(history[everyone[:, None], shown_at]).reshape(plans, self.n_envs, steps, -1)
        return Trajectories(obs=obs, valid=self._valid(initial, frames, plans),
                            initial=history[:, 0].reshape(plans, self.n_envs, -1))

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None
