"""Where a PNN work unit's time goes: data generation, training, KL evaluation and the rest.

Runs one work unit of a sweep's PNN exactly as a harness worker does (``fit_unit``: the search,
the training model and the calibration's test models, one per probe env; then ``detect_cell`` per
cell: a test model each), in this process on one torch thread, and splits the wall time of each
phase into stages, timed by wrapping the functions that do them:

* **data generation**: the experiment backend's ``rollout`` (the search's rollouts in the training
  envs, and the experiments rolled out in every probe and test env), and within it the time spent
  inside ``mujoco.rollout`` itself;
* **training**: every ensemble fit (the training model, each test model), counted in samples x
  members processed (epochs x rows x members);
* **KL evaluation**: ``kl_score`` (both models' predictions at the test inputs, the KL);
* **overhead**: the rest (env construction, copies, the CEM's bookkeeping, the harness).

Each stage is printed as a share of the unit's wall time and against its own limit on this
machine: data generation against a bare ``mujoco.rollout`` replaying the same batches (fresh
``MjData``, one thread, none of the backend's work around it), training against the same batched
matmuls in a tight loop at the batch size used (``bench_pnn_limit.py``'s limit, at the model's
own sizes), the KL against its forward matmuls at that rate. The load average is printed beside
the figures: on a shared machine they are loaded figures, compare shares and ratios.

    python benchmarks/profile_pnn.py [--sweep hopper-gravity-mass] [--seed 0] [--cells N]
                                     [--params '{"test_epochs": 8}'] [--quick]

By default the whole unit (the sweep's 110 cells: about two hours on one core); ``--cells N`` runs
the first N of them and extrapolates the unit (cells cost alike); ``--quick`` runs tiny settings
(a reduced search and ensembles, 2 cells) to check the script in a minute.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import torch
from mujoco import rollout as mj_rollout

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import load_average  # noqa: E402

import galilai_envs  # noqa: E402, F401 (registers the GalilAI ids)
from galilai_detect.backends import BACKENDS  # noqa: E402
from galilai_detect.bench import work as work_mod  # noqa: E402
from galilai_detect.bench.protocols import protocol_of  # noqa: E402
from galilai_detect.bench.sweep import DetectorSpec, resolve_sweep  # noqa: E402
from galilai_detect.pnn import detector as detector_mod  # noqa: E402
from galilai_detect.pnn import ensemble as ensemble_mod  # noqa: E402

STAGES = ("data generation", "training", "KL evaluation", "overhead")
PHASES = ("fit", "calibration", "cells")
#: The quick settings: a reduced search and small ensembles (the quick sweeps' scale, smaller).
QUICK = {"search": {"n_plans": 6, "n_iterations": 2}, "ensemble_size": 3, "hidden_sizes": [32, 32], "epochs": 2}


@dataclasses.dataclass
class StageClock:
    """Seconds per (phase, stage), and what the limits need: the ensembles' sizes and the work."""

    phase: str = "fit"
    seconds: dict[tuple[str, str], float] = dataclasses.field(default_factory=lambda: defaultdict(float))
    physics: dict[str, float] = dataclasses.field(default_factory=lambda: defaultdict(float))
    substeps: dict[str, int] = dataclasses.field(default_factory=lambda: defaultdict(int))
    sample_members: dict[tuple[str, int], int] = dataclasses.field(default_factory=lambda: defaultdict(int))
    kl_rows: dict[str, int] = dataclasses.field(default_factory=lambda: defaultdict(int))
    sizes: list[int] | None = None
    members: int = 0
    batch: list[tuple[Any, ...]] = dataclasses.field(default_factory=list)  # one mujoco.rollout call, replayed

    def timed(self, stage: str, fn: Callable[..., Any], count: Callable[..., None] | None = None) -> Callable[..., Any]:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            t = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[self.phase, stage] += time.perf_counter() - t
                if count is not None:
                    count(*args, **kwargs)
        return wrapper


