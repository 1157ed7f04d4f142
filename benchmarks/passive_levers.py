"""What the passive monitor's misses need: more training episodes, a larger model, or more epochs.

``active_vs_passive.py``'s passive side (the same training distribution, shifts, reference policy,
calibration with the training-conditional guarantee and 100 fresh in-distribution episodes) with
the PEDM-style monitor varied one lever at a time on one robot: its per-step AUROC of the raw
score, and CUSUM's detections, median delay and false alarms per episode, on the severe mass and
gravity shifts. The targets (PEDM's own paper, severe shifts): per-step AUROC >= 0.9, a median
delay <= 50 steps at <= 5% false alarms per episode.

Every variant of a seed sees the same episodes (the episode seeds depend on the run seed only),
so the variants differ only in the monitor. Rows are stored as JSON lines (resumable: a finished
(robot, seed, variant) is never run again).

    python benchmarks/passive_levers.py --robot halfcheetah --seeds 0 1 --out docs/results/active-vs-passive/levers.jsonl
    python benchmarks/passive_levers.py --report docs/results/active-vs-passive/levers.jsonl
    python benchmarks/passive_levers.py --robot halfcheetah --overhead base train200-wide   # alone: a timing

``--overhead`` times a monitored step (the policy, the simulator and the monitor's score) for each
named variant's model beside the bare step, alternated round by round in one process. The cost of
scoring depends on the model's shape, not on its weights, so each model is trained for one epoch on
10 episodes only.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from active_vs_passive import FULL, PASSIVE_DETECTOR, ROBOTS, alternated_step_times, collect, load, passive_env, passive_side

from galilai_detect.registry import make_passive_detector

#: variant -> (training episodes, PEDM keyword arguments on top of the comparison's)
VARIANTS: dict[str, tuple[int, dict[str, Any]]] = {
    "base": (50, {}),  # the published comparison: 50 episodes, 5 members of 200 x 200, 40 epochs
    "train200": (200, {}),
    "wide": (50, {"hidden_sizes": (400, 400, 400)}),
    "epochs100": (50, {"epochs": 100}),
    "train200-wide": (200, {"hidden_sizes": (400, 400, 400)}),
    "train500": (500, {}),
    "train200-epochs100": (200, {"epochs": 100}),
}
#: the shifts the targets name
SEVERE = (("mass", "severe"), ("gravity", "severe"))
AGGREGATES = ("raw", "CUSUM")


def run(robot: str, seed: int, variant: str) -> dict[str, Any]:
    train, params = VARIANTS[variant]
    config = replace(FULL, train=train, detector_params=params, overhead_steps=0)
    t0 = time.perf_counter()
    result = passive_side(robot, config, seed=seed)
    cells = {}
    for (factor, size), by_agg in result["cells"].items():
        cells[f"{factor} {size}"] = {a: {"detected": m["detection_rate"], "delay": m["median_delay"], "auroc": m["auroc"]}
                                     for a, m in by_agg.items() if a in AGGREGATES}
    return {"robot": robot, "seed": seed, "variant": variant, "train_episodes": train, "params": params,
            "null": {a: result["null"][a] for a in AGGREGATES}, "cells": cells,
            "fit_s": result["fit"]["wall_time"], "wall_s": time.perf_counter() - t0, "load": load()}


def overhead(robot: str, variants: list[str], steps: int = 1000, rounds: int = 5) -> str:
    """Microseconds per step, bare and monitored by each variant's model (medians over ``rounds``
    alternated rounds), with the ratios to the bare step."""
    name, params = PASSIVE_DETECTOR
    policy = FULL.policy
    episodes = collect(passive_env(robot, FULL.steps), 10, 1, FULL.steps, policy)
    detectors = {}
    for v in variants:
        detector = make_passive_detector(name, {**params, "seed": 0, **VARIANTS[v][1], "epochs": 1})
        detector.fit(episodes)
        detectors[v] = detector

    times = alternated_step_times(robot, detectors, steps, policy, rounds)
    bare = sorted(times["bare"])[rounds // 2]
    lines = [f"{robot}: {steps} steps x {rounds} alternated rounds, medians; load average {os.getloadavg()}"]
    for k, ts in times.items():
        t = sorted(ts)[rounds // 2]
        hidden = "" if k == "bare" else f" (hidden {VARIANTS[k][1].get('hidden_sizes', (200, 200))})"
        lines.append(f"  {k:<16} {t * 1e6:8.0f} us per step  x{t / bare:.2f} of bare{hidden}")
    return "\n".join(lines)


def report(path: Path) -> str:
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    lines = ["per-step AUROC of the raw score; CUSUM: detected / median delay (steps); false alarms per episode "
             "(CUSUM, raw) on 100 fresh in-distribution episodes; fit seconds (load average at the end)",
             "robot        seed variant        | mass x1.5: AUROC, CUSUM      | gravity x1.5: AUROC, CUSUM   "
             "| false alarms CUSUM, raw | fit s (load)"]
    for r in sorted(rows, key=lambda r: (r["robot"], r["seed"], list(VARIANTS).index(r["variant"]))):
        parts = []
        for factor, size in SEVERE:
            c = r["cells"][f"{factor} {size}"]
            delay = c["CUSUM"]["delay"]
            parts.append(f"{c['raw']['auroc']:.3f}, {c['CUSUM']['detected']:.2f} / {'-' if delay is None else f'{delay:.0f}':>4}"
                         .ljust(28))
        lines.append(f"{r['robot']:<12} {r['seed']:>4} {r['variant']:<14} | {parts[0]} | {parts[1]} | "
                     f"{r['null']['CUSUM']:.2f}, {r['null']['raw']:.2f}             | {r['fit_s']:.0f} ({r['load']:.1f})")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", choices=list(ROBOTS), default="halfcheetah")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(VARIANTS))
    parser.add_argument("--out", type=Path, default=Path("docs/results/active-vs-passive/levers.jsonl"))
    parser.add_argument("--report", type=Path, help="print the table of a finished --out and exit")
    parser.add_argument("--overhead", nargs="+", choices=list(VARIANTS), help="time a monitored step of these variants")
    args = parser.parse_args()
    if args.report:
        print(report(args.report))
        return
    if args.overhead:
        import torch

        torch.set_num_threads(1)
        print(overhead(args.robot, args.overhead))
        return
    import torch

    torch.set_num_threads(1)  # as active_vs_passive.py runs: the policy's actions then match its episodes bit for bit
    print(f"load average {os.getloadavg()}")
    done = set()
    if args.out.exists():
        done = {(r["robot"], r["seed"], r["variant"]) for r in map(json.loads, args.out.read_text().splitlines()) if r}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for seed in args.seeds:
        for variant in args.variants:
            if (args.robot, seed, variant) in done:
                continue
            row = run(args.robot, seed, variant)
            with args.out.open("a") as f:
                f.write(json.dumps(row) + "\n")
            print(f"{args.robot} seed {seed} {variant}: {row['wall_s']:.0f} s", flush=True)
    print(report(args.out))


if __name__ == "__main__":
    main()
