"""What a sweep will cost before it runs: ``galilai bench plan``.

A sweep's work is known exactly from its file: per detector, the work units the driver will plan
(one per seed, or more when a seed is split to keep workers busy), a fit and a calibration per
unit, a detection per cell and seed. What is not known is the seconds each takes on this machine.
Two sources:

* **a measured probe** (the default): a few real work units of the sweep's own detectors, envs and
  cells, run through the local executor exactly as ``bench run`` runs them, at *reduced budgets*
  where a detector's cost grows linearly with one (GalilAI: the fit's and the second search's CEM
  iterations; the PNN: the search's iterations and the training epochs). The full-budget seconds
  are then extrapolated along those budgets (two or three probe points per detector). A detector
  this module knows nothing about is probed once at its full settings (one fit, one calibration,
  two detections), and so is any detector whose probe unit the extrapolation puts under
  :data:`FULL_PROBE_SECONDS` (measuring it costs little, extrapolating from sub-second probes
  magnifies their timing noise).
* **stored rows** of an earlier run (``--from DIR``): the median fit and calibration seconds and
  the mean seconds per cell of rows with the same task and detector configuration.

The wall-time estimate replays the driver's schedule: units in the order they are submitted, each
to the first free worker.
"""

from __future__ import annotations

import dataclasses
import math
import os
import statistics
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from galilai_detect.bench.executors import CellResult, UnitFailed, make_executor
from galilai_detect.bench.row import RowStatus
from galilai_detect.bench.protocols import protocol_of
from galilai_detect.bench.runner import check_detector_params, check_workers, plan_units
from galilai_detect.bench.store import DB_NAME, ResultStore
from galilai_detect.bench.sweep import DetectorSpec, Sweep
from galilai_detect.bench.work import WorkUnit
from galilai_detect.registry import make_detector, resolve_detector_class

__all__ = ["PhaseSeconds", "DetectorCost", "SweepCost", "check_plan", "plan_sweep", "measure_phases", "stored_phases"]


@dataclass(frozen=True)
class PhaseSeconds:
    """Seconds of one fit, one calibration (all of a unit's probes) and one cell of a detector,
    and ``startup``: what a worker pays once, the first time it runs the detector (imports,
    first-use costs such as torch's)."""

    fit: float
    calibration: float
    cell: float
    source: str = "measured"
    startup: float = 0.0

    def unit(self, n_cells: int) -> float:
        """Seconds of a work unit of ``n_cells`` cells: its fit, its calibration, its cells."""
        return self.fit + self.calibration + n_cells * self.cell


@dataclass(frozen=True)
class DetectorCost:
    """One detector's share of a sweep."""

    label: str
    units: int
    fits: int
    probe_detections: int
    detections: int
    seconds: PhaseSeconds
    unit_cells: tuple[int, ...]
    workers: int = 1

    @property
    def core_seconds(self) -> float:
        """Seconds of one worker the detector's units take together, with each worker's start-up."""
        return (sum(self.seconds.unit(n) for n in self.unit_cells)
                + self.seconds.startup * min(self.workers, self.units))


@dataclass(frozen=True)
class SweepCost:
    """A sweep's cost: per detector, and the wall time on ``workers`` workers."""

    sweep: Sweep
    workers: int
    detectors: tuple[DetectorCost, ...]
    wall_seconds: float
    probe_seconds: float
    load_average: tuple[float, float, float]

    @property
    def core_seconds(self) -> float:
        return sum(d.core_seconds for d in self.detectors)

    def __str__(self) -> str:
        s = self.sweep
        lines = [f"{s.name} ({s.env_id}): {len(s.cells)} cells x {len(s.seeds)} seeds, "
                 f"{s.probes} calibration probes per unit; {self.workers} workers",
                 f"{'detector':16s} {'units':>5s} {'fits':>5s} {'probe det.':>10s} {'detections':>10s} "
                 f"{'start s':>7s} {'fit s':>8s} {'calib. s':>8s} {'s/cell':>8s} {'core-hours':>10s}  source"]
        for d in self.detectors:
            t = d.seconds
            lines.append(f"{d.label:16s} {d.units:5d} {d.fits:5d} {d.probe_detections:10d} {d.detections:10d} "
                         f"{t.startup:7.1f} {t.fit:8.1f} {t.calibration:8.1f} {t.cell:8.2f} {d.core_seconds / 3600:10.2f}  {t.source}")
        lines.append(f"total {self.core_seconds / 3600:.2f} core-hours; about {_duration(self.wall_seconds)} "
                     f"on {self.workers} workers (estimated in {self.probe_seconds:.0f} s; load average "
                     f"{self.load_average[0]:.2f} {self.load_average[1]:.2f} {self.load_average[2]:.2f})")
        return "\n".join(lines)


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


