"""The calibrated verdict against its targets: false positives, detection of small shifts, cost.

Per robot and seed: ``GalilAIDetector(alpha=...).fit(TaskDistribution)`` on the 9-point grid of
a seen factor (calibrated on the probes it draws off that grid), then its verdicts on fresh
in-distribution envs (the seen factor uniform in its range, off the grid) and on envs shifted
in an unseen factor by 25% and 50% of its nominal magnitude (gravity, horizontal gravity with
mass seen; mass with friction seen), each at a random seen value. The same runs give the
paper's rule (``info["paper_verdict"]``, the same second search) side by side. Prints the
false-positive rate with its exact (Clopper-Pearson) 95% interval, detection per factor and
shift size, and the cost of calibration against the fit.

    python benchmarks/bench_verdict.py --robots hopper walker2d halfcheetah --seeds 0 1 2 3 --n-id 25
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from verdict_study import PANES, ROBOTS, test_cases
from views_study import with_views

import galilai_envs  # noqa: F401
from galilai_detect import CEMConfig, GalilAIDetector
from galilai_detect.conformal import exact_interval
from galilai_detect.seeding import Stream, derive_seed
from galilai_envs import TaskDistribution


#: the exact binomial interval (kept under its old name for the scripts that import it from here)
clopper_pearson = exact_interval


def run(args: argparse.Namespace) -> list[dict]:
    rows = []
    out = Path(args.out) if args.out else None
    for robot in args.robots:
        for seed in args.seeds:
            for pane, (seen, (lo, hi), _) in PANES.items():
                dist = TaskDistribution(ROBOTS[robot], {seen: (lo, hi)})
                det = GalilAIDetector(search=CEMConfig(n_plans=20, n_iterations=args.iterations),
                                      detect_search=CEMConfig(n_plans=20, n_iterations=args.detect_iterations),
                                      alpha=args.alpha, statistic=args.statistic, progress=False)
                t = time.perf_counter()
                det.fit(dist.grid_envs(), seed=seed)  # the experiment alone, timed apart from the calibration
                search = det.fitted.experiment.search
                assert search.plans is not None and search.rewards is not None
                if args.first_plans:  # other views: the first N plans the search evaluated (see views_study.py)
                    det = with_views(det, search.plans.reshape(-1, *search.plans.shape[2:])[: args.first_plans])
                elif args.iteration_best_views:  # the best plan of each iteration (the views 0.2 was first measured with)
                    best = search.rewards.argmax(axis=1)
                    det = with_views(det, search.plans[np.arange(len(best)), best])
                fit_time = time.perf_counter() - t
                # the probes fit(dist) would draw, timed apart
                probes = dist.probe_envs(det.probe_count, seed=derive_seed(seed, Stream.CALIBRATE))
                t = time.perf_counter()
                det.calibrate(probes)
                calibration_time = time.perf_counter() - t
                rng = np.random.default_rng([seed, 11, len(pane)])  # test values: not the probes' draws
                for kind, factor, rel, do in test_cases(pane, args.n_id, args.repeats, rng):
                    t = time.perf_counter()
                    d = det.detect(gym.make(ROBOTS[robot], do=do))
                    row = {"robot": robot, "seed": seed, "pane": pane, "kind": kind, "factor": factor, "rel": rel,
                           "do": do, "flagged": d.is_ootd, "paper": d.info.get("paper_verdict"),
                           "p_value": d.info.get("p_value"), "score": d.score, "time": time.perf_counter() - t,
                           "statistics": d.info.get("statistics", {}),
                           "fit_time": fit_time, "calibration_time": calibration_time}
                    rows.append(row)
                    if out is not None:
                        with out.open("a") as f:
                            f.write(json.dumps(row) + "\n")
                print(f"{robot} seed {seed} {pane}: fit {fit_time:.1f}s, calibration {calibration_time:.1f}s "
                      f"({calibration_time / fit_time:.1f}x)", flush=True)
    return rows


def report(rows: list[dict], alpha: float) -> None:
    print(f"\nload average {os.getloadavg()}")
    for robot in dict.fromkeys(r["robot"] for r in rows):
        rs = [r for r in rows if r["robot"] == robot]
        ids = [r for r in rs if r["kind"] == "id"]
        k, n = sum(r["flagged"] for r in ids), len(ids)
        has_paper = all(r["paper"] is not None for r in rs)  # the paper's rule needs the second search
        lo, hi = clopper_pearson(k, n)
        seeds = sorted({r["seed"] for r in rs})
        fits = {(r["seed"], r["pane"]): (r["fit_time"], r["calibration_time"]) for r in rs}
        ratio = np.mean([c / f for f, c in fits.values()])
        print(f"\n{robot}: {n} in-distribution envs over seeds {seeds}: false positives {k}/{n} = {k / n:.3f} "
              f"(95% CI {lo:.3f}-{hi:.3f}, rows taken as independent; target <= {alpha})"
              + (f"; paper rule {sum(r['paper'] for r in ids)}/{n}" if has_paper else ""))
        print(f"  calibration {np.mean([c for _, c in fits.values()]):.1f}s = {ratio:.1f}x the fit "
              f"({np.mean([f for f, _ in fits.values()]):.1f}s); detection {np.median([r['time'] for r in rs]):.1f}s")
        for factor in dict.fromkeys(r["factor"] for r in rs if r["kind"] == "shift"):
            for size in (0.25, 0.5):
                sh = [r for r in rs if r["factor"] == factor and abs(r["rel"]) == size]
                if sh:
                    paper = f", paper rule {sum(r['paper'] for r in sh)}/{len(sh)}" if has_paper else ""
                    print(f"  {factor:9s} shifted {size:4.0%}: calibrated {sum(r['flagged'] for r in sh)}/{len(sh)}{paper}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robots", nargs="+", default=list(ROBOTS), choices=list(ROBOTS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2, 3])
    parser.add_argument("--n-id", type=int, default=25, help="in-distribution test envs per seed and pane")
    parser.add_argument("--repeats", type=int, default=3, help="envs per shifted factor value, seed and pane")
    parser.add_argument("--alpha", type=float, default=0.05)
    parser.add_argument("--statistic", default="multi_experiment")
    parser.add_argument("--iterations", type=int, default=20, help="CEM iterations of the fit (20 plans each)")
    parser.add_argument("--detect-iterations", type=int, default=20, help="CEM iterations of each detection")
    parser.add_argument("--first-plans", type=int, default=0, help="compare under the search's first N plans "
                        "instead of the default views (the first 40; 0: the default)")
    parser.add_argument("--iteration-best-views", action="store_true", help="compare under the best plan of "
                        "each search iteration instead (docs/results/verdict/bench-verdict.txt)")
    parser.add_argument("--out", default=None, help="append one JSON line per detection here")
    parser.add_argument("--report", default=None, help="only print the report of a JSON-lines file")
    a = parser.parse_args()
    if a.report:
        report([json.loads(line) for line in Path(a.report).read_text().splitlines()], a.alpha)
    else:
        report(run(a), a.alpha)
