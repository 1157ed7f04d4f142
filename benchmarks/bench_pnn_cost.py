"""The PNN baseline's cost per cell, and its scores, for the paper's path and cheaper ones, side by side.

For each seed, one work unit of a sweep's PNN per variant, run as a harness worker runs it (fit,
calibration on the sweep's probes, then a few cells; one torch thread, in this process,
instrumented as ``profile_pnn.py`` is). Variants (``--variants``, any of):

* ``paper``: ``PNNDetector()``, the current code path and the paper's method (every test model
  from fresh weights, 40 epochs, one after another): the reference;
* ``stacked``: ``stack=True``, the calibration's 19 test models trained as one stack
  (the same models: its scores must equal ``paper``'s to float roundoff; the script prints the
  largest difference);
* ``warm-E``: ``warm_start=True, test_epochs=E`` (a departure from the paper's method: every
  test model starts from the training model and trains E epochs);
* ``cold-E``: ``test_epochs=E`` (a departure: fresh weights, E epochs).

Printed per variant: the unit's phases, the worker-seconds per cell at the pane's scale (fit and
calibration shared by the sweep's cells per unit, 110 for a full pane: ``(fit + calibration) /
cells + seconds per cell``), its ratio to ``paper``'s; the score distributions over the seeds
(the probes' scores, in distribution by construction; the in-distribution and shifted cells'),
each seed's median beside the pooled quantiles, so a difference between variants can be read
against the seed-to-seed spread; the cells' verdicts (false positives, detections) and the AUROC
of shifted cells against the probes. The load average is printed with the timings: on a shared
machine they are loaded, compare ratios from one run.

    python benchmarks/bench_pnn_cost.py [--sweep hopper-gravity-mass] [--seeds 0 1 2] [--cells 6]
                                        [--variants paper stacked warm-4] [--stages] [--quick]

At the paper's settings each ``paper`` unit takes about half an hour here (the fit's training
model, 19 probe models, the cells' models); ``--quick`` runs tiny models to check the script.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import load_average  # noqa: E402
from profile_pnn import QUICK, pnn_unit, profile_unit, report, warm_up  # noqa: E402

from galilai_detect.bench.active_sweep import is_nominal  # noqa: E402
from galilai_detect.bench.metrics import auroc  # noqa: E402
from galilai_detect.bench.sweep import resolve_sweep  # noqa: E402


def variant_params(name: str) -> dict[str, Any]:
    """The PNN's params of a variant name (see the module docstring)."""
    if name == "paper":
        return {}
    if name == "stacked":
        return {"stack": True}
    kind, _, epochs = name.partition("-")
    if kind in ("warm", "cold") and epochs.isdigit() and int(epochs) >= 1:
        return {"test_epochs": int(epochs), **({"warm_start": True} if kind == "warm" else {})}
    raise argparse.ArgumentTypeError(f"unknown variant {name!r}: paper, stacked, warm-E or cold-E (E epochs)")


