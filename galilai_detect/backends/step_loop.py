"""Experiments in any Gymnasium env: a plain Python step loop over deep copies (slow, correct).

A detector keeps its copies of the training envs and runs them again at every detection, and
this backend steps them in place: each rollout of one copy (its reset and every step) holds that
copy's lock (:func:`copy_lock`), so threads sharing a detector, whose searches run the same
training copies, take turns on a copy and never step it together. Every rollout starts from a
reset with the same seed, so turns change no result.
"""

from __future__ import annotations

import copy
import os
import threading
import weakref
from collections.abc import Callable, Sequence

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from galilai_detect.backends.base import (ClosedLoopPolicy, ExperimentBackend, Trajectories, check_compatible,
                                          control_timing)
from galilai_envs.structure import structure_id

__all__ = ["StepLoopBackend"]

#: Every experiment resets its copy with this seed, so all envs start alike and reproducibly.
RESET_SEED = 0
#: Exceptions that mean the arithmetic of a step blew up (e.g. under ``np.errstate(all="raise")``),
#: counted as an unstable rollout; any other exception is a bug and propagates.
DIVERGENCE_ERRORS = (FloatingPointError, OverflowError)
#: MuJoCo's warnings of a diverging simulation (it then resets the data and carries on).
_MUJOCO_INSTABILITY = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                       mujoco.mjtWarning.mjWARN_BADQACC)


_LOCKS: dict[int, threading.Lock] = {}  # by id() of a live copy: copies need be neither hashable nor comparable
_LOCKS_GUARD = threading.Lock()
#: The lock of copies that cannot be weakly referenced (so their lock could never be dropped): one for all.
_SHARED_LOCK = threading.Lock()


def _fresh_locks() -> None:
    """In a forked child (the process pool's workers): locks of its own, none held by a thread of the parent."""
    global _LOCKS, _LOCKS_GUARD, _SHARED_LOCK
    _LOCKS, _LOCKS_GUARD, _SHARED_LOCK = {}, threading.Lock(), threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_fresh_locks)


def copy_lock(env: object) -> threading.Lock:
    """The lock a rollout of ``env`` (a step-loop copy) holds: one per copy, for as long as it lives."""
    key = id(env)
    with _LOCKS_GUARD:
        lock = _LOCKS.get(key)
        if lock is None:
            try:
                weakref.finalize(env, _LOCKS.pop, key, None)
            except TypeError:  # no weak references to it: share one lock (slower, still correct)
                return _SHARED_LOCK
            lock = _LOCKS[key] = threading.Lock()
    return lock


def _instability_warnings(env: gym.Env) -> int:
    """How often MuJoCo has warned of instability in ``env``'s simulation (0 for other envs)."""
    data = getattr(env, "data", None)
    if not isinstance(data, mujoco.MjData):
        return 0
    return sum(int(data.warning[int(w)].number) for w in _MUJOCO_INSTABILITY)


