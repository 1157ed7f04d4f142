"""``galilai bench plan`` against the runs it estimates.

For each sweep: the plan's estimate as ``bench plan`` gives it, the estimate extrapolated from the
reduced-budget probes alone (no measurement at full settings, as for a sweep too dear to probe
at them), then the real run on the same workers; the wall time and each detector's worker-seconds
side by side, with the load average. Run it alone: a second job on the cores skews both sides.

    python benchmarks/bench_plan.py --sweeps hopper-gravity-mass-quick hopper-gravity-mass --seeds 2 1 --detector galilai
"""

from __future__ import annotations

import argparse
import collections
import os
import tempfile
import time
from pathlib import Path

from galilai_detect.bench import plan as plan_mod
from galilai_detect.bench import run_sweep
from galilai_detect.bench.plan import plan_sweep
from galilai_detect.bench.runner import DB_NAME
from galilai_detect.bench.store import ResultStore
from galilai_detect.bench.sweep import resolve_sweep


def core_seconds(directory: Path) -> dict[str, float]:
    """Worker-seconds per detector of a finished run: fits and calibrations once per unit, every cell."""
    with ResultStore(directory / DB_NAME) as store:
        rows = store.rows()
    units: dict[str, dict] = collections.defaultdict(dict)
    cells: dict[str, float] = collections.defaultdict(float)
    for r in rows:
        units[r["detector"]][(r["seed"], r["fit_time"])] = (r["fit_time"] or 0.0) + (r["calibration_time"] or 0.0)
        cells[r["detector"]] += r["wall_time"]
    return {d: sum(units[d].values()) + cells[d] for d in cells}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sweeps", nargs="+", default=["hopper-gravity-mass-quick", "walker2d-mass-friction-quick",
                                                          "hopper-gravity-mass"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[2, 2, 1], help="seeds per sweep (one value: all)")
    parser.add_argument("--detector", action="append", help="only these detectors (repeatable)")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    seeds = args.seeds * len(args.sweeps) if len(args.seeds) == 1 else args.seeds
    print(f"load average before: {os.getloadavg()}")
    for name, n_seeds in zip(args.sweeps, seeds, strict=True):
        sweep = resolve_sweep(name).select(args.detector, n_seeds=n_seeds)
        plan = plan_sweep(sweep, workers=args.workers)
        full_probe = plan_mod.FULL_PROBE_SECONDS
        plan_mod.FULL_PROBE_SECONDS = 0.0  # the reduced probes alone
        try:
            extrapolated = plan_sweep(sweep, workers=args.workers)
        finally:
            plan_mod.FULL_PROBE_SECONDS = full_probe
        with tempfile.TemporaryDirectory() as tmp:
            t = time.perf_counter()
            run_sweep(sweep, tmp, workers=args.workers, progress=False)
            wall = time.perf_counter() - t
            real = core_seconds(Path(tmp))
        print(f"\n{name}, {n_seeds} seeds, {args.workers} workers (load average {os.getloadavg()[0]:.2f}):")
        print(f"  {'':24s} {'plan':>8s} {'probes only':>12s} {'real':>8s} {'plan/real':>10s} {'probes/real':>12s}")
        print(f"  {'wall s':24s} {plan.wall_seconds:8.1f} {extrapolated.wall_seconds:12.1f} {wall:8.1f} "
              f"{plan.wall_seconds / wall:10.2f} {extrapolated.wall_seconds / wall:12.2f}")
        for d, x in zip(plan.detectors, extrapolated.detectors, strict=True):
            r = real[d.label]
            print(f"  {d.label + ' worker-s':24s} {d.core_seconds:8.1f} {x.core_seconds:12.1f} {r:8.1f} "
                  f"{d.core_seconds / r:10.2f} {x.core_seconds / r:12.2f}   ({d.seconds.source}; {x.seconds.source})")
        print(f"  the plan itself took {plan.probe_seconds:.0f} s, the probes-only plan {extrapolated.probe_seconds:.0f} s")
    print(f"\nload average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
