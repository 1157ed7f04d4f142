"""Two attempts at the light-end tail of the calibrated verdict, measured against the default.

Walker2d's misses of 25% gravity and horizontal-gravity shifts gather at the light end of the
mass range, where neighbouring training envs already differ under the fit's experiments as much
as the shift moves the outcome, so in-distribution probes there set a high threshold for all. Per
fit (mass seen, the paper's 20 x 20 search, the default statistic and views), this records for
99 calibration probes, ``--extra`` further probes and the test envs of ``bench_verdict.py``:

* the ``multi_experiment`` statistic (the default verdict's);
* the env's place along the training grid, seen through the learned experiment only (the two
  nearest training envs' indices weighted by distance: no factor value is read);
* the statistic with the extra probes added to the training envs as references (``--references``).

The report compares three conformal verdicts at alpha = 0.05 on the same 99 probes: the default
(marginal), the statistic standardised by its median and MAD among the ``k`` extra probes nearest
in grid place (valid: the extra probes are independent of the calibration probes), and the
statistic against training + reference envs.

    python benchmarks/light_end_study.py --robot walker2d --seeds 0 1 2 3 4 5 6 7 --out study.jsonl
    python benchmarks/light_end_study.py --report study.jsonl --k 10 15 25
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import os
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from verdict_study import PANES, ROBOTS, test_cases

import galilai_envs  # noqa: F401
from galilai_detect import CEMConfig, GalilAIDetector
from galilai_detect.galilai.statistics import multi_experiment
from galilai_detect.seeding import Stream, derive_seed
from galilai_envs import TaskDistribution


def grid_place(distances: np.ndarray) -> tuple[int, float]:
    """The nearest training env's index, and a place between the two nearest (distance-weighted)."""
    i1, i2 = np.argsort(distances)[:2]
    return int(i1), float((i1 * distances[i2] + i2 * distances[i1]) / (distances[i1] + distances[i2]))


def run(args: argparse.Namespace) -> None:
    out = Path(args.out)
    for pane in args.panes:
        for seed in args.seeds:
            seen, (lo, hi), _ = PANES[pane]
            dist = TaskDistribution(ROBOTS[args.robot], {seen: (lo, hi)})
            det = GalilAIDetector(search=CEMConfig(n_plans=20, n_iterations=20), progress=False)
            t = time.perf_counter()
            det.fit(dist.grid_envs(), seed=seed)
            fit_time = time.perf_counter() - t
            cal = dist.probe_points(99, seed=derive_seed(seed, Stream.CALIBRATE))
            extra = dist.probe_points(args.extra, seed=derive_seed(seed, Stream.CALIBRATE) + 12345)
            rng = np.random.default_rng([seed, 11, len(pane)])  # bench_verdict.py's test envs
            cases = [("cal", None, 0.0, p) for p in cal] + [("est", None, 0.0, p) for p in extra]
            cases += test_cases(pane, 25, 3, rng)
            references = None
            if args.references:
                views = [det.examine(gym.make(ROBOTS[args.robot], do=p), second_search=False) for p in extra]
                references = np.stack([v.view_test for v in views if v is not None and np.isfinite(v.view_test).all()], 1)
            with out.open("a") as f:
                for kind, factor, rel, do in cases:
                    ex = det.examine(gym.make(ROBOTS[args.robot], do=do), second_search=False)
                    row = {"robot": args.robot, "seed": seed, "pane": pane, "kind": kind, "factor": factor,
                           "rel": rel, "do": do, "fit_time": fit_time}
                    if ex is None:
                        row.update(stat=float("inf"), loc=None, nearest=None)
                    else:
                        nearest, place = grid_place(ex.distances[-1, :-1])
                        row.update(stat=multi_experiment(ex), nearest=nearest, loc=place)
                        if references is not None and kind != "est":
                            train = np.concatenate([ex.view_train, references], axis=1)
                            row["stat_references"] = multi_experiment(dataclasses.replace(ex, view_train=train))
                    f.write(json.dumps(row) + "\n")
            print(f"{args.robot} {pane} seed {seed}: fit {fit_time:.1f}s", flush=True)


def report(rows: list[dict], ks: list[int], alpha: float = 0.05) -> None:
    print(f"load average {os.getloadavg()}")
    fits = collections.defaultdict(list)
    for r in rows:
        fits[(r["robot"], r["seed"], r["pane"])].append(r)
    counts: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for rs in fits.values():
        cal = [r for r in rs if r["kind"] == "cal"]
        est = [r for r in rs if r["kind"] == "est" and r["loc"] is not None and np.isfinite(r["stat"])]
        tests = [r for r in rs if r["kind"] in ("id", "shift")]
        if len(cal) < 99 or not tests:
            continue  # an unfinished fit
        places, stats = np.array([r["loc"] for r in est]), np.array([r["stat"] for r in est])

        def local(r: dict, k: int, places: np.ndarray = places, stats: np.ndarray = stats) -> float:
            if r["loc"] is None:
                return r["stat"]  # diverged: +inf either way
            near = np.argsort(np.abs(places - r["loc"]))[:k]
            median = np.median(stats[near])
            return (r["stat"] - median) / (np.median(np.abs(stats[near] - median)) + 1e-9)

        variants = {"default (marginal)": lambda r: r["stat"]}
        variants.update({f"local median/MAD, k={k}": (lambda r, k=k: local(r, k)) for k in ks})
        if all("stat_references" in r for r in cal + tests):
            variants["with references"] = lambda r: r["stat_references"]
        for name, fn in variants.items():
            probe = np.array([fn(r) for r in cal])
            for r in tests:
                p = (1 + np.count_nonzero(probe >= fn(r))) / (len(probe) + 1)
                label = "false positives" if r["kind"] == "id" else f"{r['factor']} {abs(r['rel']):.0%}"
                counts[name][label + "/n"] += 1
                counts[name][label] += p <= alpha
    print(f"{len(fits)} fits; flagged / envs at alpha = {alpha}")
    for name, c in counts.items():
        labels = sorted({k[:-2] for k in c if k.endswith("/n")})
        print(f"  {name:26s}", "  ".join(f"{lab} {c[lab]}/{c[lab + '/n']}" for lab in labels))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robot", default="walker2d", choices=list(ROBOTS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3])
    parser.add_argument("--panes", nargs="+", default=["gravity"], choices=list(PANES))
    parser.add_argument("--extra", type=int, default=99, help="probes for the local scale (and the references)")
    parser.add_argument("--references", action="store_true", help="also the statistic against training + extra envs")
    parser.add_argument("--k", nargs="+", type=int, default=[10, 15, 25], help="neighbourhood sizes of the local scale")
    parser.add_argument("--out", default="light-end-study.jsonl")
    parser.add_argument("--report", default=None, help="only print the report of a JSON-lines file")
    a = parser.parse_args()
    if a.report is None:
        run(a)
    report([json.loads(line) for line in Path(a.report or a.out).read_text().splitlines()], a.k)
