"""Timing helpers shared by the benchmark scripts (imported from their own directory)."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from mujoco import rollout as mj_rollout


def load_average() -> str:
    """The 1, 5 and 15 minute load averages, for the line beside a benchmark's figures."""
    return "load average " + " / ".join(f"{x:.2f}" for x in os.getloadavg()) + " (1 / 5 / 15 min)"


def policy_step_time(env: gym.Env, policy, n: int, seed: int) -> float:
    """Seconds per step of ``policy`` (``obs -> action``) acting in ``env`` for ``n`` steps, the
    policy's own time included, resetting on termination or truncation."""
    obs, _ = env.reset(seed=seed)
    t = time.perf_counter()
    for _ in range(n):
        obs, _, terminated, truncated, _ = env.step(policy(obs))
        if terminated or truncated:
            obs, _ = env.reset()
    return (time.perf_counter() - t) / n


def env_steps_per_second(env: gym.Env, actions: np.ndarray) -> float:
    """Env steps per second over ``actions``, resetting on termination or truncation."""
    env.reset(seed=0)
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return len(actions) / (time.perf_counter() - start)


class PhysicsClock:
    """Adds up the time spent inside ``mujoco.rollout`` while active (benchmark-only instrumentation)."""

    def __init__(self) -> None:
        self.seconds = 0.0
        self._original = mj_rollout.Rollout.rollout

    def __enter__(self) -> PhysicsClock:
        clock, original = self, self._original

        def timed(pool, *args, **kwargs):
            t = time.perf_counter()
            try:
                return original(pool, *args, **kwargs)
            finally:
                clock.seconds += time.perf_counter() - t
        mj_rollout.Rollout.rollout = timed
        return self

    def __exit__(self, *exc: object) -> None:
        mj_rollout.Rollout.rollout = self._original


@dataclass(frozen=True)
class FitAndDetect:
    """Wall and ``mujoco.rollout`` seconds of one fit and one detection, and the detection."""

    fit: float
    detect: float
    fit_physics: float
    detect_physics: float
    detection: Any


def time_fit_and_detect(detector: Any, train: list[gym.Env], test: gym.Env, seed: int = 0) -> FitAndDetect:
    """``detector.fit(train, seed=seed)`` then ``detector.detect(test)``, each timed on the wall
    clock and under a :class:`PhysicsClock`."""
    with PhysicsClock() as fit_clock:
        t = time.perf_counter()
        detector.fit(train, seed=seed)
        fit = time.perf_counter() - t
    with PhysicsClock() as detect_clock:
        t = time.perf_counter()
        detection = detector.detect(test)
        detect = time.perf_counter() - t
    return FitAndDetect(fit, detect, fit_clock.seconds, detect_clock.seconds, detection)