@contextmanager
def instrumented(clock: StageClock) -> Iterator[StageClock]:
    """Wrap the stages' functions (and ``work._calibrate``, which marks the calibration phase)."""
    saved: list[tuple[Any, str, Any]] = []

    def patch(owner: Any, name: str, new: Any) -> None:
        saved.append((owner, name, getattr(owner, name)))
        setattr(owner, name, new)

    for cls in {c for c in BACKENDS.values() if "rollout" in vars(c)}:
        patch(cls, "rollout", clock.timed("data generation", vars(cls)["rollout"]))

    original_physics = mj_rollout.Rollout.rollout

    def physics(pool: Any, models: Any, datas: Any, initial: Any, control: Any = None, *a: Any, **k: Any) -> Any:
        t = time.perf_counter()
        try:
            return original_physics(pool, models, datas, initial, control, *a, **k)
        finally:
            clock.physics[clock.phase] += time.perf_counter() - t
            clock.substeps[clock.phase] += int(np.shape(control)[0] * np.shape(control)[1])
            if not clock.batch:
                clock.batch.append((list(models), np.array(initial), np.array(control)))
    patch(mj_rollout.Rollout, "rollout", physics)

    def count_fit(models: Any, data: Any, seeds: Any, n: int, epochs: int, batch_size: int, *rest: Any) -> None:
        first = models[0]
        clock.sizes, clock.members = first.layer_sizes, first.ensemble_size
        clock.sample_members[clock.phase, batch_size] += n * epochs * first.ensemble_size * len(models)
    patch(ensemble_mod, "_fit_group", clock.timed("training", ensemble_mod._fit_group, count_fit))

    def count_kl(test_model: Any, train_model: Any, states: Any, actions: Any) -> None:
        clock.kl_rows[clock.phase] += len(states)
    patch(detector_mod, "kl_score", clock.timed("KL evaluation", detector_mod.kl_score, count_kl))

    original_calibrate = work_mod._calibrate

    def calibrate(*args: Any, **kwargs: Any) -> Any:
        clock.phase = "calibration"
        try:
            return original_calibrate(*args, **kwargs)
        finally:
            clock.phase = "fit"
    patch(work_mod, "_calibrate", calibrate)
    try:
        yield clock
    finally:
        for owner, name, value in reversed(saved):
            setattr(owner, name, value)


def pnn_unit(sweep_name: str, seed: int, params: dict[str, Any], cells: int | None, probes: int | None) -> Any:
    """The sweep's work unit of a PNN of ``params`` for ``seed``: its first ``cells`` cells."""
    sweep = resolve_sweep(sweep_name)
    protocol = protocol_of(sweep)
    spec = DetectorSpec("pnn", params)
    all_cells = tuple(protocol.cells(sweep))
    unit = protocol.unit(sweep, spec, seed, all_cells if cells is None else all_cells[:cells], sweep.identity(), 0)
    return dataclasses.replace(unit, probes=sweep.probes if probes is None else probes), len(all_cells)


@dataclasses.dataclass
class UnitProfile:
    """A run unit's phase wall times and stage seconds (:func:`profile_unit`)."""

    wall: dict[str, float]
    clock: StageClock
    rows: list[Any]
    n_cells: int

    def stage(self, phase: str, stage: str) -> float:
        if stage == "overhead":
            return self.wall[phase] - sum(self.clock.seconds[phase, s] for s in STAGES[:-1])
        return self.clock.seconds[phase, stage]


def profile_unit(unit: Any) -> UnitProfile:
    """Run ``unit`` as a worker does (fit, calibration, cells), instrumented."""
    torch.set_num_threads(1)
    clock = StageClock()
    with instrumented(clock):
        t = time.perf_counter()
        fitted = work_mod.fit_unit(unit)
        fit_and_calibration = time.perf_counter() - t
        if fitted.error is not None:
            raise RuntimeError(f"the unit's fit failed: {fitted.error}\n{fitted.traceback}")
        calibration = fitted.calibration_time or 0.0
        clock.phase = "cells"
        rows = []
        t = time.perf_counter()
        try:
            for cell in unit.cells:
                rows.append(work_mod.detect_cell(fitted, cell))
        finally:
            fitted.close()
        cells = time.perf_counter() - t
    failed = [r for r in rows if r.status.value != "ok"]
    if failed:
        raise RuntimeError(f"a cell failed: {failed[0].error}")
    wall = {"fit": fit_and_calibration - calibration, "calibration": calibration, "cells": cells}
    return UnitProfile(wall, clock, rows, len(unit.cells))


