"""Which reduction over the views: the mean, the interquartile mean or the median of the departures.

The default statistic (``local_views``) is the mean over the fit's 40 views of the test env's
departure. A view can make an in-distribution env's departure jump (a contact that starts or ends
between neighbouring training values; training envs whose outcomes coincide, so that their
leave-one-out residual is numerical noise), and a few such views set the threshold of a mean
above every shift: TriFinger's perception pane on MuJoCo. This compares the three reductions on
the *same* fits, probes and test envs, per fifth of the seen range: each detection computes every
statistic (``d.info["statistics"]``), so each probe and test env is rolled out once.

Per robot, pane and seed: the default fit (``fit(dist)``: outcome-placed training values, the
views), ``--probes`` probe envs drawn over the seen range (an rng stream apart from the test
envs'), and the test envs of ``bench_power.cases`` (in-distribution and shifted ones per fifth);
for TriFinger's perception pane (block mass seen over 0.12-0.92 kg, as the shipped pane trains)
the shifts are perception frequencies 0.9, 0.8, 0.5, 0.2. Every row is stored (JSON lines,
resumable: a finished group is never run again); ``--report`` prints, per statistic, false
positives and detection per fifth under the marginal conformal rule at ``--alpha``.

    python benchmarks/bench_reductions.py --out docs/results/reductions/reductions.jsonl --robots trifinger-mujoco --seeds 0 1 2
    python benchmarks/bench_reductions.py --report docs/results/reductions/reductions.jsonl
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from bench_power import FIFTHS, OPEN_LOOP, PANES, ROBOT_PANES, ROBOTS, _done, cases, off_grid
from bench_verdict import clopper_pearson

import galilai_envs  # noqa: F401
from galilai_detect import GalilAIDetector
from galilai_detect.conformal import p_value
from galilai_envs import TaskDistribution

#: the reductions compared: statistic names of the catalogue
STATISTICS = ("local_views", "local_views_iqm", "local_views_median")
#: TriFinger's perception pane: perception frequency unseen (nominal 1.0, shifts downwards only), block mass seen
#: over the shipped pane's training range
PERCEPTION = ("block_mass", (0.12, 0.92), {"perception_frequency": (1.0, (0.9, 0.8, 0.5, 0.2))})
PANE_CHOICES = {**{robot: ROBOT_PANES[robot] for robot in ROBOTS}, "trifinger-mujoco": ("block_mass", "perception"),
                "trifinger": ("block_mass", "perception")}


def perception_cases(n_id: int, repeats: int, seed: int) -> list[dict]:
    """The perception pane's test envs per fifth of the block-mass range: ``n_id`` in distribution and
    ``repeats`` per shifted perception frequency."""
    seen, (lo, hi), unseen = PERCEPTION
    (factor, (_, values)), = unseen.items()
    rng = np.random.default_rng([seed, 29])
    grid = np.linspace(lo, hi, 17)
    out = []
    for fifth in range(FIFTHS):
        a, b = lo + (hi - lo) * fifth / FIFTHS, lo + (hi - lo) * (fifth + 1) / FIFTHS
        kinds = [("id", None, 1.0)] * n_id + [("shift", factor, v) for v in values for _ in range(repeats)]
        for kind, f, value in kinds:
            do = {seen: off_grid(rng, a, b, grid)}
            if f is not None:
                do[f] = value
            out.append({"kind": kind, "fifth": fifth, "factor": f, "rel": round(value - 1.0, 4), "do": do})
    return out


def pane_setup(pane: str, n_id: int, repeats: int, seed: int) -> tuple[str, tuple[float, float], list[dict]]:
    if pane == "perception":
        seen, span, _ = PERCEPTION
        return seen, span, perception_cases(n_id, repeats, seed)
    seen, span, _ = PANES[pane]
    return seen, span, cases(pane, n_id, repeats, seed)


def run(args: argparse.Namespace) -> None:
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = _done(out)
    for robot in args.robots:
        for seed in args.seeds:
            for pane in PANE_CHOICES[robot]:
                if args.panes and pane not in args.panes:
                    continue
                group = (robot, seed, pane)
                if group in done:
                    continue
                seen, (lo, hi), tests = pane_setup(pane, args.n_id, args.repeats, seed)
                env_id, env_kwargs = ROBOTS[robot]
                dist = TaskDistribution(env_id, {seen: (lo, hi)}, env_kwargs)
                # the default fit; its own calibration (the fewest probes alpha allows) is not read here
                # (TriFinger on open-loop torques, named: the reductions were compared on them)
                det = GalilAIDetector(alpha=args.alpha, n_probes=19, guarantee="marginal", n_check=0, progress=False,
                                      backend=OPEN_LOOP.get(robot))
                t0 = time.perf_counter()
                det.fit(dist, seed=seed)
                fit_time = time.perf_counter() - t0
                rng = np.random.default_rng([seed, 31, len(pane)])
                probes = [{"kind": "probe", "fifth": int((v - lo) / (hi - lo) * FIFTHS), "do": {seen: v}}
                          for v in (round(float(rng.uniform(lo, hi)), 4) for _ in range(args.probes))]
                lines = [{"group": group, "kind": "fit", "fit_time": fit_time, "axes": det.grid_axes}]
                t0 = time.perf_counter()
                for case in probes + tests:
                    d = det.detect(gym.make(env_id, do=case["do"], **env_kwargs))
                    stats = d.info.get("statistics", {})
                    lines.append({"group": group, **case, "statistics": {s: stats[s] for s in STATISTICS}})
                detect_time = (time.perf_counter() - t0) / (len(lines) - 1)
                lines.append({"group": group, "done": True, "detect_time": detect_time})
                with out.open("a") as f:  # a group lands whole or not at all
                    f.write("".join(json.dumps(line) + "\n" for line in lines))
                print(f"{robot} seed {seed} {pane}: fit {fit_time:.1f}s, {len(lines) - 2} detections "
                      f"of {detect_time:.2f}s", flush=True)


def _fmt(k: int, n: int) -> str:
    return f"{k:3d}/{n:<3d} {k / n:.2f}" if n else "    -     "


def report(paths: list[str], alpha: float) -> None:
    rows = [json.loads(line) for p in paths for line in Path(p).read_text().splitlines()]
    done = {tuple(r["group"]) for r in rows if r.get("done")}
    rows = [r for r in rows if tuple(r["group"]) in done and r.get("kind") in ("probe", "id", "shift")]
    fits = sorted({tuple(r["group"]) for r in rows})
    for robot, pane in sorted({(g[0], g[2]) for g in fits}):
        seeds = sorted(g[1] for g in fits if g[0] == robot and g[2] == pane)
        print(f"== {robot}, {pane}: seeds {seeds}; marginal conformal rule, alpha {alpha}; columns: fifths of the "
              "seen range, lowest first, then pooled; k/n rate ==")
        for stat in STATISTICS:
            counts: dict[str, np.ndarray] = {}
            for seed in seeds:
                g = (robot, seed, pane)
                mine = [r for r in rows if tuple(r["group"]) == g]
                null = np.array([r["statistics"][stat] for r in mine if r["kind"] == "probe"])
                for r in mine:
                    if r["kind"] == "probe":
                        continue
                    key = "false pos." if r["kind"] == "id" else f"shift {abs(r['rel']):.0%}"
                    flagged = p_value(r["statistics"][stat], null) <= alpha
                    c = counts.setdefault(key, np.zeros((FIFTHS, 2), dtype=int))
                    c[r["fifth"]] += (int(flagged), 1)
            print(f"  {stat}")
            for key in sorted(counts, key=lambda k: (k != "false pos.", k)):
                c = counts[key]
                cells = " | ".join(_fmt(*c[f]) for f in range(FIFTHS))
                k, n = c.sum(axis=0)
                lo_, hi_ = clopper_pearson(k, n)
                print(f"    {key:<11} {cells} | {_fmt(k, n)} [{lo_:.2f},{hi_:.2f}]")
    print(f"load average {tuple(round(x, 2) for x in os.getloadavg())}; rows {len(rows)}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", nargs="+", default=["trifinger-mujoco", "walker2d"], choices=list(ROBOTS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--panes", nargs="+", default=None, help="only these panes (default: every pane of a robot)")
    parser.add_argument("--n-id", type=int, default=4, help="in-distribution test envs per fifth")
    parser.add_argument("--repeats", type=int, default=1, help="envs per fifth per shifted factor value")
    parser.add_argument("--probes", type=int, default=59, help="probe envs per fit (the null of every statistic)")
    parser.add_argument("--alpha", type=float, default=0.05)
    parser.add_argument("--out", default="docs/results/reductions/reductions.jsonl")
    parser.add_argument("--report", nargs="+", default=None, help="only print the report of JSON-lines files")
    args = parser.parse_args()
    if args.report:
        report(args.report, args.alpha)
        return
    run(args)
    report([args.out], args.alpha)


if __name__ == "__main__":
    main()
