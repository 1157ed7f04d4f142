"""Passive detectors on Hopper: scoring throughput, the monitor's overhead, detection of a mid-episode shift.

1. Transitions scored per second by each detector in one batch (the PEDM-style detector's
   target: >= 50k/s on this machine).
2. The cost of ``OODMonitorWrapper`` on a policy's step: bare Hopper steps and monitored ones
   (the same policy), interleaved in rounds in the same run, as a ratio of step times; with the
   scripted policy, and with an (untrained) SB3 PPO MLP policy's ``predict`` if SB3 is installed.
3. Detection on 200-step episodes (no early termination, so every episode has the shift) under a
   policy (``--policy``, default ``reference``: the shipped PPO policy with action noise 0.1;
   ``standing``: a PD controller holding the standing pose with action noise): shifts of mass and gravity by x1.5 (severe), x1.2 and x1.1 (minor),
   injected at a random step in [20, 150] by ``ScheduledIntervention``. Per-step AUROC, and per
   aggregate the alarms at a per-episode false-alarm rate of 1% (calibrated on 100 held-out
   in-distribution episodes): the fraction of shifted episodes alarmed after the shift, the
   fraction alarmed before it, the median delay from the shift to the alarm (over the alarmed
   ones), and the fraction of 100 fresh in-distribution episodes that alarm at all.

Every section prints the load average it ran under; the last lines compare the figures with the
targets.

    python benchmarks/bench_passive.py [--quick] [--policy reference|standing|random] [--threads N]
"""

from __future__ import annotations

import argparse
import copy
import os
import time

import gymnasium as gym
import numpy as np
import torch
from _timing import policy_step_time  # benchmarks/, the script's own directory

import galilai_envs  # noqa: F401
from galilai_detect.passive import (
    CUSUM,
    OODMonitorWrapper,
    Raw,
    Transitions,
    WindowMean,
    auroc,
    calibrate_scores,
    collect_transitions,
    first_alarms,
)
from galilai_detect.passive.policies import make_policy
from galilai_detect.registry import make_passive_detector
from galilai_envs import ScheduledIntervention

G = -9.81
SHIFTS = {"mass x1.5": {"mass": 1.5}, "gravity x1.5": {"gravity": 1.5 * G},
          "mass x1.2": {"mass": 1.2}, "gravity x1.2": {"gravity": 1.2 * G},
          "mass x1.1": {"mass": 1.1}, "gravity x1.1": {"gravity": 1.1 * G}}
SEVERE = ("mass x1.5", "gravity x1.5")


def load() -> str:
    return f"load average {os.getloadavg()[0]:.2f}"


def throughput(detector, rows: Transitions, repeats: int = 3) -> float:
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        detector.score(rows)
        best = min(best, time.perf_counter() - t)
    return len(rows) / best


def step_time(env: gym.Env, make_policy_for, n: int, seed: int) -> float:
    """Seconds per step of the policy ``make_policy_for(env, seed)`` acting in ``env`` (policy included)."""
    return policy_step_time(env, make_policy_for(env, seed), n, seed)


def sb3_policy_factory():
    """An untrained SB3 PPO ``MlpPolicy`` as ``policy(obs)``: the cost of a neural policy's step
    (its weights do not change its cost). None without stable-baselines3."""
    try:
        from stable_baselines3 import PPO
    except ImportError:
        return None

    def make(env: gym.Env, seed: int):
        model = PPO("MlpPolicy", env, seed=seed, device="cpu")
        return lambda obs: model.predict(obs, deterministic=True)[0]

    return make


