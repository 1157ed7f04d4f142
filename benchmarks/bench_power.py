"""The calibrated verdict's power and false positives over the whole seen range, per fifth of it.

Per robot, seed, pane and variant: ``GalilAIDetector`` fitted on a grid of the seen factor and
calibrated on ``--probes`` envs drawn off that grid (the library's own ``calibrate``, seeded as
``fit(dist)`` seeds it), then its statistic on test envs drawn *per fifth* of the seen range:
``--n-id`` in-distribution envs per fifth, and ``--repeats`` envs per fifth for each unseen
factor shifted by -50%, -25%, +25% and +50% of its nominal magnitude (gravity and horizontal
gravity with mass seen; mass with friction seen). Test values are drawn off the grid and apart
from the probes' stream, the same for every variant of a seed.

Every probe statistic and every test env's statistic is stored (one JSON line each, resumable:
a finished group is never run again), so the report can compare verdict rules on the same runs:
the marginal conformal verdict on the first 99 probes (today's default), on all of them, and the
training-conditional rank (:func:`galilai_detect.conformal.conditional_threshold_rank`).

Targets (issue: even power across the seen range): detection of 50% shifts >= 0.98 and of 25%
shifts >= 0.9 in every fifth; false positives <= alpha pooled and within sampling error of alpha
in every fifth.

    python benchmarks/bench_power.py --out docs/results/power/power.jsonl --variants views9 views17 --seeds 0 1 2 3 4 5 6 7
    python benchmarks/bench_power.py --report docs/results/power/power.jsonl
    # the default (robust outcome placement) on the locomotion robots, and on TriFinger's pushes:
    python benchmarks/bench_power.py --robots walker2d hopper halfcheetah --variants iqm-robust25 \
        --out docs/results/power/power-robust25.jsonl
    python benchmarks/bench_power.py --robots trifinger-mujoco --panes block_mass --variants push-iqm-robust25 \
        --probes 99 --out docs/results/power/power-push-robust25.jsonl
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
from bench_verdict import clopper_pearson
from verdict_study import PANES as LOCOMOTION_PANES
from verdict_study import ROBOTS as LOCOMOTION
from verdict_study import SHIFTS

import galilai_envs  # noqa: F401
from galilai_detect import CEMConfig, GalilAIDetector
from galilai_detect.conformal import conditional_threshold_rank
from galilai_envs import TaskDistribution

#: variant -> (training values per seen factor, their placement, statistic[, backend]); the fit's search
#: runs the 2 iterations the views statistics read (the first 40 plans, as the paper's 20-iteration one
#: starts); a backend, if named, is how the experiments run (``default``: the detector's own, on TriFinger
#: its closed-loop pushes on either engine; unnamed: TriFinger's open-loop torques, :data:`OPEN_LOOP`)
VARIANTS = {
    "views9": (9, "even", "multi_experiment"),
    "views17": (17, "even", "multi_experiment"),
    "views25": (25, "even", "multi_experiment"),
    "outcome17": (17, "outcome", "multi_experiment"),
    "local17": (17, "even", "local_views"),
    "local-outcome17": (17, "outcome", "local_views"),
    "local-outcome25": (25, "outcome", "local_views"),
    "iqm-outcome25": (25, "outcome", "local_views_iqm"),
    "push-iqm-outcome25": (25, "outcome", "local_views_iqm", "default"),
    "iqm-robust25": (25, "outcome_iqm", "local_views_iqm"),  # the default: placed by what most experiments see
    "push-iqm-robust25": (25, "outcome_iqm", "local_views_iqm", "default"),
    "active9": (9, "even", "active"),
    "active17": (17, "even", "active"),
}
FIFTHS = 5
#: robot -> (env id, gym.make keyword arguments): the locomotion robots and TriFinger on both engines
ROBOTS = {**{name: (env_id, {}) for name, env_id in LOCOMOTION.items()},
          "trifinger": ("GalilAI/TriFingerPush-v0", {}), "trifinger-mujoco": ("GalilAI/TriFingerPush-v0", {"engine": "mujoco"})}
#: TriFinger's block-mass pane: block mass unseen (nominal 0.5 kg, a 25% shift is 0.125 kg), block size seen over
#: the shipped pane's training range
PANES = {**LOCOMOTION_PANES, "block_mass": ("block_size", (0.047, 0.087), {"block_mass": (0.5, 0.5)})}
#: robot -> the panes that apply to it
#: TriFinger's open-loop torques, named: the variants without a backend were measured on them
#: (the calibrated default since runs TriFinger's experiments as pushes)
OPEN_LOOP = {"trifinger": "process", "trifinger-mujoco": "mujoco"}
ROBOT_PANES = {**{name: tuple(LOCOMOTION_PANES) for name in LOCOMOTION}, "trifinger": ("block_mass",),
               "trifinger-mujoco": ("block_mass",)}


def _backend(named: list[str], robot: str) -> str | None:
    """A variant's backend: the one it names, the detector's own for ``"default"`` (``None``), and
    TriFinger's open-loop torques for a variant that names none (:data:`OPEN_LOOP`)."""
    if not named:
        return OPEN_LOOP.get(robot)
    return None if named[0] == "default" else named[0]


