"""Harm: does a shift hurt the reference policy, and do the detectors flag the envs where it does?

For each locomotion robot with a shipped reference policy (``galilai_detect.policies``):

1. **In-distribution returns.** The policy's mean return on ``--probes`` probe envs of its training
   distribution (mass 0.2-2.0 x nominal), ``--episodes`` seeded episodes each. Their 5th percentile
   is the harm threshold: a cell is *harmful* when its mean return falls below it (so 5% of
   in-distribution envs are harmful by chance).
2. **Return vs mass.** The mean return over a mass grid that reaches past the training range.
3. **Every cell of the shipped panes** (``<robot>-{gravity,gravity_x,friction}-mass``): the mean
   return, its ratio to the in-distribution median, and the harm verdict.
4. **Detection against harm.** Where a stored run of the pane exists under ``docs/results/``
   (``--results``), every detector's flags and scores there are joined on the cell: the share of
   harmful cells flagged, of benign shifted cells flagged, of in-distribution cells flagged, and the
   AUROC of the score for predicting harm; with the disagreements listed.

Writes ``docs/results/harm/<robot>/`` (CSV, JSON, PNGs) and prints the tables. Seeded: reruns give
the same figures bit for bit.

    python benchmarks/harm_study.py                       # all robots with a policy
    python benchmarks/harm_study.py --robots hopper --episodes 2 --probes 19    # quicker
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import time
import tomllib
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SWEEPS = ROOT / "galilai_detect" / "bench" / "sweeps"
ROBOTS = {"hopper": "GalilAI/Hopper-v0", "walker2d": "GalilAI/Walker2d-v0", "halfcheetah": "GalilAI/HalfCheetah-v0"}
PANES = ("gravity-mass", "gravity_x-mass", "mass-friction")


@dataclass
class Args:
    robots: str = "hopper,walker2d,halfcheetah"
    probes: int = 100  # in-distribution probe envs
    episodes: int = 5  # seeded episodes per env
    seed: int = 0
    results: str = str(ROOT / "docs" / "results")  # stored detection runs to join on
    out: str = str(ROOT / "docs" / "results" / "harm")
    reuse: bool = False  # take the returns from a previous run's returns.json (rejoin and redraw only)
    passive: str = "pedm,knn"  # passive detectors joined per cell ("" for none)
    passive_fit: int = 40  # training-distribution episodes a passive detector is fitted on
    passive_calibration: int = 59  # held-out ones its per-episode alarm threshold is calibrated on
    passive_window: int = 10  # the window mean its alarm reads


def parse_args() -> Args:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        names = sorted({f"--{f.name}", f"--{f.name.replace('_', '-')}"}, key=len, reverse=True)  # both spellings
        if isinstance(f.default, bool):
            parser.add_argument(*names, dest=f.name, action="store_true")
        else:
            parser.add_argument(*names, dest=f.name, type=type(f.default), default=f.default)
    return Args(**vars(parser.parse_args()))


def mean_returns(policy: Any, points: list[dict[str, float]], env_id: str, episodes: int, seed: int) -> np.ndarray:
    """Mean return at each factor point (one env per point, all stepped in lock-step)."""
    from galilai_detect.harm import episode_returns

    envs = [gym.make(env_id, do=p) for p in points]
    try:
        return episode_returns(policy, envs, episodes, seed).mean(axis=1)
    finally:
        for env in envs:
            env.close()


def pane_cells(pane: dict[str, Any]) -> list[tuple[float, float, bool]]:
    """``(seen value, unseen value, in distribution)`` of every cell; in distribution when the unseen
    factor is nominal, as the harness has it."""
    seen, unseen = pane["seen"], pane["unseen"]
    return [(float(s), float(u), u == unseen["nominal"]) for u in unseen["values"] for s in seen["test"]]


def stored_rows(results: Path, pane_name: str) -> dict[str, list[dict[str, str]]]:
    """Finished detection rows of the stored runs of the full pane, by detector label (a label's
    rows come from the newest run that has it: ``verdicts/`` before ``full/``, then subgrid runs,
    then the pane's ``-quick`` run, whose cells are a few of the pane's and whose searches are reduced;
    the ten-seed runs of ``panes10/`` and ``default/`` under labels of their own)."""
    by_label: dict[str, list[dict[str, str]]] = {}
    runs = [results / folder / pane_name for folder in ("verdicts", "full")]
    runs += sorted((results / "full").glob(f"{pane_name}-*-subgrid"))  # partial runs of one detector
    runs += [results / "verdicts" / f"{pane_name}-quick"]  # the smoke runs: a few of the pane's cells
    # the full panes at the paper's ten seeds: the shipped sweep's calibrated entry, and the default
    # detector fitted on the distribution (``fit(dist)``, as a user fits it)
    tens = {results / "panes10" / pane_name: " (10 seeds)", results / "default" / f"{pane_name}-default": ""}
    for run in [*runs, *tens]:
        csv_path = run / "results.csv"
        if not csv_path.is_file():
            continue
        here: dict[str, list[dict[str, str]]] = defaultdict(list)
        with csv_path.open() as f:
            for row in csv.DictReader(f):
                if row["status"] == "ok":
                    here[row["detector"]].append(row)
        quick = run.name.endswith("-quick")
        for label, rows in here.items():
            if quick and label in by_label:
                continue  # the pane's full run has this detector
            by_label.setdefault(f"{label} (quick)" if quick else label + tens.get(run, ""), rows)
    return by_label


def passive_rows(policy: Any, env_id: str, seen: tuple[str, float, float], points: list[dict[str, float]],
                 cells: list[tuple[float, float, bool]], args: Args) -> dict[str, list[dict[str, str]]]:
    """Each passive detector's verdict on every cell, in the stored runs' row format.

    The detector watches the reference policy's first episode in the cell (deterministic actions,
    reset seed ``args.seed``), the shift in force from the first step, as a monitor would on a
    deployment that starts in the shifted env. It is fitted on ``passive_fit`` episodes of the
    pane's training distribution and alarms once the window mean of its per-step score exceeds a
    threshold calibrated on ``passive_calibration`` held-out episodes at a per-episode false-alarm
    rate of 0.05 (the OOTD verdicts' alpha). A cell is flagged when its episode alarms; its score
    is the episode's largest window mean over that threshold.
    """
    from galilai_detect.passive import WindowMean, calibrate_scores, collect_transitions
    from galilai_detect.passive.calibration import aggregate_scores
    from galilai_detect.registry import make_passive_detector
    from galilai_envs import TaskDistribution

    factor, lo, hi = seen
    dist = TaskDistribution(env_id, {factor: (lo, hi)})
    train = collect_transitions(dist.make(), policy, args.passive_fit, seed=args.seed + 1)
    cal = collect_transitions(dist.make(), policy, args.passive_calibration, seed=args.seed + 2)
    episodes = [collect_transitions(gym.make(env_id, do=p), policy, 1, seed=args.seed) for p in points]
    out: dict[str, list[dict[str, str]]] = {}
    for name in [n for n in args.passive.split(",") if n]:
        detector = make_passive_detector(name, seed=args.seed).fit(train)
        window = WindowMean(args.passive_window)
        threshold = calibrate_scores(detector.score(cal), cal, alpha=0.05, per="episode", aggregate=window)
        rows = []
        for (s, u, ind), ep in zip(cells, episodes, strict=True):
            peak = float(aggregate_scores(detector.score(ep), ep, window).max())
            rows.append({"seen_value": str(s), "unseen_value": str(u), "in_distribution": str(ind), "seed": str(args.seed),
                         "is_ootd": str(peak > threshold.threshold), "score": str(peak / threshold.threshold)})
        out[f"{name} (passive)"] = rows
    return out


def judge(rows: list[dict[str, str]], harm: dict[tuple[float, float], dict[str, Any]]) -> dict[str, Any]:
    """A detector's flags and scores against the cells' harm verdicts."""
    from galilai_detect.bench.metrics import auroc

    flags: dict[str, list[bool]] = defaultdict(list)
    scores, labels = [], []
    missed, extra = set(), set()
    for row in rows:
        key = (float(row["seen_value"]), float(row["unseen_value"]))
        if key not in harm:
            continue
        cell = harm[key]
        flagged = row["is_ootd"] == "True"
        group = "in-distribution" if cell["in_distribution"] else ("harmful" if cell["harmful"] else "benign shift")
        flags[group].append(flagged)
        if not cell["in_distribution"]:
            scores.append(float(row["score"]))
            labels.append(bool(cell["harmful"]))
            if cell["harmful"] and not flagged:
                missed.add(key)
            if not cell["harmful"] and flagged:
                extra.add(key)
    out = {g: (float(np.mean(v)), len(v)) for g, v in flags.items()}
    out["auroc"] = auroc(scores, labels) if 0 < sum(labels) < len(labels) else float("nan")
    out["missed"] = sorted(missed)
    out["flagged_benign"] = sorted(extra)
    return out


def plot_robot(robot: str, curve: tuple[np.ndarray, np.ndarray], threshold: float, median: float,
               panes: dict[str, dict[str, Any]], detections: dict[str, dict[str, list[dict[str, str]]]],
               out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    masses, returns = curve
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.axvspan(0.2, 2.0, color="tab:green", alpha=0.12, label="training range")
    ax.plot(masses, returns, "o-", ms=3)
    ax.axhline(threshold, color="tab:red", ls="--", lw=1, label="harm threshold (5th pct. in-dist.)")
    ax.axhline(median, color="grey", ls=":", lw=1, label="in-distribution median")
    ax.set(xlabel="mass (x nominal)", ylabel="mean return", title=f"{robot}: reference policy's return vs mass")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "return-vs-mass.png", dpi=120)
    plt.close(fig)

    for name, pane in panes.items():
        dets = detections.get(name, {})
        n = 1 + len(dets)
        ncols = min(2, n)  # two panels a row: 7 in wide, so the ticks stay legible on a printed page
        nrows = -(-n // ncols)
        fig, grid = plt.subplots(nrows, ncols, figsize=(3.5 * ncols, 2.9 * nrows), squeeze=False)
        for ax in grid.ravel()[n:]:
            ax.set_visible(False)
        axes = grid.ravel()[:n].reshape(1, n)
        seen, unseen = pane["seen_values"], pane["unseen_values"]
        ratio = np.array([[pane["cells"][(s, u)]["ratio"] for s in seen] for u in unseen])
        im = axes[0, 0].imshow(ratio, origin="lower", aspect="auto", cmap="RdYlGn", vmin=0, vmax=1.2)
        harmful = np.array([[pane["cells"][(s, u)]["harmful"] for s in seen] for u in unseen])
        for i, j in zip(*np.nonzero(harmful), strict=True):
            axes[0, 0].text(j, i, "x", ha="center", va="center", fontsize=7)
        axes[0, 0].set_title("return / in-dist. median\n(x: harmful)", fontsize=8)
        fig.colorbar(im, ax=axes[0, 0], fraction=0.046)
        for k, (label, rows) in enumerate(sorted(dets.items()), start=1):
            rate = np.full(ratio.shape, np.nan)
            acc: dict[tuple[float, float], list[bool]] = defaultdict(list)
            for row in rows:
                acc[(float(row["seen_value"]), float(row["unseen_value"]))].append(row["is_ootd"] == "True")
            for i, u in enumerate(unseen):
                for j, s in enumerate(seen):
                    if acc.get((s, u)):
                        rate[i, j] = np.mean(acc[(s, u)])
            im = axes[0, k].imshow(rate, origin="lower", aspect="auto", cmap="viridis", vmin=0, vmax=1)
            blank = "\n(blank: cell not in the stored run)" if np.isnan(rate).any() else ""
            axes[0, k].set_title(f"{label}: detection rate{blank}", fontsize=8)
            fig.colorbar(im, ax=axes[0, k], fraction=0.046)
        for ax in axes[0]:
            ax.set_xticks(range(len(seen)), [f"{s:.3g}" for s in seen], fontsize=7, rotation=90)
            ax.set_yticks(range(len(unseen)), [f"{u:.3g}" for u in unseen], fontsize=7)
            ax.set_xlabel(pane["seen_factor"], fontsize=7)
        for ax in grid[:, 0]:
            ax.set_ylabel(pane["unseen_factor"], fontsize=7)
        fig.suptitle(name, fontsize=9)
        fig.tight_layout()
        fig.savefig(out / f"{name}-harm.png", dpi=150)
        plt.close(fig)


def study(robot: str, args: Args) -> dict[str, Any]:
    from galilai_detect import policies
    from galilai_detect.harm import harm_threshold
    from galilai_envs import TaskDistribution

    env_id = ROBOTS[robot]
    policy = policies.load(env_id)
    dist = policy.distribution
    out = Path(args.out) / robot
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    probes: dict[tuple[str, float, float], dict[str, Any]] = {}
    cache_path = out / "returns.json"  # every measured mean return, so a rerun can rejoin without rolling out
    cache: dict[str, Any] = json.loads(cache_path.read_text()) if args.reuse and cache_path.is_file() else {}
    tag = f"episodes={args.episodes},probes={args.probes},seed={args.seed}"

    def measured(key: str, points: list[dict[str, float]]) -> np.ndarray:
        key = f"{key}|{tag}"
        if key not in cache:
            cache[key] = mean_returns(policy, points, env_id, args.episodes, args.seed).tolist()
        return np.asarray(cache[key])

    def reference(factor: str, lo: float, hi: float) -> dict[str, Any]:
        """In-distribution probe returns of ``TaskDistribution(env_id, {factor: (lo, hi)})``."""
        if (factor, lo, hi) not in probes:
            points = TaskDistribution(env_id, {factor: (lo, hi)}).probe_points(args.probes, seed=args.seed)
            r = measured(f"probes:{factor}:{lo}:{hi}", points)
            probes[(factor, lo, hi)] = {"values": [p[factor] for p in points], "returns": r,
                                        "threshold": harm_threshold(r, 0.05), "median": float(np.median(r))}
        return probes[(factor, lo, hi)]

    (factor, (lo, hi)), = dist.seen.items()
    own = reference(factor, lo, hi)  # the policy's own training distribution
    threshold, median = own["threshold"], own["median"]
    masses = np.round(np.linspace(0.1, 3.0, 30), 3)
    curve = measured("return-vs-mass", [{"mass": float(m)} for m in masses])
    nominal = float(measured("nominal", [{}])[0])

    panes: dict[str, dict[str, Any]] = {}
    detections: dict[str, dict[str, list[dict[str, str]]]] = {}
    judged: dict[str, dict[str, Any]] = {}
    for pane_suffix in PANES:
        name = f"{robot}-{pane_suffix}"
        spec = tomllib.loads((SWEEPS / f"{name}.toml").read_text())
        cells = pane_cells(spec)
        ref = reference(spec["seen"]["factor"], float(min(spec["seen"]["train"])), float(max(spec["seen"]["train"])))
        points = [{spec["seen"]["factor"]: s, spec["unseen"]["factor"]: u} for s, u, _ in cells]
        returns = measured(f"pane:{name}", points)
        info = {(s, u): {"in_distribution": ind, "mean_return": float(r), "ratio": float(r / ref["median"]),
                         "harmful": bool(r < ref["threshold"])}
                for (s, u, ind), r in zip(cells, returns, strict=True)}
        panes[name] = {"cells": info, "threshold": ref["threshold"], "median": ref["median"],
                       "probe_harmful_share": float(np.mean(ref["returns"] < ref["threshold"])), "seen_values": [float(v) for v in spec["seen"]["test"]],
                       "unseen_values": [float(v) for v in spec["unseen"]["values"]],
                       "seen_factor": spec["seen"]["factor"], "unseen_factor": spec["unseen"]["factor"]}
        with (out / f"{name}-returns.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["seen_value", "unseen_value", "in_distribution", "mean_return", "return_ratio", "harmful"])
            for (s, u), c in info.items():
                w.writerow([s, u, c["in_distribution"], f"{c['mean_return']:.6g}", f"{c['ratio']:.4f}", c["harmful"]])
        detections[name] = stored_rows(Path(args.results), name)
        if args.passive:
            seen = (spec["seen"]["factor"], float(min(spec["seen"]["train"])), float(max(spec["seen"]["train"])))
            detections[name].update(passive_rows(policy, env_id, seen, points, cells, args))
        judged[name] = {label: judge(rows, info) for label, rows in detections[name].items()}
    cache.setdefault(f"wall_time_s|{tag}", time.perf_counter() - t0)  # the measuring run's, kept on reuse
    wall = float(cache[f"wall_time_s|{tag}"])
    cache_path.write_text(json.dumps(cache))
    plot_robot(robot, (masses, curve), threshold, median, panes, detections, out)
    summary = {
        "env_id": env_id, "episodes": args.episodes, "probes": args.probes, "seed": args.seed,
        "nominal_return": nominal, "in_distribution_median": median, "harm_threshold": threshold,
        "probe_harmful_share": float(np.mean(own["returns"] < threshold)),
        "return_vs_mass": {f"{m:g}": float(r) for m, r in zip(masses, curve, strict=True)},
        "panes": {name: {
            "cells": len(p["cells"]), "harm_threshold": p["threshold"], "in_distribution_median": p["median"],
            "probe_harmful_share": p["probe_harmful_share"],
            "harmful_shifted": sum(c["harmful"] and not c["in_distribution"] for c in p["cells"].values()),
            "shifted": sum(not c["in_distribution"] for c in p["cells"].values()),
            "harmful_in_distribution": sum(c["harmful"] and c["in_distribution"] for c in p["cells"].values()),
            "in_distribution": sum(c["in_distribution"] for c in p["cells"].values()),
            "detectors": {label: {k: (v if k not in ("missed", "flagged_benign") else [list(x) for x in v])
                                  for k, v in j.items()} for label, j in judged[name].items()},
        } for name, p in panes.items()},
        "wall_time_s": wall,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    with (out / "probe-returns.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["factor", "low", "high", "value", "mean_return"])
        for (fac, a, b), ref in probes.items():
            for v, r in zip(ref["values"], ref["returns"], strict=True):
                w.writerow([fac, a, b, f"{v:.6g}", f"{r:.6g}"])
    return summary


def report(robot: str, s: dict[str, Any]) -> list[str]:
    """The robot's Markdown section (printed, and written into the summary page)."""
    lines: list[str] = []
    print = lines.append  # noqa: A001 - the section is collected, then printed by the caller
    seeds = f"reset seeds {s['seed']}-{s['seed'] + s['episodes'] - 1}"
    print(f"\n### {robot}: nominal return {s['nominal_return']:.0f} ({seeds}), in-distribution median "
          f"{s['in_distribution_median']:.0f}, harm threshold {s['harm_threshold']:.0f} "
          f"(probes below it: {s['probe_harmful_share']:.2f}), {s['wall_time_s']:.0f} s")
    print("return vs mass: " + ", ".join(f"{m}:{r:.0f}" for m, r in s["return_vs_mass"].items()))
    print("| pane (harm threshold) | harmful / shifted cells | harmful in-dist. cells | detector | harmful flagged | "
          "benign shift flagged | in-dist. flagged | AUROC (score vs harm) |")
    print("|---|---|---|---|---|---|---|---|")
    for name, p in s["panes"].items():
        head = f"| {name} ({p['harm_threshold']:.0f}) | {p['harmful_shifted']}/{p['shifted']} | {p['harmful_in_distribution']}/{p['in_distribution']} "
        if not p["detectors"]:
            print(head + "| (no stored run) | | | | |")
        for label, d in sorted(p["detectors"].items()):
            cell = lambda g: f"{d[g][0]:.2f} (n={d[g][1]})" if g in d else "-"  # noqa: E731
            print(head + f"| {label} | {cell('harmful')} | {cell('benign shift')} | {cell('in-distribution')} "
                         f"| {d['auroc']:.2f} |")
    print("")
    for name, p in s["panes"].items():
        for label, d in sorted(p["detectors"].items()):
            if d["missed"]:
                print(f"- {name}, {label}: harmful cells missed (seen, unseen): "
                      + ", ".join(f"({a:g}, {b:g})" for a, b in d["missed"]))
            if d["flagged_benign"]:
                print(f"- {name}, {label}: {len(d['flagged_benign'])} cells flagged where the policy lost less than "
                      "the harm threshold")
    return lines


def training_table() -> str:
    """The shipped policies' training records as a Markdown table."""
    from galilai_detect import policies

    zoo = {"hopper": 2410, "walker2d": 3479, "halfcheetah": 5819}  # RL Zoo's PPO benchmark, v3 envs, 1M steps
    rows = ["| robot | hyperparameters | steps (shipped weights at) | wall time | nominal return (5 episodes) | "
            "mean over the training range | RL Zoo PPO | ratio |",
            "|---|---|---|---|---|---|---|---|"]
    for robot, env_id in ROBOTS.items():
        if env_id not in policies.available():
            rows.append(f"| {robot} | not shipped | | | | | {zoo[robot]} | |")
            continue
        t = policies.load(env_id).training
        last = t["learning_curve"][-1]
        source = t["hyperparameters_source"].split(":")[0]
        if t["hyperparameters"].get("lr_schedule", "constant") != "constant":
            source += f", {t['hyperparameters']['lr_schedule']} learning rate"
        at = f" ({t['selected_step']:,})" if t.get("selected_step", t["timesteps"]) != t["timesteps"] else ""
        over = f"{last['range_mean']:.0f}" if "range_mean" in last else "-"
        rows.append(f"| {robot} | {source} | {t['timesteps']:,}{at} | "
                    f"{t['wall_time_s'] / 60:.0f} min | {last['eval_mean']:.0f} +- {last['eval_std']:.0f} | {over} | "
                    f"{zoo[robot]} | {last['eval_mean'] / zoo[robot]:.2f} |")
    return "\n".join(rows) + "\n"


def main() -> None:
    args = parse_args()
    import torch

    torch.set_num_threads(1)
    before = os.getloadavg()
    print(f"load average before: {before}")
    sections: list[str] = []
    for robot in [r.strip() for r in args.robots.split(",") if r.strip()]:
        from galilai_detect import policies

        if ROBOTS[robot] not in policies.available():
            print(f"\n## {robot}: no shipped policy; skipped")
            continue
        lines = report(robot, study(robot, args))
        print("\n".join(lines))
        sections += lines
    after = os.getloadavg()
    print(f"\nload average after: {after}")
    out = Path(args.out)
    (out / "summary.txt").write_text(
        f"<!-- written by benchmarks/harm_study.py ({args.probes} probes, {args.episodes} episodes, seed "
        f"{args.seed}; load {before[0]:.1f} -> {after[0]:.1f}) -->\n" + "\n".join(sections).lstrip("\n") + "\n")
    table = Path(ROOT / "docs" / "results" / "policies")
    table.mkdir(parents=True, exist_ok=True)
    (table / "training-table.txt").write_text(training_table())


if __name__ == "__main__":
    main()
