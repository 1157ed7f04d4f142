"""Which experiments detect a shift: four verdicts on the same fits, probes and test envs.

Per robot, pane and seed, one ``GalilAIDetector`` fit of the seen range with the default's
training envs (17 values placed by outcome) and the paper's full 20 x 20 curiosity search, so
that one fit holds everything each verdict reads:

(a) ``learned``: the fit's learned curiosity experiment alone (``local_interpolation``: the test
    env's interpolation residual under that one plan, over the local leave-one-out residual);
(b) ``views``: the first 40 plans of the fit's search (``local_views``, the default statistic);
(c) ``active``: the searched active verification (``statistic="active"``: a CEM search at
    detection for the experiment under which the test env departs most);
(d) ``paper``: the paper's rule (alone in its cluster after the second 20 x 20 search).

(a)-(c) are calibrated on the same ``--probes`` in-distribution probes (marginal conformal rule,
each probe examined with the same searches and its own seed, so the active verification's rate
covers its search); (d) has no calibration. Test envs are drawn per fifth of the seen range:
``--n-id`` in-distribution envs per fifth, and per fifth and unseen factor one shift of 25% and
one of 50% of its nominal magnitude, sign drawn at random. Every statistic is stored (one JSON
line each; a finished group is never rerun), the report prints detection and false positives
per verdict, per fifth and pooled, and which shifts each verdict alone catches.

    python benchmarks/bench_ablation.py --out docs/results/ablation/ablation.jsonl --seeds 0 1
    python benchmarks/bench_ablation.py --report docs/results/ablation/ablation.jsonl
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from bench_power import _done
from bench_verdict import clopper_pearson
from verdict_study import PANES, ROBOTS

import galilai_envs  # noqa: F401
from galilai_detect import CEMConfig, GalilAIDetector
from galilai_detect.galilai.statistics import available
from galilai_detect.galilai.verdict import is_alone
from galilai_detect.seeding import Stream, derive_seed
from galilai_envs import TaskDistribution

FIFTHS = 5
#: verdict -> the statistic it calibrates (None: the paper's uncalibrated rule)
VERDICTS = {"learned": "local_interpolation", "views": "local_views", "active": "active", "paper": None}
LABELS = {"learned": "(a) learned experiment", "views": "(b) first 40 plans", "active": "(c) active verification",
          "paper": "(d) paper's rule"}


def cases(pane: str, n_id: int, seed: int) -> list[dict]:
    """The test envs of a pane and seed, per fifth of the seen range (off a 17-value grid)."""
    seen, (lo, hi), unseen = PANES[pane]
    rng = np.random.default_rng([seed, 61, len(pane)])
    grid = np.linspace(lo, hi, 17)
    out = []
    for fifth in range(FIFTHS):
        a, b = lo + (hi - lo) * fifth / FIFTHS, lo + (hi - lo) * (fifth + 1) / FIFTHS
        kinds = [("id", None, 0.0)] * n_id + [("shift", f, size * rng.choice([-1.0, 1.0]))
                                              for f in unseen for size in (0.25, 0.5)]
        for kind, factor, rel in kinds:
            while True:
                v = round(float(rng.uniform(a, b)), 4)
                if np.abs(grid - v).min() > 1e-3 * (hi - lo):
                    break
            do = {seen: v}
            if factor is not None:
                nominal, unit = unseen[factor]
                do[factor] = round(nominal + rel * unit if factor != "mass" else nominal * (1 + rel), 4)
            out.append({"kind": kind, "fifth": fifth, "factor": factor, "rel": float(rel), "do": do})
    return out


def examine(det: GalilAIDetector, env: gym.Env, seed: int, second_search: bool) -> dict:
    """Every statistic of one examination, and the paper's verdict when the second search ran."""
    ex = det.examine(env, seed=seed, second_search=second_search, verify=True)
    env.close()
    if ex is None:  # diverged under the experiment, which no training env did: flagged by every rule
        return {"statistics": {name: float("inf") for name in VERDICTS.values() if name}, "paper": True}
    stats = available(ex)
    paper = is_alone(ex.labels[ex.best], len(ex.labels[ex.best]) - 1) if ex.searched else None
    return {"statistics": {k: float(v) for k, v in stats.items()}, "paper": paper}