def off_grid(rng: np.random.Generator, low: float, high: float, grid: np.ndarray) -> float:
    while True:
        v = float(rng.uniform(low, high))
        if np.abs(grid - v).min() > 1e-3 * (grid[-1] - grid[0]):
            return round(v, 4)


def cases(pane: str, n_id: int, repeats: int, seed: int) -> list[dict]:
    """Every test env of a pane and seed, per fifth of the seen range: the same for every variant
    (drawn off the densest grid a variant uses, so off every variant's grid)."""
    seen, (lo, hi), unseen = PANES[pane]
    rng = np.random.default_rng([seed, 23, len(pane)])
    grids = [np.linspace(lo, hi, n) for n in sorted({v[0] for v in VARIANTS.values()})]  # even ones; an
    # outcome placement's values are bisection points of the 17-value even grid's, so off it too
    out = []
    for fifth in range(FIFTHS):
        a, b = lo + (hi - lo) * fifth / FIFTHS, lo + (hi - lo) * (fifth + 1) / FIFTHS
        kinds = [("id", None, 0.0)] * n_id + [("shift", f, s) for f in unseen for s in SHIFTS for _ in range(repeats)]
        for kind, factor, rel in kinds:
            while True:
                v = off_grid(rng, a, b, grids[-1])
                if all(np.abs(g - v).min() > 1e-3 * (hi - lo) for g in grids):
                    break
            do = {seen: v}
            if factor is not None:
                nominal, unit = unseen[factor]
                do[factor] = round(nominal + rel * unit if factor != "mass" else nominal * (1 + rel), 4)
            out.append({"kind": kind, "fifth": fifth, "factor": factor, "rel": rel, "do": do})
    return out


def _done(path: Path) -> set[tuple]:
    if not path.exists():
        return set()
    return {tuple(r["group"]) for r in map(json.loads, path.read_text().splitlines()) if r.get("done")}


