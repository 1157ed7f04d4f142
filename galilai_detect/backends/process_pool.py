"""Experiments in worker processes, each owning its own copies of the envs (for pybullet envs).

pybullet steps one simulation per call and holds the GIL, so the batch is split across processes
instead of threads: each worker unpickles every env copy once, at start, and then runs its share
of the plans with the step loop of :class:`~galilai_detect.backends.step_loop.StepLoopBackend`.
Every experiment starts from a reset with the same seed, so results do not depend on how the
plans are split or on the number of workers.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from galilai_detect.backends.base import (ClosedLoopPolicy, ExperimentBackend, Trajectories, check_compatible,
                                          control_timing)
from galilai_detect.backends.step_loop import StepLoopBackend
from galilai_envs.structure import structure_id

__all__ = ["PickledCopy", "ProcessPoolBackend"]


@dataclass(frozen=True)
class PickledCopy:
    """A black-box copy of an env: its pickle (the env's own serialisation), its spaces, its
    robot's :func:`~galilai_envs.structure.structure_id` (``None`` if the env has none) and its
    :func:`~galilai_detect.backends.base.control_timing`."""

    blob: bytes
    action_low: tuple[float, ...]
    action_high: tuple[float, ...]
    obs_dim: int
    structure_id: str | None = None
    timing: tuple[str, int] | None = None


_WORKER: StepLoopBackend | None = None


def _start_worker(blobs: list[bytes]) -> None:
    global _WORKER
    _WORKER = StepLoopBackend([pickle.loads(b) for b in blobs])


def _run(actions: np.ndarray) -> Trajectories:
    assert _WORKER is not None
    return _WORKER.rollout(actions)


def _run_closed_loop(policy: ClosedLoopPolicy, params: np.ndarray) -> Trajectories:
    assert _WORKER is not None
    return _WORKER.rollout_closed_loop(policy, params)


def _context() -> multiprocessing.context.BaseContext:
    """'fork' where there is one: it starts in milliseconds and needs no ``if __name__ ==
    "__main__"`` guard in the user's script. It is safe here because the workers only step
    pybullet (or other pure-Python) envs: a forked child inherits none of the parent's threads,
    and measured on Linux, a child that runs torch after its parent has used torch's thread pool
    hangs, while MuJoCo's ``mujoco.rollout`` threads start afresh in the child and work."""
    return multiprocessing.get_context("fork" if "fork" in multiprocessing.get_all_start_methods() else "spawn")


class ProcessPoolBackend(ExperimentBackend):
    """Step loops over env copies in a pool of ``n_workers`` worker processes.

    Picked unasked for pybullet envs (those exposing a pybullet ``client_id``): pybullet holds
    the GIL while it steps, so threads would not help. Any other env with a Box action space
    can ask for it with ``backend="process"``.
    """

    name = "process"
    signature_fields = ("backend", "action low", "action high", "observation size", "control timing",
                        "structure id")

    def __init__(self, copies: Sequence[PickledCopy], n_workers: int | None = None) -> None:
        super().__init__(copies, n_workers)
        check_compatible(type(self), self.copies)
        self._workers = max(1, n_workers or os.cpu_count() or 1)
        self._pool: ProcessPoolExecutor | None = None
        self._local: StepLoopBackend | None = None  # one worker: the step loop runs in this process

    @classmethod
    def supports(cls, env: gym.Env) -> bool:
        return isinstance(env.action_space, spaces.Box)

    @classmethod
    def prefers(cls, env: gym.Env) -> bool:
        return "pybullet" in sys.modules and hasattr(env.unwrapped, "client_id") and cls.supports(env)

    @classmethod
    def copy_env(cls, env: gym.Env) -> PickledCopy:
        base = env.unwrapped
        if not isinstance(base.action_space, spaces.Box):
            raise ValueError(f"experiments need a continuous (Box) action space, got {base.action_space}")
        a = base.action_space
        return PickledCopy(pickle.dumps(base), tuple(np.ravel(a.low).tolist()), tuple(np.ravel(a.high).tolist()),
                           spaces.flatdim(base.observation_space), structure_id(base), control_timing(base))

    @staticmethod
    def signature(copy_: PickledCopy) -> tuple:
        return ("process", copy_.action_low, copy_.action_high, copy_.obs_dim, copy_.timing, copy_.structure_id)

    @property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.asarray(self.copies[0].action_low), np.asarray(self.copies[0].action_high)

    def rollout(self, actions: np.ndarray) -> Trajectories:
        actions = self._check_actions(actions)
        if self._workers == 1:  # a pool of one only adds a process and the pickling of every batch
            return self._local_loop().rollout(actions)
        return self._map(_run, actions)

    def rollout_closed_loop(self, policy: ClosedLoopPolicy, params: np.ndarray) -> Trajectories:
        """The step loop's closed-loop experiments, the plans split over the workers; ``policy``
        goes to each worker pickled (``ValueError`` if it does not pickle)."""
        params = self._check_params(params)
        if self._workers == 1:
            return self._local_loop().rollout_closed_loop(policy, params)
        try:
            pickle.dumps(policy)
        except Exception as e:  # a lambda or a closure: the user's to fix, before any worker starts
            raise ValueError(f"a closed-loop policy run in worker processes must pickle ({e}); define it as a "
                             "module-level function or a class instance, or use n_workers=1") from e
        return self._map(_run_closed_loop, params, policy)

    def _local_loop(self) -> StepLoopBackend:
        if self._local is None:
            self._local = StepLoopBackend([pickle.loads(c.blob) for c in self.copies])
        return self._local

    def _map(self, run: Callable[..., Trajectories], rows: np.ndarray, *before: object) -> Trajectories:
        """``run(*before, chunk)`` on the workers for chunks of the plans, joined in order."""
        if self._pool is None:
            self._pool = ProcessPoolExecutor(self._workers, mp_context=_context(),
                                             initializer=_start_worker, initargs=([c.blob for c in self.copies],))
        chunks = [c for c in np.array_split(rows, min(self._workers, len(rows))) if len(c)]
        parts = list(self._pool.map(run, *([b] * len(chunks) for b in before), chunks))
        return Trajectories(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("obs", "valid", "initial")))

    def close(self) -> None:
        if self._local is not None:
            for env in self._local.copies:
                env.close()  # its own simulator client
            self._local = None
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