def run(args: argparse.Namespace) -> None:
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = _done(out)
    for seed in args.seeds:
        for robot in args.robots:
            for pane in args.panes:
                group = (robot, seed, pane)
                if group in done:
                    continue
                seen, (lo, hi), _ = PANES[pane]
                dist = TaskDistribution(ROBOTS[robot], {seen: (lo, hi)})
                det = GalilAIDetector(search=CEMConfig(), verdict="paper", grid_size=17, placement="outcome",
                                      progress=False)
                t0 = time.perf_counter()
                det.fit(dist, seed=seed)
                fit_time = time.perf_counter() - t0
                probe_seed = derive_seed(seed, Stream.CALIBRATE)
                t0 = time.perf_counter()
                probes = [examine(det, env, derive_seed(seed, Stream.CALIBRATE, i), second_search=False)
                          for i, env in enumerate(dist.probe_envs(args.probes, seed=probe_seed, axes=det.grid_axes))]
                probe_time = (time.perf_counter() - t0) / args.probes
                lines = [{"group": group, "kind": "probes", "statistics": [p["statistics"] for p in probes],
                          "fit_time": fit_time, "probe_time": probe_time, "axes": det.grid_axes}]
                t0 = time.perf_counter()
                tests = cases(pane, args.n_id, seed)
                for i, case in enumerate(tests):
                    env = gym.make(ROBOTS[robot], do=case["do"])
                    lines.append({"group": group, **case,
                                  **examine(det, env, derive_seed(seed, Stream.DETECT, i), second_search=True)})
                detect_time = (time.perf_counter() - t0) / len(tests)
                lines.append({"group": group, "done": True, "detect_time": detect_time})
                with out.open("a") as f:  # a group lands whole or not at all
                    f.write("".join(json.dumps(line) + "\n" for line in lines))
                print(f"{robot} seed {seed} {pane}: fit {fit_time:.1f}s, probe {probe_time:.2f}s, "
                      f"test env {detect_time:.2f}s (load {os.getloadavg()[0]:.2f})", flush=True)


def flags(rows: list[dict], alpha: float) -> dict:
    """(group, test index) -> {verdict: flagged}; the calibrated verdicts on their group's probes."""
    out = {}
    for g in dict.fromkeys(tuple(r["group"]) for r in rows):
        probes = next(r["statistics"] for r in rows if tuple(r["group"]) == g and r.get("kind") == "probes")
        tests = [r for r in rows if tuple(r["group"]) == g and r.get("kind") in ("id", "shift")]
        for i, r in enumerate(tests):
            f = {}
            for verdict, name in VERDICTS.items():
                if name is None:
                    f[verdict] = bool(r["paper"])
                else:
                    p = np.array([s[name] for s in probes])
                    f[verdict] = (1 + np.sum(p >= r["statistics"][name])) / (len(p) + 1) <= alpha
            out[(g, i)] = (r, f)
    return out


def _rate(k: int, n: int) -> str:
    lo, hi = clopper_pearson(k, n)
    return f"{k:3d}/{n:<3d} {k / n:.2f} [{lo:.2f},{hi:.2f}]" if n else "   -   "