def run(args: argparse.Namespace) -> None:
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = _done(out)
    for robot in args.robots:
        for seed in args.seeds:
            for pane, (seen, (lo, hi), _) in PANES.items():
                if pane not in args.panes or pane not in ROBOT_PANES[robot]:
                    continue
                for variant in args.variants:
                    group = (robot, seed, pane, variant)
                    if group in done:
                        continue
                    n_grid, placement, statistic, *backend = VARIANTS[variant]
                    env_id, env_kwargs = ROBOTS[robot]
                    dist = TaskDistribution(env_id, {seen: (lo, hi)}, env_kwargs)
                    # marginal and unchecked: the report applies each guarantee's rule to the stored probes
                    det = GalilAIDetector(search=CEMConfig(n_iterations=2), statistic=statistic, alpha=args.alpha,
                                          grid_size=n_grid, placement=placement, n_probes=args.probes,
                                          guarantee="marginal", n_check=0, progress=False,
                                          backend=_backend(backend, robot))
                    t0 = time.perf_counter()
                    det.fit(dist, seed=seed)  # placement, search, views, and calibration on probes off the grid
                    fit_time = time.perf_counter() - t0
                    calibration_time = float("nan")  # inside the fit
                    assert det.calibration is not None
                    lines = [{"group": group, "kind": "probes", "statistics": list(det.calibration.probe_statistics),
                              "fit_time": fit_time, "calibration_time": calibration_time, "axes": det.grid_axes}]
                    t0 = time.perf_counter()
                    for case in cases(pane, args.n_id, args.repeats, seed):
                        d = det.detect(gym.make(env_id, do=case["do"], **env_kwargs))
                        lines.append({"group": group, **case, "score": d.score, "flagged": d.is_ootd,
                                      "statistics": d.info.get("statistics", {})})
                    detect_time = (time.perf_counter() - t0) / (len(lines) - 1)
                    lines.append({"group": group, "done": True, "detect_time": detect_time})
                    with out.open("a") as f:  # a group lands whole or not at all
                        f.write("".join(json.dumps(line) + "\n" for line in lines))
                    print(f"{robot} seed {seed} {pane} {variant}: fit {fit_time:.1f}s "
                          f"(with {args.probes} probes), detection {detect_time:.2f}s", flush=True)


def _p_values(scores: np.ndarray, probes: np.ndarray) -> np.ndarray:
    return (1 + (probes[None] >= scores[:, None]).sum(axis=1)) / (len(probes) + 1)


def verdict_rules(alpha: float, delta: float) -> dict:
    """rule name -> function (probe statistics, test scores) -> flagged."""

    def marginal(n: int | None):
        return lambda probes, scores: _p_values(scores, probes[:n]) <= alpha

    def conditional(probes: np.ndarray, scores: np.ndarray) -> np.ndarray:
        rank = conditional_threshold_rank(len(probes), alpha, delta)
        return scores > np.sort(probes)[rank - 1]

    return {"marginal, 99 probes": marginal(99), "marginal, all probes": marginal(None),
            f"conditional (delta={delta}), all probes": conditional}


def _rate(k: int, n: int) -> str:
    if n == 0:
        return "   -   "
    lo, hi = clopper_pearson(k, n)
    return f"{k:3d}/{n:<3d} {k / n:.2f} [{lo:.2f},{hi:.2f}]"


def _rows(paths: list[Path], variants: list[str] | None, robots: list[str] | None) -> list[dict]:
    """The finished groups' rows; a group finished in several files (the same seeded run) read from the first."""
    rows, seen = [], set()
    for path in paths:
        found = [json.loads(line) for line in path.read_text().splitlines()]
        done = {tuple(r["group"]) for r in found if r.get("done")} - seen
        rows += [r for r in found if tuple(r["group"]) in done and (variants is None or r["group"][3] in variants)
                 and (robots is None or r["group"][0] in robots)]
        seen |= done
    return rows


