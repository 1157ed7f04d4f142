"""Timing helpers shared by the benchmark scripts (imported from their own directory)."""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np


def env_steps_per_second(env: gym.Env, actions: np.ndarray) -> float:
    """Env steps per second over ``actions``, resetting on termination or truncation."""
    env.reset(seed=0)
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return len(actions) / (time.perf_counter() - start)