def report(paths: list[Path], alpha: float, markdown: bool) -> None:
    rows = [json.loads(line) for p in paths for line in p.read_text().splitlines()]
    done = {tuple(r["group"]) for r in rows if r.get("done")}
    rows = [r for r in rows if tuple(r["group"]) in done]
    flagged = flags(rows, alpha)
    print(f"load average {tuple(round(x, 2) for x in os.getloadavg())}; alpha {alpha} (marginal rule); "
          f"groups {len(done)}")
    md = ["| robot | verdict | false pos. | 25% shifts | 50% shifts | 25% in lowest fifth |", "|---|---|---|---|---|---|"]
    for robot in dict.fromkeys(g[0] for g in sorted(done)):
        groups = sorted(g for g in done if g[0] == robot)
        seeds = sorted({g[1] for g in groups})
        meta = [r for r in rows if r.get("kind") == "probes" and tuple(r["group"]) in groups]
        ends = [r for r in rows if r.get("done") and tuple(r["group"]) in groups]
        print(f"\n== {robot}: seeds {seeds}, panes {sorted({g[2] for g in groups})}, "
              f"{len(meta[0]['statistics'])} probes per fit; fit {np.mean([m['fit_time'] for m in meta]):.1f}s, "
              f"probe {np.mean([m['probe_time'] for m in meta]):.2f}s, test env "
              f"{np.mean([e['detect_time'] for e in ends]):.2f}s (means) ==")
        mine = [(r, f) for (g, _), (r, f) in flagged.items() if g[0] == robot]
        for verdict in VERDICTS:
            cells = []
            for what in ("id", 0.25, 0.5):
                per = []
                for fifth in [*range(FIFTHS), "all"]:
                    sel = [f[verdict] for r, f in mine if (r["kind"] == "id" if what == "id" else
                                                          r["kind"] == "shift" and abs(r["rel"]) == what)
                           and (fifth == "all" or r["fifth"] == fifth)]
                    per.append((sum(sel), len(sel)))
                cells.append(per)
            print(f"  {LABELS[verdict]}")
            for what, per in zip(("false pos.", "25% shift", "50% shift"), cells, strict=True):
                print(f"    {what:10s} " + " ".join(f"{k / n:5.2f}" if n else "    -" for k, n in per[:-1])
                      + f"  pooled {_rate(*per[-1])}")
            md.append(f"| {robot} | {LABELS[verdict]} | {cells[0][-1][0]}/{cells[0][-1][1]} | "
                      f"{cells[1][-1][0]}/{cells[1][-1][1]} | {cells[2][-1][0]}/{cells[2][-1][1]} | "
                      f"{cells[1][0][0]}/{cells[1][0][1]} |")
        shifted = [(r, f) for r, f in mine if r["kind"] == "shift"]
        for verdict in VERDICTS:
            alone = [r for r, f in shifted if f[verdict] and not any(f[v] for v in VERDICTS if v != verdict)]
            print(f"    caught by {verdict} alone: " + (", ".join(
                f"{r['factor']} {r['rel']:+.0%} at {next(iter(r['do'].values())):.2f}" for r in alone) or "none"))
        missed = [r for r, f in shifted if not any(f.values())]
        print("    missed by all: " + (", ".join(f"{r['factor']} {r['rel']:+.0%} at {next(iter(r['do'].values())):.2f}"
                                         for r in missed) or "none"))
        per_factor = {}
        for r, f in shifted:
            for verdict in VERDICTS:
                k, n = per_factor.get((r["factor"], verdict), (0, 0))
                per_factor[(r["factor"], verdict)] = (k + f[verdict], n + 1)
        for factor in dict.fromkeys(k[0] for k in per_factor):
            print(f"    {factor:10s} " + ", ".join(f"{v} {per_factor[(factor, v)][0]}/{per_factor[(factor, v)][1]}"
                                                 for v in VERDICTS))
    print("\ncolumns: fifths of the seen range, lowest first, then pooled; k/n rate [exact 95% CI]")
    if markdown:
        print("\n" + "\n".join(md))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="ablation.jsonl")
    parser.add_argument("--robots", nargs="+", default=list(ROBOTS), choices=list(ROBOTS))
    parser.add_argument("--panes", nargs="+", default=list(PANES), choices=list(PANES))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--probes", type=int, default=39, help="probes per fit (marginal rule: 39 flag above the "
                        "2nd-highest at alpha 0.05)")
    parser.add_argument("--n-id", type=int, default=2, help="in-distribution test envs per fifth")
    parser.add_argument("--alpha", type=float, default=0.05)
    parser.add_argument("--report", nargs="+", type=Path, default=None, help="report these files instead of running")
    parser.add_argument("--markdown", action="store_true", help="with --report: also a Markdown table")
    args = parser.parse_args()
    if args.report:
        report(args.report, args.alpha, args.markdown)
    else:
        run(args)


if __name__ == "__main__":
    main()