def report(paths: list[Path], alpha: float, delta: float, rules: list[str] | None = None,
           plot: Path | None = None, variants: list[str] | None = None, robots: list[str] | None = None,
           compact: bool = False) -> None:
    rows = _rows(paths, variants, robots)
    figures: dict = {}  # (robot, variant) -> the first rule's tallies
    print(f"load average {tuple(round(x, 2) for x in os.getloadavg())}; alpha {alpha}; rows {len(rows)}")
    all_rules = verdict_rules(alpha, delta)
    for robot in dict.fromkeys(r["group"][0] for r in rows):
        for variant in dict.fromkeys(r["group"][3] for r in rows if r["group"][0] == robot):
            groups = sorted({tuple(r["group"]) for r in rows if r["group"][0] == robot and r["group"][3] == variant})
            seeds = sorted({g[1] for g in groups})
            meta = [r for r in rows if tuple(r["group"]) in groups and r.get("kind") == "probes"]
            n_probes = min(len(m["statistics"]) for m in meta)
            times = [r for r in rows if tuple(r["group"]) in groups and r.get("done")]
            print(f"\n== {robot}, {variant}: seeds {seeds} ({len(seeds)}), {n_probes} probes per fit; fit "
                  f"{np.mean([m['fit_time'] for m in meta]):.1f}s, calibration "
                  f"{np.nanmean([m['calibration_time'] for m in meta]):.1f}s, detection "
                  f"{np.mean([t['detect_time'] for t in times]):.2f}s (means) ==")
            for rule in rules or list(all_rules):
                flag = all_rules[rule]
                tallies: dict = {}
                for g in groups:
                    probes = np.array(next(m["statistics"] for m in meta if tuple(m["group"]) == g))
                    tests = [r for r in rows if tuple(r["group"]) == g and r.get("kind") in ("id", "shift")]
                    flagged = flag(probes, np.array([r["score"] for r in tests], dtype=float))
                    for r, f in zip(tests, flagged, strict=True):
                        for fifth in (r["fifth"], "all"):
                            key = ("id" if r["kind"] == "id" else f"{abs(r['rel']):.0%}", fifth)
                            k, n = tallies.get(key, (0, 0))
                            tallies[key] = (k + bool(f), n + 1)
                print(f"  {rule}")
                if rule == (rules or list(all_rules))[0]:
                    figures[(robot, variant)] = (tallies, len(seeds))
                for what, target in (("id", f"<= {alpha}"), ("25%", ">= 0.9"), ("50%", ">= 0.98")):
                    cells = [_rate(*tallies.get((what, fifth), (0, 0))) for fifth in [*range(FIFTHS), "all"]]
                    label = "false pos." if what == "id" else f"shift {what}"
                    print(f"    {label:10s} ({target:7s}) " + " | ".join(cells))
            shifted = sorted({(r["factor"], abs(r["rel"])) for r in rows if tuple(r["group"]) in groups
                              and r.get("kind") == "shift"})
            parts = []
            for factor, size in shifted:  # per factor, the first rule
                flag = all_rules[(rules or list(all_rules))[0]]
                k = n = 0
                for g in groups:
                    probes = np.array(next(m["statistics"] for m in meta if tuple(m["group"]) == g))
                    tests = [r for r in rows if tuple(r["group"]) == g and r.get("factor") == factor
                             and abs(r["rel"]) == size]
                    f = flag(probes, np.array([r["score"] for r in tests], dtype=float))
                    k, n = k + int(f.sum()), n + len(tests)
                parts.append(f"{factor} {size:.0%} {k}/{n}")
            print("    per factor (first rule): " + ", ".join(parts))
    print("\ncolumns: fifths of the seen range, lowest first, then pooled; k/n rate [exact 95% CI]")
    if compact:
        print_compact(figures, (rules or list(all_rules))[0])
    if plot is not None and figures:
        draw(figures, alpha, (rules or list(all_rules))[0], plot)


def print_compact(figures: dict, rule: str) -> None:
    """One line per robot, variant and kind of test env: the rate per fifth, then pooled (k/n)."""
    print(f"\n{rule}; rate per fifth of the seen range (lowest first) | pooled")
    print(f"{'robot':11s} {'variant':16s} {'seeds':>5s} {'':10s} " + " ".join(f"{f'{k + 1}':>5s}" for k in range(FIFTHS))
          + "   pooled")
    for (robot, variant), (tallies, n_seeds) in figures.items():
        for what, label in (("id", "false pos."), ("25%", "25% shift"), ("50%", "50% shift")):
            cells = [tallies.get((what, f), (0, 0)) for f in range(FIFTHS)]
            k, n = tallies.get((what, "all"), (0, 0))
            print(f"{robot:11s} {variant:16s} {n_seeds:5d} {label:10s} "
                  + " ".join(f"{a / b:5.2f}" if b else "    -" for a, b in cells) + f"   {k}/{n} = {k / max(n, 1):.3f}")


