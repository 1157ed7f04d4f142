"""Steps per second of each GalilAI locomotion env next to its Gymnasium v5 base env.

Both envs step the same pre-drawn actions, measured in alternating rounds in one process; the
figure per env is the best round (least disturbed by the rest of the machine).

    python benchmarks/bench_envs.py [--steps 20000] [--rounds 5]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from _timing import env_steps_per_second  # benchmarks/, the script's own directory

import galilai_envs  # noqa: F401  (registers the GalilAI/* ids)

BASE = {"GalilAI/Hopper-v0": "Hopper-v5", "GalilAI/Walker2d-v0": "Walker2d-v5",
        "GalilAI/HalfCheetah-v0": "HalfCheetah-v5"}


def resets_per_second(env: gym.Env, n: int) -> float:
    start = time.perf_counter()
    for i in range(n):
        env.reset(options={"do": {"mass": 0.5 + i % 10 / 10, "gravity": -9.81}})
    return n / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    print(f"{'env':24s} {'ours steps/s':>13s} {'v5 steps/s':>11s} {'ours/v5':>8s} {'do-resets/s':>12s}")
    for ours_id, base_id in BASE.items():
        ours, base = gym.make(ours_id), gym.make(base_id)
        rng = np.random.default_rng(0)
        actions = rng.uniform(ours.action_space.low, ours.action_space.high,
                              size=(args.steps, *ours.action_space.shape)).astype(np.float32)
        best_ours = best_base = 0.0
        for _ in range(args.rounds):  # alternate so drift in machine load hits both alike
            best_base = max(best_base, env_steps_per_second(base, actions))
            best_ours = max(best_ours, env_steps_per_second(ours, actions))
        print(f"{ours_id:24s} {best_ours:13,.0f} {best_base:11,.0f} {best_ours / best_base:8.3f} "
              f"{resets_per_second(ours, 2000):12,.0f}")


if __name__ == "__main__":
    main()