def warm_up(sweep_name: str) -> None:
    """One tiny unit first: thread pools, allocator and kernel dispatch pay their first-use costs
    here, not in the first measured fit."""
    torch.set_num_threads(1)
    unit, _ = pnn_unit(sweep_name, 0, {**QUICK, "verdict": "paper", "threshold": 1.0}, 1, 0)
    for _ in work_mod.run_unit(unit):
        pass


# -- limits ----------------------------------------------------------------------------------------
def flop_per_sample_member(sizes: list[int]) -> tuple[int, int]:
    """Matmul FLOPs of one member on one sample: (forward, forward + backward)."""
    pairs = list(zip(sizes[:-1], sizes[1:], strict=False))
    forward = sum(2 * i * o for i, o in pairs)
    return forward, 2 * forward + sum(2 * i * o for i, o in pairs[1:])


def matmul_rate(sizes: list[int], members: int, batch: int, seconds: float = 1.0) -> float:
    """Samples x members per second of the model's batched matmuls forward and backward in a
    tight loop (``baddbmm``, two ``bmm`` per layer, into preallocated buffers), one thread."""
    gen = torch.Generator().manual_seed(0)
    w = [torch.rand(members, i, o, generator=gen) * 0.1 for i, o in zip(sizes[:-1], sizes[1:], strict=False)]
    b = [torch.rand(members, 1, o, generator=gen) for o in sizes[1:]]
    x = torch.randn(members, batch, sizes[0], generator=gen)
    g_out = torch.randn(members, batch, sizes[-1], generator=gen)
    z = [torch.empty(members, batch, o) for o in sizes[1:]]
    gw = [torch.empty_like(t) for t in w]
    gh = [torch.empty(members, batch, i) for i in sizes[1:-1]]
    last = len(w) - 1

    def step() -> None:
        h = x
        for i in range(len(w)):
            torch.baddbmm(b[i], h, w[i], out=z[i])
            h = z[i]
        g = g_out
        for i in range(last, -1, -1):
            torch.bmm((z[i - 1] if i else x).transpose(1, 2), g, out=gw[i])
            if i > 0:
                torch.bmm(g, w[i].transpose(1, 2), out=gh[i - 1])
                g = gh[i - 1]

    for _ in range(3):
        step()
    best, n = math.inf, 0
    for _ in range(3):  # best of three: the least disturbed by the rest of the machine
        n, t = 0, time.perf_counter()
        while time.perf_counter() - t < seconds / 3:
            step()
            n += 1
        best = min(best, (time.perf_counter() - t) / n)
    return batch * members / best


def bare_rollout_rate(batch: tuple[Any, ...]) -> float:
    """Substeps per second of a bare ``mujoco.rollout`` of one recorded batch (fresh data, one thread)."""
    models, initial, control = batch
    datas = [mujoco.MjData(models[0])]
    best = math.inf
    for _ in range(3):
        t = time.perf_counter()
        mj_rollout.rollout(models, datas, initial, control)
        best = min(best, time.perf_counter() - t)
    return control.shape[0] * control.shape[1] / best