def draw(figures: dict, alpha: float, rule: str, path: Path) -> None:
    """Per robot, false positives and detection of 25% and 50% shifts per fifth, one line per variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    robots = list(dict.fromkeys(r for r, _ in figures))
    fig, axes = plt.subplots(len(robots), 3, figsize=(7.0, 1.9 * len(robots) + 0.5), sharex=True, squeeze=False)
    x = np.arange(FIFTHS)
    for i, robot in enumerate(robots):
        variants = [v for r, v in figures if r == robot]
        for j, (what, title, target) in enumerate((("id", "false positives", alpha), ("25%", "25% shifts", 0.9),
                                                   ("50%", "50% shifts", 0.98))):
            ax = axes[i, j]
            for k, variant in enumerate(variants):
                tallies, n_seeds = figures[(robot, variant)]
                cells = [tallies.get((what, f), (0, 0)) for f in range(FIFTHS)]
                rate = np.array([a / b if b else np.nan for a, b in cells])
                ci = np.array([clopper_pearson(a, b) if b else (np.nan, np.nan) for a, b in cells])
                off = (k - (len(variants) - 1) / 2) * 0.12  # side by side, not over each other
                ax.errorbar(x + off, rate, yerr=[rate - ci[:, 0], ci[:, 1] - rate], marker="o", ms=3, lw=1,
                            capsize=2, label=f"{variant} ({n_seeds} seeds)")
            ax.axhline(target, color="grey", lw=0.8, ls="--")
            ax.set_ylim(-0.03, 0.5 if what == "id" else 1.03)
            if i == 0:
                ax.set_title(title, fontsize=9)
            if j == 0:
                ax.set_ylabel(robot, fontsize=9)
            ax.tick_params(labelsize=7)
            ax.set_xticks(x, [f"{k + 1}" for k in x])
            if i == len(robots) - 1:
                ax.set_xlabel("fifth of the seen range (1: lowest)", fontsize=7)
        axes[i, 0].legend(fontsize=6, loc="upper right", frameon=False)
    fig.suptitle(f"rate per fifth of the seen factor (mass or friction), both panes pooled; exact 95% intervals;\n"
                 f"dashed: the target ({rule})", fontsize=8)  # two lines: one is wider than the figure
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    print(f"figure: {path}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robots", nargs="+", default=list(ROBOTS), choices=list(ROBOTS))
    parser.add_argument("--seeds", nargs="+", type=int, default=list(range(8)))
    parser.add_argument("--variants", nargs="+", default=["views9", "views17"], choices=list(VARIANTS))
    parser.add_argument("--panes", nargs="+", default=list(PANES), choices=list(PANES))
    parser.add_argument("--n-id", type=int, default=8, help="in-distribution test envs per fifth")
    parser.add_argument("--repeats", type=int, default=2, help="envs per fifth per shifted factor value")
    parser.add_argument("--probes", type=int, default=199, help="calibration probes per fit")
    parser.add_argument("--alpha", type=float, default=0.05)
    parser.add_argument("--delta", type=float, default=0.1, help="the training-conditional rule's delta")
    parser.add_argument("--rules", nargs="+", default=None, help="verdict rules to report (default: all)")
    parser.add_argument("--out", default="docs/results/power/power.jsonl")
    parser.add_argument("--report", nargs="+", default=None, help="only print the report of JSON-lines files")
    parser.add_argument("--plot", default=None, help="also draw the first rule's rates per fifth here (PNG)")
    parser.add_argument("--compact", action="store_true", help="also print the first rule's rates, one line each")
    a = parser.parse_args()
    if a.report:
        report([Path(p) for p in a.report], a.alpha, a.delta, a.rules, Path(a.plot) if a.plot else None,
               a.variants if "--variants" in os.sys.argv else None, a.robots if "--robots" in os.sys.argv else None,
               a.compact)
    else:
        run(a)
        report([Path(a.out)], a.alpha, a.delta, a.rules, Path(a.plot) if a.plot else None)
