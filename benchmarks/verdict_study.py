"""Which test statistic separates in-distribution from shifted envs, and at what search budget?

For each robot and seed: fit GalilAI on the 9-point grid of a seen factor, then examine fresh
in-distribution envs (the seen factor drawn uniformly in its range, off the grid) and envs
shifted in an unseen factor by 25% and 50% of its nominal magnitude, each at a random seen
value. Every examination records every candidate statistic, for prefixes of the second search
(the first 50, 100, 200, 400 plans: a 20-plan CEM's first iterations are exactly a shorter
search), and the paper's verdict. One JSON line per examination; ``--analyse`` prints AUROC per
statistic and the detection and false-positive rates of the conformal verdict at alpha = 0.05
with 19 probes (averaged over random splits of the in-distribution envs into probes and tests).

    python benchmarks/verdict_study.py --out runs/verdict-study.jsonl --robots hopper --seeds 0 1
    python benchmarks/verdict_study.py --out runs/verdict-study.jsonl --analyse
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import galilai_envs  # noqa: F401
from galilai_detect import CEMConfig, GalilAIDetector
from galilai_detect.galilai.statistics import STATISTICS, Examination
from galilai_detect.galilai.verdict import is_alone

ROBOTS = {"hopper": "GalilAI/Hopper-v0", "walker2d": "GalilAI/Walker2d-v0", "halfcheetah": "GalilAI/HalfCheetah-v0"}
G = 9.81
#: pane -> (seen factor, its range, {unseen factor: (nominal, shift of 1.0 in its units)})
PANES = {
    "gravity": ("mass", (0.2, 2.0), {"gravity": (-G, G), "gravity_x": (0.0, G)}),
    "friction": ("friction", (0.2, 2.0), {"mass": (1.0, 1.0)}),
}
SHIFTS = (-0.5, -0.25, 0.25, 0.5)
PREFIXES = (50, 100, 200, 400)


def truncated(ex: Examination, n_plans: int) -> Examination:
    """The examination a second search of only its first ``n_plans`` plans would have given."""
    return dataclasses.replace(ex, isolation=ex.isolation[:n_plans], labels=ex.labels[:n_plans],
                               rewards=ex.rewards[:n_plans], plans=ex.plans[:n_plans])


def off_grid(rng: np.random.Generator, low: float, high: float, grid: np.ndarray) -> float:
    while True:
        v = float(rng.uniform(low, high))
        if np.abs(grid - v).min() > 1e-3 * (high - low):
            return round(v, 4)


def test_cases(pane: str, n_id: int, repeats: int, rng: np.random.Generator) -> list[tuple[str, str | None, float, dict]]:
    """``(kind, shifted factor, relative shift, do)`` of every test env of a pane: ``n_id``
    in-distribution envs, then ``repeats`` envs per shifted value, each at a random seen value."""
    seen, (lo, hi), unseen = PANES[pane]
    grid = np.linspace(lo, hi, 9)
    cases = [("id", None, 0.0)] * n_id + [("shift", f, s) for f in unseen for s in SHIFTS for _ in range(repeats)]
    out = []
    for kind, factor, rel in cases:
        do = {seen: off_grid(rng, lo, hi, grid)}
        if factor is not None:
            nominal, unit = unseen[factor]
            do[factor] = round(nominal + rel * unit if factor != "mass" else nominal * (1 + rel), 4)
        out.append((kind, factor, rel, do))
    return out


def run(args: argparse.Namespace) -> None:
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    search = CEMConfig(n_plans=20, n_iterations=args.iterations)
    for robot in args.robots:
        for seed in args.seeds:
            for pane, (seen, (lo, hi), _) in PANES.items():
                grid = np.linspace(lo, hi, 9)
                rng = np.random.default_rng([seed, 7, len(pane)])
                train = [gym.make(ROBOTS[robot], do={seen: float(v)}) for v in grid]
                t0 = time.perf_counter()
                det = GalilAIDetector(search=search, progress=False).fit(train, seed=seed)
                fit_time = time.perf_counter() - t0
                cases = test_cases(pane, args.n_id, args.repeats, rng)
                for kind, factor, rel, do in cases:
                    t = time.perf_counter()
                    ex = det.examine(gym.make(ROBOTS[robot], do=do))
                    row = {"robot": robot, "seed": seed, "pane": pane, "kind": kind, "factor": factor, "rel": rel,
                           "do": do, "fit_time": fit_time, "time": time.perf_counter() - t}
                    if ex is None:
                        row["unstable"] = True
                    else:
                        row["prefix"] = {}
                        for n in PREFIXES:
                            if n > len(ex.rewards):
                                continue
                            e = truncated(ex, n)
                            labels = e.labels[e.best]
                            row["prefix"][n] = {"paper": bool(is_alone(labels, len(labels) - 1)),
                                                **{k: fn(e) for k, fn in STATISTICS.items()}}
                    with out.open("a") as f:
                        f.write(json.dumps(row) + "\n")
                print(f"{robot} seed {seed} {pane}: fit {fit_time:.1f}s, {len(cases)} examinations", flush=True)


def _p_values(x: np.ndarray, probes: np.ndarray) -> np.ndarray:
    return (1 + (probes[None] >= x[:, None]).sum(axis=1)) / (len(probes) + 1)


def auroc(neg: np.ndarray, pos: np.ndarray) -> float:
    if not len(neg) or not len(pos):
        return float("nan")
    greater = (pos[:, None] > neg[None]).mean()
    ties = (pos[:, None] == neg[None]).mean()
    return float(greater + 0.5 * ties)


def analyse(path: Path, n_probes: int = 19, alpha: float = 0.05, splits: int = 200, markdown: bool = False,
            plot: Path | None = None) -> None:
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    rng = np.random.default_rng(0)
    present = set.intersection(*(set(r["prefix"]["400"]) for r in rows if "prefix" in r))  # in every row
    stats = [s for s in [*STATISTICS, "paper"] if s in present]
    table: dict = {}
    for prefix in map(str, PREFIXES):
        print(f"\n== second search: first {prefix} plans ==")
        for robot in dict.fromkeys(r["robot"] for r in rows):
            groups: dict = {}
            for r in rows:
                if r["robot"] == robot and "prefix" in r and prefix in r["prefix"]:
                    groups.setdefault((r["seed"], r["pane"]), []).append(r)
            line = {s: {"auroc": [], "fpr": [], "det25": [], "det50": []} for s in stats}
            for (_, _), rs in groups.items():
                ids = [r for r in rs if r["kind"] == "id"]
                shifted = [r for r in rs if r["kind"] == "shift"]
                if len(ids) <= n_probes or not shifted:
                    continue  # a fit still running
                for s in stats:
                    v_id = np.array([float(r["prefix"][prefix][s]) for r in ids])
                    v_sh = np.array([float(r["prefix"][prefix][s]) for r in shifted])
                    big = np.array([abs(r["rel"]) == 0.5 for r in shifted], dtype=bool)
                    line[s]["auroc"].append(auroc(v_id, v_sh))
                    if s == "paper":
                        line[s]["fpr"].append(v_id.mean())
                        line[s]["det25"].append(v_sh[~big].mean())
                        line[s]["det50"].append(v_sh[big].mean())
                        continue
                    fp, d25, d50 = [], [], []
                    for _ in range(splits):
                        perm = rng.permutation(len(v_id))
                        probes, held = v_id[perm[:n_probes]], v_id[perm[n_probes:]]

                        fp.append((_p_values(held, probes) <= alpha).mean())
                        d25.append((_p_values(v_sh[~big], probes) <= alpha).mean())
                        d50.append((_p_values(v_sh[big], probes) <= alpha).mean())
                    line[s]["fpr"].append(np.mean(fp))
                    line[s]["det25"].append(np.mean(d25))
                    line[s]["det50"].append(np.mean(d50))
            n = sum(1 for r in rows if r["robot"] == robot and "prefix" in r and prefix in r["prefix"])
            print(f"{robot} ({n} examinations, {len(groups)} fits)")
            for s in stats:
                m = {k: np.nanmean(v) for k, v in line[s].items()}
                table[(prefix, robot, s)] = m
                print(f"  {s:18s} AUROC {m['auroc']:.3f}  FPR {m['fpr']:.3f}  det@25% {m['det25']:.3f}  "
                      f"det@50% {m['det50']:.3f}")
    per_factor: dict = {}
    for r in rows:
        if r["kind"] == "shift" and "prefix" in r:
            per_factor.setdefault((r["robot"], r["factor"], r["rel"]), []).append(r["prefix"]["400"]["paper"])
    print("\npaper verdict by factor and shift (400 plans):")
    for k, v in sorted(per_factor.items()):
        print(f"  {k}: {np.mean(v):.2f} of {len(v)}")
    if markdown:
        robots = list(dict.fromkeys(r["robot"] for r in rows))
        print("\n| statistic | " + " | ".join(f"{r}: AUROC / FPR / det 25% / det 50%" for r in robots) + " |")
        print("|---|" + "---|" * len(robots))
        for s in stats:
            cells = [table.get(("400", r, s)) for r in robots]
            print(f"| `{s}` | " + " | ".join("n/a" if c is None else
                  f"{c['auroc']:.2f} / {c['fpr']:.2f} / {c['det25']:.2f} / {c['det50']:.2f}" for c in cells) + " |")
        print("\n| second search, plans | " + " | ".join(f"{r}: `isolation_margin` det 25% / `paper` det 25%, FPR"
                                                      for r in robots) + " |")
        print("|---|" + "---|" * len(robots))
        for prefix in map(str, PREFIXES):
            cells = [(table.get((prefix, r, "isolation_margin")), table.get((prefix, r, "paper"))) for r in robots]
            print(f"| {prefix} | " + " | ".join("n/a" if a is None or b is None else
                  f"{a['det25']:.2f} / {b['det25']:.2f}, {b['fpr']:.2f}" for a, b in cells) + " |")
    if plot is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        robots = list(dict.fromkeys(r["robot"] for r in rows))
        fig, axes = plt.subplots(1, len(robots), figsize=(4 * len(robots), 3.2), sharey=True, squeeze=False)
        budgets = [int(p) for p in map(str, PREFIXES)]
        for ax, robot in zip(axes[0], robots, strict=True):
            for s, colour in (("paper", "tab:gray"), ("isolation_margin", "tab:blue"), ("isolation", "tab:green")):
                got = [table.get((str(b), robot, s)) for b in budgets]
                if any(g is None for g in got):
                    continue
                ax.plot(budgets, [g["det25"] for g in got], "-o", color=colour, label=f"{s}: detection, 25% shifts")
                ax.plot(budgets, [g["fpr"] for g in got], "--x", color=colour, label=f"{s}: false positives")
            ax.set_title(robot)
            ax.set_xscale("log")
            ax.minorticks_off()
            ax.set_xticks(budgets, [str(b) for b in budgets])
            ax.set_xlabel("plans in the second search")
        axes[0][0].set_ylabel("rate")
        axes[0][-1].legend(fontsize=7, loc="center right")
        fig.tight_layout()
        fig.savefig(plot, dpi=110)
        print(f"wrote {plot}")
    times = [r["time"] for r in rows if "time" in r]
    print(f"\nexamination wall time: median {np.median(times):.1f}s; load average {os.getloadavg()}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="runs/verdict-study.jsonl")
    parser.add_argument("--robots", nargs="+", default=list(ROBOTS), choices=list(ROBOTS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--n-id", type=int, default=40)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--iterations", type=int, default=20, help="CEM iterations of 20 plans (both searches)")
    parser.add_argument("--analyse", action="store_true")
    parser.add_argument("--markdown", action="store_true", help="with --analyse: also print the tables as Markdown")
    parser.add_argument("--plot", type=Path, default=None, help="with --analyse: detection and false positives "
                        "against the second search's budget, as a PNG")
    a = parser.parse_args()
    analyse(Path(a.out), markdown=a.markdown, plot=a.plot) if a.analyse else run(a)
