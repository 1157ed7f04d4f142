"""The driver: plan the work units a sweep still needs, run them, commit every row.

Planning: for each (detector, seed), the cells without a finished row (see the store's resume
semantics) in canonical order, as one work unit, or split into several when there are fewer
(detector, seed) pairs than workers (or when ``cells_per_unit`` says so). A split costs one
extra fit (and calibration, if the sweep has probes) per piece and never changes a result (see
:mod:`galilai_detect.bench.work`).

Running: units go to an executor; each cell's row is committed as soon as it arrives. A cell
that raises is an ``error`` row with its traceback. When the process running a unit dies (or
the unit fails outside any cell), the cell it was computing becomes an ``error`` row saying so,
and the unit's remaining cells are resubmitted as a new unit.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from tqdm.auto import tqdm

from galilai_detect.bench.executors import CellResult, Executor, UnitFailed, make_executor
from galilai_detect.bench.row import ResultRow, RowStatus, utc_now
from galilai_detect.bench.store import ResultStore
from galilai_detect.bench.sweep import DetectorSpec, Sweep, check_against_env
from galilai_detect.bench.work import EXECUTION_DEFAULTS, Cell, WorkUnit, package_versions
from galilai_detect.registry import resolve_detector_class

__all__ = ["RunSummary", "plan_units", "run_sweep", "DB_NAME"]

#: The database file inside a run's output directory.
DB_NAME = "results.db"


@dataclass
class RunSummary:
    """What a run did."""

    sweep: Sweep
    sweep_id: str
    database: Path
    planned: int = 0
    already_done: int = 0
    ok: int = 0
    errors: int = 0
    units: int = 0
    seconds: float = 0.0
    skipped_detectors: dict[str, str] = field(default_factory=dict)

    def __str__(self) -> str:
        text = (f"{self.sweep.name}: {self.ok} ok, {self.errors} errors of {self.planned} rows to compute "
                f"({self.already_done} already in {self.database}), {self.units} work units, {self.seconds:.1f} s")
        for label, why in self.skipped_detectors.items():
            text += f"\n  skipped detector {label!r}: {why}"
        return text


def gym_error() -> type[Exception]:
    import gymnasium as gym
    return gym.error.Error


def _available(sweep: Sweep, chosen: Sequence[str] | None) -> tuple[list[DetectorSpec], dict[str, str]]:
    specs = list(sweep.select(chosen).detectors) if chosen else list(sweep.detectors)
    usable, skipped = [], {}
    for spec in specs:
        try:
            resolve_detector_class(spec.name)
            usable.append(spec)
        except ValueError as e:
            if chosen:
                raise ValueError(f"detector {spec.key!r} is not available: {e}") from None
            skipped[spec.key] = str(e)
    return usable, skipped


def plan_units(sweep: Sweep, store: ResultStore, detectors: Sequence[DetectorSpec] | None = None,
               keep_errors: bool = False, workers: int = 1, cells_per_unit: int | None = None,
               sweep_id: str | None = None) -> list[WorkUnit]:
    """The work units still to run, ids from 0."""
    done = store.done_keys(sweep, include_errors=keep_errors)
    specs = list(detectors) if detectors is not None else list(sweep.detectors)
    pairs = []
    for seed in sweep.seeds:
        for spec in specs:
            cells = tuple(c for c in sweep.cells if (spec.key, seed, c[0], c[1]) not in done)
            if cells:
                pairs.append((spec, seed, cells))
    if cells_per_unit is not None and cells_per_unit < 1:
        raise ValueError("cells_per_unit must be at least 1")
    units = []
    for spec, seed, cells in pairs:
        if cells_per_unit is None:
            pieces = max(1, math.ceil(workers / len(pairs)))
            size = math.ceil(len(cells) / pieces)
        else:
            size = cells_per_unit
        for start in range(0, len(cells), size):
            units.append(WorkUnit(
                sweep_id=sweep_id or sweep.identity(), task_id=sweep.task_identity(), env_id=sweep.env_id,
                env_kwargs=dict(sweep.env_kwargs), seen_factor=sweep.seen_factor,
                unseen_factor=sweep.unseen_factor, train_values=sweep.train_values, nominal=sweep.nominal,
                detector=spec, seed=seed, cells=cells[start:start + size], unit_id=len(units),
                execution=dict(EXECUTION_DEFAULTS), probes=sweep.probes,
            ))
    return units


def _lost_cell_row(unit: WorkUnit, cell: Cell, reason: str, elapsed: float, started: str) -> ResultRow:
    """The row of a cell whose worker died while computing it (or whose unit failed outside a cell)."""
    return unit.cell_row(cell, status=RowStatus.ERROR, wall_time=elapsed, params=dict(unit.detector.params),
                         versions=package_versions(), error=reason.strip().splitlines()[-1], traceback=reason,
                         started_at=started, finished_at=utc_now())


def run_sweep(sweep: Sweep, out: str | Path, *, detectors: Sequence[str] | None = None,
              executor: str | Executor = "local", workers: int | None = None, address: str | None = None,
              keep_errors: bool = False, cells_per_unit: int | None = None, progress: bool = True) -> RunSummary:
    """Run what ``sweep`` still lacks in ``out``/results.db and return a summary.

    Args:
        sweep: The sweep.
        out: Output directory (created); the database is ``out/results.db``.
        detectors: Labels or names of the detectors to run (default: all the sweep's detectors
            that can be imported; the others are skipped with a warning).
        executor: ``"local"``, ``"ray"``, ``"inline"`` or an :class:`Executor`.
        workers: Processes of the local pool / Ray tasks in flight.
        address: Ray cluster address (``executor="ray"``).
        keep_errors: Do not retry cells whose row is an error.
        cells_per_unit: Cells per work unit (default: a whole seed, split only to use idle workers).
        progress: Show a progress bar.
    """
    t0 = time.perf_counter()
    try:
        check_against_env(sweep)
    except (ImportError, gym_error()) as e:
        if executor != "ray":  # on Ray the env may exist only on the cluster's nodes: the workers will say
            raise ValueError(f"cannot load env {sweep.env_id!r}: {type(e).__name__}: {e}") from None
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    specs, skipped = _available(sweep, detectors)
    for label, why in skipped.items():
        warnings.warn(f"skipping detector {label!r}: {why}", stacklevel=2)
    if not specs:
        raise ValueError(f"none of the sweep's detectors can be imported: {skipped}")
    with contextlib.ExitStack() as owned:  # the executors made here, closed (cancelled on error) on leaving
        pool = executor if isinstance(executor, Executor) else None
        if executor == "ray" and workers is None:
            # the cluster's CPUs, not this driver's, decide how finely the work is split
            pool = owned.enter_context(make_executor("ray", None, address))
        if pool is not None:
            n_workers = pool.workers
        else:
            n_workers = 1 if executor == "inline" else max(1, workers or os.cpu_count() or 1)
        store = owned.enter_context(ResultStore(out / DB_NAME))
        sweep_id = store.register_sweep(sweep)
        summary = RunSummary(sweep, sweep_id, store.path, skipped_detectors=skipped)
        units = plan_units(sweep, store, specs, keep_errors, n_workers, cells_per_unit, sweep_id)
        summary.planned = sum(len(u.cells) for u in units)
        summary.already_done = len(sweep.cells) * len(sweep.seeds) * len(specs) - summary.planned
        summary.units = len(units)
        if units:
            if pool is None:
                # no more local workers than units (each would only pay its start-up)
                n = min(n_workers, len(units)) if executor == "local" else workers
                pool = owned.enter_context(make_executor(executor, n, address))
            _drive(pool, units, store, summary, progress)
    summary.seconds = time.perf_counter() - t0
    return summary


def _drive(pool: Executor, units: list[WorkUnit], store: ResultStore, summary: RunSummary, progress: bool) -> None:
    """Submit ``units``, commit every row as it arrives, resubmit what a dead worker left."""
    remaining = {u.unit_id: list(u.cells) for u in units}
    by_id = {u.unit_id: u for u in units}
    last = {u.unit_id: (time.perf_counter(), utc_now()) for u in units}
    next_id = len(units)
    for u in units:
        pool.submit(u)
    bar = tqdm(total=summary.planned, desc=summary.sweep.name, unit="cell", disable=not progress,
               dynamic_ncols=True, smoothing=0.05)
    with bar:
        while remaining:
            for event in pool.poll(timeout=1.0):
                uid = event.unit_id
                if isinstance(event, CellResult):
                    row = event.row
                    cell = (row.unseen_value, row.seen_value)
                    if uid in remaining and cell in remaining[uid]:
                        remaining[uid].remove(cell)
                        store.write(row)
                        summary.ok += row.status is RowStatus.OK
                        summary.errors += row.status is RowStatus.ERROR
                        bar.update(1)
                        bar.set_postfix(errors=summary.errors, refresh=False)
                    last[uid] = (time.perf_counter(), utc_now())
                    continue
                cells = remaining.pop(uid, [])
                if not cells:
                    continue
                # the unit ended without its remaining cells: the first was in flight when its
                # process died (or the unit failed outside a cell); the others go to a new unit
                reason = (event.reason if isinstance(event, UnitFailed)
                          else "the worker ended the unit before computing this cell")
                unit = by_id[uid]
                since, started = last[uid]
                store.write(_lost_cell_row(unit, cells[0], reason, time.perf_counter() - since, started))
                summary.errors += 1
                bar.update(1)
                if len(cells) > 1:
                    retry = unit.with_cells(tuple(cells[1:]), next_id)
                    by_id[next_id], remaining[next_id] = retry, list(retry.cells)
                    last[next_id] = (time.perf_counter(), utc_now())
                    next_id += 1
                    summary.units += 1
                    pool.submit(retry)
