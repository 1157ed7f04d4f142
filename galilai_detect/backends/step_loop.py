"""Experiments in any Gymnasium env: a plain Python step loop over deep copies (slow, correct)."""

from __future__ import annotations

import copy
from collections.abc import Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from galilai_detect.backends.base import ExperimentBackend, Trajectories, check_compatible
from galilai_envs.structure import structure_id

__all__ = ["StepLoopBackend"]

#: Every experiment resets its copy with this seed, so all envs start alike and reproducibly.
RESET_SEED = 0


class StepLoopBackend(ExperimentBackend):
    """One ``env.step`` per frame, the way the paper's authors ran their experiments.

    The observation of a frame is the env's own observation, flattened. A copy that terminates
    early holds its last observation for the remaining frames (the experiment has no reward to
    chase, so an ended episode is simply an outcome).
    """

    name = "step_loop"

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
                spaces.flatdim(copy_.observation_space), structure_id(copy_))

    @property
    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        a = self.copies[0].action_space
        return np.asarray(a.low, np.float64).ravel(), np.asarray(a.high, np.float64).ravel()

    def rollout(self, actions: np.ndarray) -> Trajectories:
        actions = self._check_actions(actions)
        plans, steps, _ = actions.shape
        dim = spaces.flatdim(self.copies[0].observation_space)
        obs = np.zeros((plans, self.n_envs, steps, dim))
        initial = np.zeros((plans, self.n_envs, dim))
        valid = np.ones((plans, self.n_envs), dtype=bool)
        dtype = self.copies[0].action_space.dtype
        for p in range(plans):
            for e, env in enumerate(self.copies):
                first, _ = env.reset(seed=RESET_SEED)
                initial[p, e] = spaces.flatten(env.observation_space, first)
                try:
                    for t in range(steps):
                        o, _, terminated, truncated, _ = env.step(actions[p, t].astype(dtype))
                        obs[p, e, t] = spaces.flatten(env.observation_space, o)
                        if terminated or truncated:
                            obs[p, e, t + 1 :] = obs[p, e, t]
                            break
                except Exception:  # a simulator that blows up is an unstable rollout, not a crash
                    valid[p, e] = False
                    continue
                valid[p, e] = bool(np.isfinite(obs[p, e]).all())
        return Trajectories(obs=obs, valid=valid, initial=initial)