def monitor_overhead(make_env, make_policy_for, detectors: dict, rounds: int, n: int) -> dict[str, float]:
    """Bare and monitored steps alternate round by round, so both see the same machine load."""
    bare: list[float] = []
    monitored: dict[str, list[float]] = {name: [] for name in detectors}
    for r in range(rounds):
        bare.append(step_time(make_env(), make_policy_for, n, r))
        for name, det in detectors.items():  # a threshold never reached: the cost of scoring alone
            monitored[name].append(step_time(OODMonitorWrapper(make_env(), det, 1e300), make_policy_for, n, r))
    b = float(np.median(bare))
    print(f"  bare step (policy + Hopper): {b * 1e6:.0f} us (median of {rounds} rounds of {n} steps)")
    ratios = {}
    for name, times in monitored.items():
        m = float(np.median(times))
        # per round, so that a load change between rounds does not enter the ratio
        ratios[name] = float(np.median(np.array(times) / np.array(bare)))
        print(f"  monitored by {name:10s}: {m * 1e6:.0f} us, +{(m - b) * 1e6:.0f} us; "
              f"step time x{ratios[name]:.2f} of the bare step")
    return ratios


def detection(name: str, det, cal: Transitions, drift_set: Transitions, fresh: Transitions,
              tests: dict[str, Transitions]) -> dict[str, dict[str, float]]:
    """Print and return per shift: AUROC and, per aggregate, hit rate, false alarms and median delay."""
    cal_scores, fresh_scores = det.score(cal), det.score(fresh)
    drift = float(np.quantile(det.score(drift_set), 0.9))  # from episodes kept apart from the calibration's
    aggregates = {"raw": Raw(), "window 5": WindowMean(5), "window 10": WindowMean(10),
                  f"CUSUM (drift {drift:.3g})": CUSUM(drift)}
    calibrations = {a: calibrate_scores(cal_scores, cal, alpha=0.01, per="episode", aggregate=agg)
                    for a, agg in aggregates.items()}
    fresh_alarms = {a: float((first_alarms(fresh_scores, fresh, c) >= 0).mean()) for a, c in calibrations.items()}
    print(f"  {name}: in-distribution episodes that alarm at all ({len(set(fresh.episode.tolist()))} fresh ones): "
          + ", ".join(f"{a} {v:.2f}" for a, v in fresh_alarms.items()))
    results: dict[str, dict[str, float]] = {}
    for shift, test in tests.items():
        scores = det.score(test)
        results[shift] = {"auroc": auroc(scores, test.shifted)}
        print(f"  {name:10s} {shift:13s} per-step AUROC {results[shift]['auroc']:.3f}")
        k = np.array([int(np.argmax(ep.shifted)) for ep in test.episodes()])
        for a, c in calibrations.items():
            alarm = first_alarms(scores, test, c)
            delay = alarm - k
            hit, early = (alarm >= 0) & (delay >= 0), (alarm >= 0) & (delay < 0)
            median = float(np.median(delay[hit])) if hit.any() else float("nan")
            results[shift][a] = median
            results[shift][f"{a} hit"] = float(hit.mean())
            results[shift][f"{a} early"] = float(early.mean())
            results[shift][f"{a} fresh"] = fresh_alarms[a]
            print(f"      {a:22s} alarmed after the shift {hit.mean():.2f}, before it {early.mean():.2f}, "
                  f"median delay {'-' if np.isnan(median) else f'{median:.0f}'} steps")
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small data (a smoke run, not the figures)")
    parser.add_argument("--policy", default="reference",
                        help="a galilai_detect.passive.policies name (default reference)")
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (default 1)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    # --quick: shorter episodes, yet the shift comes after the landing transient of the first ~20 steps
    n_train, n_cal, n_drift, n_fresh, n_test = (30, 99, 5, 20, 10) if args.quick else (100, 100, 20, 100, 50)
    steps = 100 if args.quick else 200
    window = (30, 60) if args.quick else (20, 150)
    print(f"{load()}, torch threads {torch.get_num_threads()}, cores {os.cpu_count()}, policy {args.policy!r}")

    def hopper(**kw) -> gym.Env:
        return gym.make("GalilAI/Hopper-v0", terminate_when_unhealthy=False, max_episode_steps=steps, **kw)

    def collect(env: gym.Env, n: int, seed: int) -> Transitions:
        return collect_transitions(env, make_policy(args.policy, env, seed=seed), n_episodes=n, seed=seed)

    t = time.perf_counter()
    train, cal, drift_set, fresh = (collect(hopper(), n, s) for n, s in
                                    ((n_train, 0), (n_cal, 1), (n_drift, 2), (n_fresh, 4)))
    tests = {s: collect(ScheduledIntervention(hopper(), do, at_step=window), n_test, 3) for s, do in SHIFTS.items()}
    print(f"collected {len(train)} training, {len(cal)} calibration, {len(drift_set)} drift, {len(fresh)} fresh and "
          f"{sum(map(len, tests.values()))} test transitions in {time.perf_counter() - t:.0f} s")

    params = {"pedm": {"epochs": 40}, "gaussian": {}, "knn": {}, "linear": {}}
    detectors = {}
    for name, p in params.items():
        t = time.perf_counter()
        detectors[name] = make_passive_detector(name, p).fit(train)
        print(f"fit {name}: {time.perf_counter() - t:.1f} s ({p or 'defaults'}, {load()})")
    # The same fitted ensemble, scored by its normalised prediction error instead of the NLL.
    detectors["pedm error"] = copy.copy(detectors["pedm"])
    detectors["pedm error"].score_kind = "error"
    detectors = {k: detectors[k] for k in ("pedm", "pedm error", "gaussian", "knn", "linear")}

    print(f"\nbatch scoring ({load()}):")
    rng = np.random.default_rng(0)
    big = cal.select(rng.integers(0, len(cal), 50_000 if not args.quick else 5_000))
    rates = {}
    for name, det in detectors.items():
        rates[name] = throughput(det, big)
        print(f"  {name:10s}: {rates[name]:,.0f} transitions/s ({load()})")

    print(f"\nmonitor overhead, policy {args.policy!r} ({load()}):")
    rounds, n = (2, 300) if args.quick else (20, 500)
    ratios = monitor_overhead(hopper, lambda env, seed: make_policy(args.policy, env, seed=seed), detectors,
                              rounds, n)
    sb3 = sb3_policy_factory()
    if sb3 is None:
        print("  (stable-baselines3 is not installed: no neural policy's step to compare with)")
        sb3_ratios = None
    else:
        print(f"monitor overhead, an SB3 PPO MlpPolicy's predict per step ({load()}):")
        sb3_ratios = monitor_overhead(hopper, sb3, {k: detectors[k] for k in ("pedm", "pedm error", "gaussian", "linear")},
                                      rounds // 2, n)
    row = cal.select([0])
    for name, det in detectors.items():  # the detector's own share of a monitored step
        t = time.perf_counter()
        for _ in range(500):
            det.score_step(row.obs[0], row.actions[0], row.next_obs[0])
        print(f"  {name:10s} score_step alone: {(time.perf_counter() - t) / 500 * 1e6:.0f} us")
    print(f"  ({load()})")

    print(f"\ndetection, policy {args.policy!r}, shift at a random step in {list(window)}, {n_test} episodes per "
          f"shift, per-episode false-alarm rate 1% ({load()}):")
    results = {name: detection(name, det, cal, drift_set, fresh, tests) for name, det in detectors.items()}

    print(f"\ntargets ({load()}):")
    for name in ("pedm", "pedm error"):
        sb3_text = "" if sb3_ratios is None else f", x{sb3_ratios[name]:.2f} with an SB3 MLP policy"
        print(f"  {name} batch scoring: {rates[name]:,.0f} transitions/s (target >= 50,000); monitored step time "
              f"x{ratios[name]:.2f} of the bare step with the {args.policy!r} policy{sb3_text}")
    for name, res in results.items():
        for shift in SEVERE:
            r = res[shift]
            aggs = [a for a in r if a != "auroc" and not a.endswith((" hit", " early", " fresh"))]
            print(f"  {name:10s} {shift:13s} AUROC {r['auroc']:.3f} (target >= 0.9); alarmed after the shift / "
                  f"median delay (target <= 50) / fresh episodes alarmed (1% expected): "
                  + "; ".join(f"{a} {r[f'{a} hit']:.2f} / {r[a]:.0f} / {r[f'{a} fresh']:.2f}" for a in aggs))
    print(f"\n{load()} after; {os.getloadavg()}")


if __name__ == "__main__":
    main()