# -- budgets ---------------------------------------------------------------------------------------
#: A probe point: overrides of a detector's params, e.g. ``{("search", "n_iterations"): 2}``.
Overrides = Mapping[tuple[str, ...], int]


def _with_overrides(spec: DetectorSpec, detector: Any, overrides: Overrides) -> DetectorSpec:
    """``spec`` with nested parameters replaced; a search table is filled from the built detector
    first, so a search left at its defaults is reduced, not replaced by a default one."""
    params: dict[str, Any] = dict(spec.params)
    for path, value in overrides.items():
        if len(path) == 2:
            table = params.get(path[0])
            if not isinstance(table, Mapping):
                table = dataclasses.asdict(getattr(detector, path[0]))
            params[path[0]] = {**table, path[1]: value}
        else:
            params[path[0]] = value
    return DetectorSpec(spec.name, params, spec.label, spec.fit)


def _linear_points(full: int, low: int) -> tuple[int, int]:
    """Two probe values of a budget whose cost is linear in it: ``low`` and a quarter of the full
    value (at least ``2 * low``: the wider apart, the less timing noise the extrapolation
    magnifies), or the full value twice when that is no dearer."""
    low = max(1, min(low, full))
    high = max(2 * low, math.ceil(full / 4))
    return (full, full) if full <= high else (low, high)


def _extrapolate(values: tuple[int, int], seconds: tuple[float, float], full: int) -> float:
    (k0, k1), (t0, t1) = values, seconds
    if k0 == k1:
        return (t0 + t1) / 2
    return max(t0, t0 + (t1 - t0) * (full - k0) / (k1 - k0))


@dataclass(frozen=True)
class _Design:
    """Probe points of a detector and how their seconds give the full budget's."""

    points: tuple[Overrides, ...]
    solve: Callable[[list[PhaseSeconds]], PhaseSeconds]
    warm_up: Overrides | None = None


def _galilai_design(det: Any) -> _Design:
    from galilai_detect.galilai.statistics import statistic_entry
    from galilai_detect.galilai.views import FIRST_PLANS

    fit_k = _linear_points(det.search.n_iterations, math.ceil(FIRST_PLANS / det.search.n_plans))
    second_stat = statistic_entry(det.statistic).second_search
    second_detect = det.verdict == "paper" or second_stat  # a second search per detection
    full_j = det.detect_search.n_iterations
    det_k = _linear_points(full_j, 1) if second_detect else (full_j, full_j)
    points = tuple({("search", "n_iterations"): fit_k[i], ("detect_search", "n_iterations"): det_k[i]} for i in (0, 1))
    if points[0] == points[1]:
        points = points[:1]

    def solve(m: list[PhaseSeconds]) -> PhaseSeconds:
        if len(m) == 1:
            return m[0]
        a, b = m
        cal = _extrapolate(det_k, (a.calibration, b.calibration), full_j) if second_stat else (a.calibration + b.calibration) / 2
        return PhaseSeconds(_extrapolate(fit_k, (a.fit, b.fit), det.search.n_iterations), cal,
                            _extrapolate(det_k, (a.cell, b.cell), full_j), "measured, extrapolated")

    return _Design(points, solve, {("search", "n_iterations"): 1, ("search", "n_plans"): 2,
                                   ("detect_search", "n_iterations"): 1, ("detect_search", "n_plans"): 2})


def _pnn_design(det: Any) -> _Design:
    # every phase costs a + b I + c I E: rollouts and KL grow with the search's iterations I (the
    # experiments), training with I times the epochs E. Probes at (1, 1), (I', 1), (I', E') with
    # I', E' a quarter of the full values solve for a, b, c; a search of up to 4 iterations is
    # probed at its full size and only E extrapolated.
    full_i, full_e = det.search.n_iterations, det.train_params["epochs"]
    i_lo, i_hi = _linear_points(full_i, 1)
    e_lo, e_hi = _linear_points(full_e, 1)
    if i_lo == i_hi or e_lo == e_hi:  # one budget at its full value: linear in the other
        pts = [(i_lo, e_lo), (i_hi, e_hi)]
    else:
        pts = [(i_lo, e_lo), (i_hi, e_lo), (i_hi, e_hi)]
    points = tuple({("search", "n_iterations"): i, ("epochs",): e} for i, e in dict.fromkeys(pts))

    def at_full(*t: float) -> float:
        if len(t) == 1:
            return t[0]
        if len(t) == 2:
            if i_lo == i_hi:
                return _extrapolate((e_lo, e_hi), (t[0], t[1]), full_e)
            return _extrapolate((i_lo, i_hi), (t[0], t[1]), full_i)
        c = (t[2] - t[1]) / (i_hi * (e_hi - e_lo))
        b = (t[1] - t[0]) / (i_hi - i_lo) - c * e_lo
        a = t[0] - b * i_lo - c * i_lo * e_lo
        return max(t[2], a + b * full_i + c * full_i * full_e)

    def solve(m: list[PhaseSeconds]) -> PhaseSeconds:
        return PhaseSeconds(*(at_full(*(getattr(x, f) for x in m)) for f in ("fit", "calibration", "cell")),
                            source="measured, extrapolated" if len(m) > 1 else "measured")

    return _Design(points, solve, {("search", "n_iterations"): 1, ("search", "n_plans"): 2, ("epochs",): 1})