def report(profile: UnitProfile, full_cells: int, say: Callable[[str], None] = print) -> dict[str, float]:
    """Print the stage table (extrapolated to ``full_cells`` cells); return the unit's seconds per stage."""
    clock, n = profile.clock, profile.n_cells
    scale = {"fit": 1.0, "calibration": 1.0, "cells": full_cells / max(n, 1)}
    stage_s = {s: sum(profile.stage(p, s) * scale[p] for p in PHASES) for s in STAGES}
    wall = sum(profile.wall[p] * scale[p] for p in PHASES)
    # the limits
    rollout_rate = bare_rollout_rate(clock.batch[0]) if clock.batch else math.nan
    substeps = sum(clock.substeps[p] * scale[p] for p in PHASES)
    physics = sum(clock.physics[p] * scale[p] for p in PHASES)
    sizes = clock.sizes or [1, 1]
    forward, both = flop_per_sample_member(sizes)
    by_batch: dict[int, float] = defaultdict(float)
    for (p, b), k in clock.sample_members.items():
        by_batch[b] += k * scale[p]
    rates = {b: matmul_rate(sizes, clock.members or 1, b) for b in by_batch}
    train_limit = sum(k / rates[b] for b, k in by_batch.items())
    kl_rows = sum(clock.kl_rows[p] * scale[p] for p in PHASES)
    best_rate = max(rates.values(), default=math.nan)
    # the KL's forward matmuls (both models, every member) at the training matmuls' FLOP rate
    kl_limit = kl_rows * 2 * (clock.members or 1) * forward / (best_rate * both) if rates else math.nan
    limits = {"data generation": substeps / rollout_rate, "training": train_limit, "KL evaluation": kl_limit,
              "overhead": 0.0}
    extrapolated = f" (the first {n} of {full_cells} cells run, the unit extrapolated)" if n != full_cells else ""
    say(f"\none unit{extrapolated}: wall {wall:.1f} s = fit {profile.wall['fit']:.1f} + calibration "
        f"{profile.wall['calibration']:.1f} + {full_cells} cells x {profile.wall['cells'] / max(n, 1):.2f} s "
        f"({(wall / full_cells):.2f} worker-seconds per cell); {load_average()}")
    say(f"  {'stage':16s} {'fit s':>8s} {'calib. s':>9s} {'cells s':>9s} {'unit s':>9s} {'share':>6s} "
        f"{'limit s':>9s} {'x limit':>8s}")
    for s in STAGES:
        per = [profile.stage(p, s) * scale[p] for p in PHASES]
        ratio = stage_s[s] / limits[s] if limits[s] > 0 else math.nan
        say(f"  {s:16s} {per[0]:8.1f} {per[1]:9.1f} {per[2]:9.1f} {stage_s[s]:9.1f} {stage_s[s] / wall:6.1%} "
            f"{limits[s]:9.1f} {ratio:8.2f}")
    say(f"  data generation: {substeps:,.0f} MuJoCo substeps, {physics:.1f} s inside mujoco.rollout in the run; "
        f"a bare mujoco.rollout replaying one batch runs {rollout_rate:,.0f} substeps/s")
    for b, k in sorted(by_batch.items()):
        say(f"  training: {k:,.0f} samples x members at batch {b} ({both:,} FLOP each, forward + backward, "
            f"sizes {sizes}); the matmul limit at batch {b}: {rates[b]:,.0f} samples x members/s "
            f"({rates[b] * both / 1e9:.1f} GFLOP/s)")
    say(f"  KL evaluation: {kl_rows:,.0f} test inputs, two models of {clock.members} members")
    return {**stage_s, "wall": wall}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sweep", default="hopper-gravity-mass", help="a shipped sweep (or a sweep file)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cells", type=int, default=None, help="run the unit's first N cells (default: all)")
    parser.add_argument("--probes", type=int, default=None, help="calibration probes (default: the sweep's)")
    parser.add_argument("--params", type=json.loads, default={}, help="the PNN's params, JSON (default: the paper's)")
    parser.add_argument("--quick", action="store_true", help="tiny settings, 2 cells: check the script works")
    args = parser.parse_args()
    params = {**(QUICK if args.quick else {}), **args.params}
    cells = 2 if args.quick and args.cells is None else args.cells
    unit, full_cells = pnn_unit(args.sweep, args.seed, params, cells, args.probes)
    print(f"torch {torch.__version__}, 1 torch thread, os.cpu_count() = {os.cpu_count()}; {load_average()}")
    print(f"{args.sweep}, seed {args.seed}, PNN params {json.dumps(params)}: {len(unit.cells)} cells, "
          f"{unit.probes} probes, {len(unit.train_values)} training envs")
    warm_up(args.sweep)
    profile = profile_unit(unit)
    report(profile, len(unit.cells) if args.quick else full_cells)
    print(f"load average at the end: {load_average()}")


if __name__ == "__main__":
    main()