def spread_cells(sweep: Any, n: int) -> list[int]:
    """Indices of ``n`` of the sweep's cells: half in distribution, half shifted, evenly spaced."""
    cells = list(sweep.cells)
    inside = [i for i, c in enumerate(cells) if is_nominal(c[0], sweep.nominal)]
    outside = [i for i, c in enumerate(cells) if not is_nominal(c[0], sweep.nominal)]
    k_in = max(1, n // 2) if inside else 0
    pick = [inside[int(j)] for j in np.linspace(0, len(inside) - 1, min(k_in, len(inside))).round()]
    k_out = n - len(pick)
    pick += [outside[int(j)] for j in np.linspace(0, len(outside) - 1, min(k_out, len(outside))).round()]
    return sorted(set(pick))


def quantiles(x: list[float]) -> str:
    if not x:
        return "-"
    q = np.quantile(np.asarray(x, dtype=float), [0.0, 0.25, 0.5, 0.75, 1.0])
    return " / ".join(f"{v:.3g}" for v in q)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sweep", default="hopper-gravity-mass")
    parser.add_argument("--seeds", type=int, nargs="*", default=[0, 1, 2])
    parser.add_argument("--cells", type=int, default=6, help="cells per unit: half in distribution, half shifted")
    parser.add_argument("--variants", type=str, nargs="*", default=["paper", "stacked", "warm-4"])
    parser.add_argument("--params", type=json.loads, default={}, help="params every variant shares, JSON")
    parser.add_argument("--quick", action="store_true", help="tiny models, 2 seeds, 2 cells: check the script")
    parser.add_argument("--stages", action="store_true",
                        help="print each unit's split into data generation, training, KL and overhead, against "
                             "each stage's limit (profile_pnn.py's table)")
    args = parser.parse_args()
    for v in args.variants:
        variant_params(v)
    base = {**(QUICK if args.quick else {}), **args.params}
    seeds = args.seeds[:2] if args.quick else args.seeds
    n_cells = 2 if args.quick else args.cells
    sweep = resolve_sweep(args.sweep)
    full_cells = len(sweep.cells)
    chosen = spread_cells(sweep, n_cells)
    print(f"{args.sweep}: {len(chosen)} of its {full_cells} cells per unit, {sweep.probes} probes, seeds {seeds}; "
          f"shared params {json.dumps(base)}; {load_average()}")

    warm_up(args.sweep)
    results: dict[str, list[dict[str, Any]]] = {v: [] for v in args.variants}
    for seed in seeds:
        for v in args.variants:  # alternating, so the load falls on every variant alike
            unit, _ = pnn_unit(args.sweep, seed, {**base, **variant_params(v)}, None, None)
            unit = dataclasses.replace(unit, cells=tuple(unit.cells[i] for i in chosen))
            profile = profile_unit(unit)
            rows = profile.rows
            calibration_scores = list(rows[0].info.get("calibration_scores", []))
            results[v].append({"seed": seed, "wall": profile.wall, "probes": calibration_scores,
                               "cells": [(r.in_distribution, r.score, r.is_ootd) for r in rows]})
            per_cell = (profile.wall["fit"] + profile.wall["calibration"]) / full_cells + \
                profile.wall["cells"] / len(rows)
            print(f"  seed {seed} {v:10s} fit {profile.wall['fit']:8.1f} s  calibration "
                  f"{profile.wall['calibration']:8.1f} s  {len(rows)} cells {profile.wall['cells']:8.1f} s  "
                  f"-> {per_cell:7.2f} worker-s per cell at {full_cells} cells; {load_average()}", flush=True)
            if args.stages:
                report(profile, full_cells, say=lambda line: print("    " + line.lstrip("\n"), flush=True))

    def per_cell(v: str) -> float:
        return float(np.mean([(r["wall"]["fit"] + r["wall"]["calibration"]) / full_cells
                              + r["wall"]["cells"] / len(r["cells"]) for r in results[v]]))

    ref = args.variants[0]
    print(f"\nworker-seconds per cell at {full_cells} cells per unit (mean over seeds; {load_average()}):")
    for v in args.variants:
        phases = {p: np.mean([r["wall"][p] for r in results[v]]) for p in ("fit", "calibration", "cells")}
        print(f"  {v:10s} {per_cell(v):8.2f}   {per_cell(ref) / per_cell(v):5.2f}x cheaper than {ref}   "
              f"(fit {phases['fit']:.1f} s, calibration {phases['calibration']:.1f} s, "
              f"{phases['cells'] / len(chosen):.2f} s per cell)")
    print("\nscores (quantiles min / 25% / 50% / 75% / max pooled over seeds; then each seed's median):")
    for v in args.variants:
        groups = {"probes": [list(r["probes"]) for r in results[v]],
                  "in-distribution cells": [[s for d, s, _ in r["cells"] if d] for r in results[v]],
                  "shifted cells": [[s for d, s, _ in r["cells"] if not d] for r in results[v]]}
        for g, per_seed in groups.items():
            pooled = [s for x in per_seed for s in x if math.isfinite(s)]
            medians = ", ".join(f"{np.median(x):.3g}" if x else "-" for x in per_seed)
            print(f"  {v:10s} {g:22s} {quantiles(pooled):40s} per seed: {medians}")
        cells = [c for r in results[v] for c in r["cells"]]
        fp = sum(f for d, _, f in cells if d)
        tp = sum(f for d, _, f in cells if not d)
        n_in, n_out = sum(d for d, _, _ in cells), sum(not d for d, _, _ in cells)
        aucs = [auroc([*r["probes"], *[s for d, s, _ in r["cells"] if not d]],
                      [False] * len(r["probes"]) + [True] * sum(not d for d, _, _ in r["cells"])) for r in results[v]]
        print(f"  {v:10s} verdicts: {fp} of {n_in} in-distribution cells flagged, {tp} of {n_out} shifted; "
              f"AUROC shifted vs probes per seed: {', '.join(f'{a:.2f}' for a in aucs)}")
    for v in args.variants:
        if v == "stacked" and "paper" in results:  # the same models: the same scores
            diff = max((abs(a - b) / max(abs(a), abs(b), 1e-300) if a != b else 0.0
                        for x, y in zip(results["paper"], results[v], strict=True)
                        for a, b in zip(x["probes"] + [s for _, s, _ in x["cells"]],
                                        y["probes"] + [s for _, s, _ in y["cells"]], strict=True)), default=0.0)
            print(f"\nstacked vs paper: largest relative score difference {diff:.3g} (the same arithmetic per "
                  "member: expect float roundoff, ~1e-7)")
    print(f"load average at the end: {load_average()}")


if __name__ == "__main__":
    main()