class StepLoopBackend(ExperimentBackend):
    """One ``env.step`` per frame, the way the paper's authors ran their experiments.

    Safe to share across threads: one copy's rollout at a time (see the module docstring).

    The observation of a frame is the env's own observation, flattened. A copy that terminates
    early holds its last observation for the remaining frames (the experiment has no reward to
    chase, so an ended episode is simply an outcome).

    A rollout is unstable (``valid`` False) when the simulation diverges numerically: a NaN or
    infinite observation or reward, a MuJoCo instability warning, or one of
    :data:`DIVERGENCE_ERRORS`. Any other exception the env raises propagates: it is a bug to see,
    not an outcome to score.
    """

    name = "step_loop"
    signature_fields = ("backend", "action shape", "action low", "action high", "observation size",
                        "control timing", "structure id")

    def __init__(self, copies: Sequence[gym.Env], n_workers: int | None = None) -> None:
        super().__init__(copies, n_workers)
        check_compatible(type(self), self.copies)

    @classmethod
    def supports(cls, env: gym.Env) -> bool:
        return isinstance(env.action_space, spaces.Box)

    @classmethod
    def copy_env(cls, env: gym.Env) -> gym.Env:
        if not isinstance(env.action_space, spaces.Box):
            raise ValueError(f"experiments need a continuous (Box) action space, got {env.action_space}")
        return copy.deepcopy(env.unwrapped)

    @staticmethod
    def signature(copy_: gym.Env) -> tuple:
        a = copy_.action_space
        return ("step_loop", a.shape, tuple(np.ravel(a.low).tolist()), tuple(np.ravel(a.high).tolist()),
                spaces.flatdim(copy_.observation_space), control_timing(copy_), structure_id(copy_))

    @property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        a = self.copies[0].action_space
        return np.asarray(a.low, np.float64).ravel(), np.asarray(a.high, np.float64).ravel()

    def rollout(self, actions: np.ndarray) -> Trajectories:
        actions = self._check_actions(actions)
        dtype = self.copies[0].action_space.dtype
        return self._every_row(actions.shape[:2], lambda p, env, out, first: self._run(env, actions[p].astype(dtype), out))

    def rollout_closed_loop(self, policy: ClosedLoopPolicy, params: np.ndarray) -> Trajectories:
        """Closed-loop experiments, one (plan, copy) pair at a time: each step's action is the
        policy's answer to the copy's last observation (one row per call)."""
        params = self._check_params(params)
        steps = params.shape[1]
        low, high = StepLoopBackend.action_bounds.fget(self)  # the env's (a subclass's plans may differ)
        dtype = self.copies[0].action_space.dtype

        def run(p: int, env: gym.Env, out: np.ndarray, first: np.ndarray) -> bool:
            def act(seen: np.ndarray, t: int) -> np.ndarray:
                a = np.asarray(policy(seen[None], params[p, t][None], t), dtype=np.float64)
                if a.shape != (1, len(low)):
                    raise ValueError(f"the policy returned actions of shape {a.shape}, expected {(1, len(low))}")
                return np.clip(np.nan_to_num(a[0], nan=0.0, posinf=0.0, neginf=0.0), low, high).astype(dtype)

            return self._run_policy(env, act, out, first, steps)

        return self._every_row(params.shape[:2], run)

    def _every_row(self, shape: tuple[int, int], run: Callable[[int, gym.Env, np.ndarray, np.ndarray], bool]
                   ) -> Trajectories:
        """For every plan and copy, reset the copy and ``run(plan, copy, frames out, first
        observation)`` (False: it diverged), holding the copy's lock for the whole turn."""
        plans, steps = shape
        dim = spaces.flatdim(self.copies[0].observation_space)
        obs = np.zeros((plans, self.n_envs, steps, dim))
        initial = np.zeros((plans, self.n_envs, dim))
        valid = np.ones((plans, self.n_envs), dtype=bool)
        locks = [copy_lock(env) for env in self.copies]
        for p in range(plans):
            for e, env in enumerate(self.copies):
                with locks[e]:  # another thread may run this copy too: a reset and its steps are one turn
                    first, _ = env.reset(seed=RESET_SEED)
                    initial[p, e] = spaces.flatten(env.observation_space, first)
                    valid[p, e] = run(p, env, obs[p, e], initial[p, e])
        return Trajectories(obs=obs, valid=valid, initial=initial)

    @staticmethod
    def _run_policy(env: gym.Env, act: Callable[[np.ndarray | None, int], np.ndarray], out: np.ndarray,
                    first: np.ndarray | None, steps: int) -> bool:
        """Step the freshly reset ``env`` (whose first observation is ``first``) ``steps`` times,
        each action ``act(last observation, step)``, into ``out``; False if it diverged."""
        warned = _instability_warnings(env)
        seen = first
        try:
            for t in range(steps):
                o, reward, terminated, truncated, _ = env.step(act(seen, t))
                out[t] = seen = spaces.flatten(env.observation_space, o)
                if not (np.isfinite(out[t]).all() and np.isfinite(np.asarray(reward, dtype=np.float64)).all()):
                    return False
                if terminated or truncated:
                    out[t + 1 :] = out[t]
                    break
        except DIVERGENCE_ERRORS:
            return False
        return _instability_warnings(env) == warned

    @staticmethod
    def _run(env: gym.Env, actions: np.ndarray, out: np.ndarray) -> bool:
        """Step the freshly reset ``env`` through ``actions`` into ``out``; False if it diverged."""
        return StepLoopBackend._run_policy(env, lambda _, t: actions[t], out, None, len(actions))