#: A probe unit estimated to take at most this many seconds at full settings is run at them.
FULL_PROBE_SECONDS = 30.0

#: Detectors whose cost grows linearly with budgets the probe can shrink, by registry name.
DESIGNS: dict[str, Callable[[Any], _Design]] = {"galilai": _galilai_design, "pnn": _pnn_design}


# -- measuring -------------------------------------------------------------------------------------
def _probe_cells(sweep: Sweep) -> tuple[tuple[float, float], ...]:
    """Two cells: the first in distribution and the farthest shifted (a verdict may cost more or
    less on either)."""
    cells = sweep.cells
    inside = [c for c in cells if sweep.is_in_distribution(c[0])]
    outside = [c for c in cells if not sweep.is_in_distribution(c[0])]
    chosen = [inside[0]] if inside else []
    if outside:
        chosen.append(max(outside, key=lambda c: abs(c[0] - sweep.nominal)))
    return tuple(chosen or cells[:2])


def _run_probe(pool: Any, template: WorkUnit, spec: DetectorSpec, cells: tuple[tuple[float, float], ...],
               unit_id: int, probes: int, check: bool = True) -> PhaseSeconds:
    unit = dataclasses.replace(template, detector=spec, cells=cells, unit_id=unit_id, probes=probes)
    pool.submit(unit)
    rows = []
    while len(rows) < len(cells):
        for event in pool.poll(timeout=1.0):
            if isinstance(event, CellResult):
                rows.append(event.row)
            elif isinstance(event, UnitFailed):
                raise RuntimeError(f"the cost probe of {spec.key!r} failed: {event.reason}")
    failed = [r for r in rows if r.status is not RowStatus.OK]
    if failed and check:
        raise RuntimeError(f"the cost probe of {spec.key!r} failed: {failed[0].error}")
    r0 = rows[0]
    return PhaseSeconds(float(r0.fit_time or 0.0), float(r0.calibration_time or 0.0),
                        statistics.fmean(r.wall_time for r in rows))


def measure_phases(sweep: Sweep, spec: DetectorSpec, template: WorkUnit, pool: Any) -> PhaseSeconds:
    """The seconds of ``spec``'s fit, calibration and cells at the sweep's settings, from probe
    units run on ``pool`` (see the module docstring)."""
    cls = resolve_detector_class(spec.name)
    det = make_detector(cls, spec.params)
    design_fn = next((f for name, f in DESIGNS.items() if cls is resolve_detector_class(name)), None)
    cells = _probe_cells(sweep)
    if design_fn is None:  # unknown cost structure: one unit at full settings
        return dataclasses.replace(_run_probe(pool, template, spec, cells, 0, sweep.probes), source="measured")
    design = design_fn(det)
    startup = 0.0
    if design.warm_up is not None:  # imports and first-use costs, paid once per worker, kept out of the fit
        startup = _run_probe(pool, template, _with_overrides(spec, det, design.warm_up), cells[:1], 0, 0,
                             check=False).fit
    measured = [_run_probe(pool, template, _with_overrides(spec, det, p), cells, i + 1, sweep.probes)
                for i, p in enumerate(design.points)]
    estimate = design.solve(measured)
    if len(design.points) > 1 and estimate.unit(len(cells)) <= FULL_PROBE_SECONDS:
        # cheap at full settings: measure them directly rather than trust an extrapolation from
        # sub-second probes, whose timing noise it magnifies
        full = _run_probe(pool, template, spec, cells, len(design.points) + 1, sweep.probes)
        return dataclasses.replace(full, source="measured", startup=startup)
    return dataclasses.replace(estimate, startup=startup)


