"""What a fit and a detection cost: the previous default, the new one, the active verification, the paper's rule.

Side by side in one run, per robot and seed (the same distribution, mass seen over 0.2-2.0):

* ``previous default``: 9 even training values, the paper's 20 x 20 fit search, ``multi_experiment``,
  the marginal guarantee on 99 probes, no held-out check;
* ``default``: ``GalilAIDetector()`` as shipped (the 2 iterations the views read, the conditional
  guarantee on its probes, the held-out check);
* ``active``: ``GalilAIDetector(statistic="active")`` (the calibrated active verification; its
  probes each run the verification's search);
* ``paper``: ``GalilAIDetector(verdict="paper")`` (the paper's fit and second search, no calibration).

Prints the whole fit's wall time and, timed apart by running them again on the same envs, its
calibration and held-out check (the rest is the placement, the search and the views), the median
detection over ``--detections`` test envs, and the load average. Run
it alone: two cores shared with anything else skew even the ratios.

    python benchmarks/bench_default_cost.py --robots hopper walker2d --seeds 0 1
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym
import numpy as np
import torch

import galilai_envs  # noqa: F401
from galilai_detect import CEMConfig, GalilAIDetector
from galilai_detect.seeding import Stream, derive_seed
from galilai_envs import TaskDistribution

ROBOTS = {"hopper": "GalilAI/Hopper-v0", "walker2d": "GalilAI/Walker2d-v0", "halfcheetah": "GalilAI/HalfCheetah-v0"}
CONFIGS = {
    "previous default": dict(search=CEMConfig(), statistic="multi_experiment", grid_size=9, placement="even",
                             guarantee="marginal", n_check=0),
    "default": dict(),
    "active": dict(),
    "paper": dict(verdict="paper"),
}


def measure(robot: str, seed: int, name: str, detections: int) -> dict[str, float]:
    dist = TaskDistribution(ROBOTS[robot], {"mass": (0.2, 2.0)})
    params = dict(CONFIGS[name], progress=False)
    if name == "active":
        params["statistic"] = "active"
    det = GalilAIDetector(**params)
    t = time.perf_counter()
    det.fit(dist, seed=seed)  # search, views, calibration (and the held-out check) as a user runs it
    total = time.perf_counter() - t
    # the calibration and the check again, on the envs fit(dist) drew, timed apart (the same work)
    calibration = check = 0.0
    cal = det.calibration
    if cal is not None:
        probes = dist.probe_envs(len(cal.probe_statistics), seed=derive_seed(seed, Stream.CALIBRATE),
                                 axes=det.grid_axes)
        t = time.perf_counter()
        det.calibrate(probes)
        calibration = time.perf_counter() - t
        assert det.calibration.probe_statistics == cal.probe_statistics  # the same work as the fit's
        if cal.held_out is not None:
            held = dist.probe_envs(cal.held_out.n, seed=derive_seed(seed, Stream.CHECK), axes=det.grid_axes)
            t = time.perf_counter()
            det.check(held)
            check = time.perf_counter() - t
    rng = np.random.default_rng(seed)
    times = []
    for _ in range(detections):
        env = gym.make(ROBOTS[robot], do={"mass": float(rng.uniform(0.2, 2.0)), "gravity": -9.81 * 0.75})
        t = time.perf_counter()
        det.detect(env)
        times.append(time.perf_counter() - t)
    return {"fit_total": total, "calibration": calibration, "check": check, "detect": float(np.median(times)),
            "probes": len(cal.probe_statistics) if cal is not None else 0,
            "checked": cal.held_out.n if cal is not None and cal.held_out is not None else 0}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robots", nargs="+", default=["hopper", "walker2d"], choices=list(ROBOTS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--detections", type=int, default=5)
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"load average at start {tuple(round(x, 2) for x in os.getloadavg())}")
    print(f"{'robot':10s} {'seed':>4s} {'detector':17s} {'fit, all of it':>14s} {'of which: search':>16s} "
          f"{'calibration':>11s} {'check':>6s} {'probes':>6s} {'checked':>7s} {'detection':>9s}")
    for robot in args.robots:
        for seed in args.seeds:
            for name in args.configs:  # interleaved, so load drifts hit every detector alike
                m = measure(robot, seed, name, args.detections)
                search = m["fit_total"] - m["calibration"] - m["check"]  # with the placement and the views
                print(f"{robot:10s} {seed:4d} {name:17s} {m['fit_total']:13.1f}s {search:15.1f}s "
                      f"{m['calibration']:10.1f}s {m['check']:5.1f}s {m['probes']:6d} {m['checked']:7d} "
                      f"{m['detect']:8.2f}s", flush=True)
    print(f"load average at end {tuple(round(x, 2) for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
