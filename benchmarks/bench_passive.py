"""Passive detectors on Hopper: scoring throughput, the monitor's overhead, detection of a mid-episode shift.

1. Transitions scored per second by each detector in one batch (the PEDM-style detector's
   target: >= 50k/s on two cores).
2. The cost of ``OODMonitorWrapper`` on a policy's step: bare Hopper steps and monitored ones,
   interleaved in rounds in the same run, as a ratio.
3. Detection with a random policy on 200-step episodes (no early termination, so every episode
   has the shift): a severe shift (mass x1.5, gravity x1.5) injected at a random step in
   [20, 150] by ``ScheduledIntervention``. Per-step AUROC, and per aggregate the alarms at a
   per-episode false-alarm rate of 1% (calibrated on 100 held-out in-distribution episodes):
   the fraction of shifted episodes alarmed after the shift, the fraction alarmed before it
   (false alarms) and the median delay from the shift to the alarm (over the alarmed ones).

    python benchmarks/bench_passive.py [--quick] [--threads N]
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym
import numpy as np
import torch

import galilai_envs  # noqa: F401
from galilai_detect.passive import (
    CUSUM,
    OODMonitorWrapper,
    RandomPolicy,
    Raw,
    Transitions,
    WindowMean,
    auroc,
    calibrate_scores,
    collect_transitions,
    first_alarms,
)
from galilai_detect.registry import make_passive_detector
from galilai_envs import ScheduledIntervention

STEPS = 200
SHIFTS = {"mass x1.5": {"mass": 1.5}, "gravity x1.5": {"gravity": -9.81 * 1.5}}


def hopper(**kwargs) -> gym.Env:
    return gym.make("GalilAI/Hopper-v0", terminate_when_unhealthy=False, max_episode_steps=STEPS, **kwargs)


def throughput(detector, rows: Transitions, repeats: int = 3) -> float:
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        detector.score(rows)
        best = min(best, time.perf_counter() - t)
    return len(rows) / best


def step_rate(env: gym.Env, n: int, seed: int) -> float:
    policy = RandomPolicy(env.action_space, seed=seed)
    obs, _ = env.reset(seed=seed)
    t = time.perf_counter()
    for _ in range(n):
        obs, _, terminated, truncated, _ = env.step(policy(obs))
        if terminated or truncated:
            obs, _ = env.reset()
    return n / (time.perf_counter() - t)


def monitor_overhead(detectors: dict, threshold: float, rounds: int, n: int) -> None:
    """Bare and monitored steps alternate round by round, so both see the same machine load."""
    bare: list[float] = []
    monitored: dict[str, list[float]] = {name: [] for name in detectors}
    for r in range(rounds):
        bare.append(step_rate(hopper(), n, r))
        for name, det in detectors.items():
            monitored[name].append(step_rate(OODMonitorWrapper(hopper(), det, threshold), n, r))
    b = np.median(bare)
    print(f"  bare Hopper: {b:,.0f} steps/s (median of {rounds} rounds of {n} steps)")
    for name, rates in monitored.items():
        m = np.median(rates)
        print(f"  monitored by {name:8s}: {m:,.0f} steps/s; step time x{b / m:.2f} of the bare step")


def detection(name: str, det, cal_scores: np.ndarray, cal: Transitions, drift_scores: np.ndarray,
              tests: dict[str, Transitions]) -> None:
    drift = float(np.quantile(drift_scores, 0.95))  # from episodes kept apart from the calibration's
    aggregates = {"raw": Raw(), "window 10": WindowMean(10), f"CUSUM (drift {drift:.3g})": CUSUM(drift)}
    calibrations = {a: calibrate_scores(cal_scores, cal, false_alarm_rate=0.01, per="episode", aggregate=agg)
                    for a, agg in aggregates.items()}
    for shift, test in tests.items():
        scores = det.score(test)
        print(f"  {name:8s} {shift:13s} per-step AUROC {auroc(scores, test.shifted):.3f}")
        k = np.array([int(np.argmax(ep.shifted)) for ep in test.episodes()])
        for a, c in calibrations.items():
            alarm = first_alarms(scores, test, c)
            delay = alarm - k
            hit, false = (alarm >= 0) & (delay >= 0), (alarm >= 0) & (delay < 0)
            median = f"{np.median(delay[hit]):.0f}" if hit.any() else "-"
            print(f"      {a:22s} alarmed after the shift {hit.mean():.2f}, before it {false.mean():.2f}, "
                  f"median delay {median} steps")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small data (a smoke run, not the figures)")
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (default 1)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    n_train, n_cal, n_drift, n_test = (5, 99, 5, 5) if args.quick else (50, 100, 20, 50)
    steps = 20 if args.quick else STEPS
    print(f"load average {os.getloadavg()}, torch threads {torch.get_num_threads()}, cores {os.cpu_count()}")

    t = time.perf_counter()
    mk = (lambda **kw: gym.make("GalilAI/Hopper-v0", terminate_when_unhealthy=False, max_episode_steps=steps, **kw))
    train = collect_transitions(mk(), n_episodes=n_train, seed=0)
    cal = collect_transitions(mk(), n_episodes=n_cal, seed=1)
    drift_set = collect_transitions(mk(), n_episodes=n_drift, seed=2)
    window = (20, 150) if not args.quick else (5, 15)
    tests = {s: collect_transitions(ScheduledIntervention(mk(), do, at_step=window), n_episodes=n_test, seed=3)
             for s, do in SHIFTS.items()}
    print(f"collected {len(train)} training, {len(cal)} calibration, {len(drift_set)} drift and "
          f"{sum(map(len, tests.values()))} test transitions in {time.perf_counter() - t:.0f} s")

    params = {"pedm": {"epochs": 2 if args.quick else 40}, "gaussian": {}, "knn": {}}
    detectors = {}
    for name, p in params.items():
        t = time.perf_counter()
        detectors[name] = make_passive_detector(name, p).fit(train)
        print(f"fit {name}: {time.perf_counter() - t:.1f} s ({p or 'defaults'})")

    print(f"\nbatch scoring (load average {os.getloadavg()[0]:.2f}):")
    rng = np.random.default_rng(0)
    big = cal.select(rng.integers(0, len(cal), 50_000 if not args.quick else 5_000))
    for name, det in detectors.items():
        print(f"  {name:8s}: {throughput(det, big):,.0f} transitions/s")

    print(f"\nmonitor overhead (load average {os.getloadavg()[0]:.2f}):")
    monitor_overhead(detectors, threshold=1e300,  # never alarms: the cost of scoring alone
                      rounds=3 if not args.quick else 1, n=2000 if not args.quick else 200)

    print(f"\ndetection, random policy, shift at a random step in {list(window)}, {n_test} episodes per shift, "
          f"per-episode false-alarm rate 1% (load average {os.getloadavg()[0]:.2f}):")
    for name, det in detectors.items():
        detection(name, det, det.score(cal), cal, det.score(drift_set), tests)
    print(f"\nload average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