def stored_phases(sweep: Sweep, spec: DetectorSpec, directory: str | Path) -> PhaseSeconds | None:
    """Seconds per phase from the ``ok`` rows of ``directory``'s store with the sweep's task and
    ``spec``'s configuration (``None``: there are none)."""
    path = Path(directory) / DB_NAME
    if not path.is_file():
        raise ValueError(f"no results store at {path}")
    with ResultStore(path) as store:
        rows = [r for r in store.rows(status=RowStatus.OK)
                if r["task_id"] == sweep.task_identity() and r["detector_config"] == spec.config_id()]
    if not rows:
        return None
    # the cells of a unit share its fit: one value per (seed, fit_time) pair
    fits = {(r["seed"], r["fit_time"]): (r["fit_time"] or 0.0, r["calibration_time"] or 0.0) for r in rows}
    return PhaseSeconds(statistics.median(f for f, _ in fits.values()), statistics.median(c for _, c in fits.values()),
                        statistics.fmean(r["wall_time"] for r in rows), f"{len(rows)} stored rows")


# -- planning --------------------------------------------------------------------------------------
def _makespan(units: Sequence[tuple[str, float]], startup: Mapping[str, float], workers: int) -> float:
    """The driver's schedule: each ``(detector, seconds)`` unit, in order, to the first free
    worker, which pays the detector's start-up the first time it runs it."""
    free = [0.0] * workers
    seen: list[set[str]] = [set() for _ in range(workers)]
    for key, seconds in units:
        i = min(range(workers), key=free.__getitem__)
        free[i] += seconds + (startup[key] if key not in seen[i] else 0.0)
        seen[i].add(key)
    return max(free, default=0.0)


def check_plan(sweep: Sweep, *, workers: int | None = None, detectors: Sequence[str] | None = None) -> Sweep:
    """What :func:`plan_sweep` checks before it measures anything (``ValueError`` naming what is
    wrong, see there); the sweep restricted to ``detectors``."""
    protocol = protocol_of(sweep)
    protocol.check_plannable(sweep)
    check_workers(workers)
    protocol.check_against_env(sweep)
    if detectors:
        sweep = sweep.select(detectors)
    for spec in sweep.detectors:
        protocol.resolve_detector(spec.name)
        check_detector_params(sweep, spec)
    return sweep


def plan_sweep(sweep: Sweep, *, workers: int | None = None, detectors: Sequence[str] | None = None,
               stored: str | Path | None = None, cells_per_unit: int | None = None) -> SweepCost:
    """The cost of running ``sweep`` from scratch on ``workers`` local workers.

    Args:
        sweep: The sweep.
        workers: Worker processes of the run to plan (default: this machine's CPUs).
        detectors: Only these detectors (labels or names), as ``bench run --detector``.
        stored: A run directory whose stored rows give the seconds (detectors without matching
            rows are measured).
        cells_per_unit: As ``bench run --cells-per-unit``.

    Raises:
        ValueError: the sweep does not fit its env, a detector is unknown or refuses its
            params, ``workers`` is below 1, or the sweep is a passive one (whose cost is its
            episodes: run its ``-quick`` variant to see it).
        RuntimeError: a probe unit failed (its error is in the message).
    """
    t0 = time.perf_counter()
    sweep = check_plan(sweep, workers=workers, detectors=detectors)
    workers = workers or max(1, os.cpu_count() or 1)
    with tempfile.TemporaryDirectory() as tmp, ResultStore(Path(tmp) / DB_NAME) as empty:
        units = plan_units(sweep, empty, workers=workers, cells_per_unit=cells_per_unit)
    costs, pool = [], None
    try:
        for spec in sweep.detectors:
            mine = [u for u in units if u.detector.key == spec.key]
            seconds = stored_phases(sweep, spec, stored) if stored is not None else None
            if seconds is None:
                pool = pool or make_executor("local", workers=1)
                seconds = measure_phases(sweep, spec, mine[0], pool)
            n_cells = tuple(len(u.cells) for u in mine)
            costs.append(DetectorCost(spec.key, len(mine), len(mine), len(mine) * sweep.probes, sum(n_cells),
                                      seconds, n_cells, workers))
    finally:
        if pool is not None:
            pool.close()
    by_key = {c.label: c for c in costs}
    schedule = [(u.detector.key, by_key[u.detector.key].seconds.unit(len(u.cells))) for u in units]
    startup = {c.label: c.seconds.startup for c in costs}
    return SweepCost(sweep, workers, tuple(costs), _makespan(schedule, startup, workers), time.perf_counter() - t0,
                     os.getloadavg())
