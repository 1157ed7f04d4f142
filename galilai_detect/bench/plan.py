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
  :data:`FULL_PROBE_SECONDS` and under :data:`PROBE_SHARE` of the detector's estimated
  worker-seconds (measuring it then costs little, and extrapolating from sub-second probes
  magnifies their timing noise). A known detector's probes calibrate on
  :data:`CALIBRATION_PROBES` probe envs (at a raised ``alpha`` that allows so few), not on the
  sweep's: a calibration examines each probe as a detection examines its test env, so its seconds
  are linear in the probes, and the sweep's count is extrapolated (the PNN's paper verdict costs
  the same for any count from ``calibration_envs`` on). So the planning costs a fraction of
  the run: a few reduced units per detector.
* **stored rows** of an earlier run (``--from DIR``): the median fit and calibration seconds and
  the mean seconds per cell of rows with the same task and detector configuration. A detector
  without such rows is measured, and ``plan_sweep``'s ``log`` says why it had none.

The wall-time estimate replays the driver's schedule: units in the order they are submitted, each
to the first free worker; then scales it for the machine's load (:func:`load_factor`): the probes
ran on one worker beside the load the machine had when the plan began, the run's workers will
share the cores with it too, each getting less of one when the workers and the load outnumber the
cores.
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
from galilai_detect.detection import uses_calibration
from galilai_detect.registry import make_detector, resolve_detector_class

__all__ = ["PhaseSeconds", "DetectorCost", "SweepCost", "check_plan", "plan_sweep", "measure_phases", "stored_phases",
           "load_factor", "FULL_PROBE_SECONDS", "PROBE_SHARE", "CALIBRATION_PROBES"]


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
    cpus: int = 1
    load_factor: float = 1.0
    idle_wall_seconds: float | None = None

    @property
    def core_seconds(self) -> float:
        """Worker-seconds of every unit, at the speed the probes ran at."""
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
        load = self.load_average[0]
        lines.append(f"total {self.core_seconds / 3600:.2f} core-hours; about {_duration(self.wall_seconds)} "
                     f"on {self.workers} workers at this load"
                     + (f" ({_duration(self.idle_wall_seconds)} on an idle machine)"
                        if self.idle_wall_seconds is not None and abs(self.idle_wall_seconds - self.wall_seconds) >= 1
                        else ""))
        lines.append(f"load average {load:.2f} {self.load_average[1]:.2f} {self.load_average[2]:.2f} on {self.cpus} "
                     f"CPUs when the plan began: the probes ran on one worker beside it, the run's {self.workers} "
                     f"workers will too, so a unit will take {self.load_factor:.2f}x the probe's seconds (in the "
                     "wall time, not in the seconds per phase)")
        share = f", {self.probe_seconds / self.wall_seconds:.0%} of the run" if self.wall_seconds > 0 else ""
        lines.append(f"estimated in {self.probe_seconds:.0f} s{share}")
        return "\n".join(lines)


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


# -- budgets ---------------------------------------------------------------------------------------
#: A probe point: overrides of a detector's params, e.g. ``{("search", "n_iterations"): 2}``.
Overrides = Mapping[tuple[str, ...], Any]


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
    magnifies), or the full value twice when one probe at it costs no more than the two (a
    budget of 3 is measured, not extrapolated from 1 and 2, which doubles the noise of their
    difference)."""
    low = max(1, min(low, full))
    high = max(2 * low, math.ceil(full / 4))
    return (full, full) if full <= low + high else (low, high)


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
    calibration: "_ProbeCalibration | None" = None


@dataclass(frozen=True)
class _ProbeCalibration:
    """How the probe units calibrate: on ``probes`` envs with ``overrides`` applied (an ``alpha``
    that allows that few), their calibration seconds times ``scale`` being the sweep's."""

    probes: int
    overrides: Overrides
    scale: float


#: Probe envs a known detector's probe units calibrate on (their seconds are scaled to the sweep's).
CALIBRATION_PROBES = 2


def _per_probe_calibration(det: Any, probes: int) -> _ProbeCalibration:
    """A calibration whose seconds are linear in its probes (each examined as a test env is):
    :data:`CALIBRATION_PROBES` of them, at an ``alpha`` whose p-values need no more and the
    marginal guarantee; none when the sweep has no probes or the verdict reads no calibration."""
    if not probes or not uses_calibration(det):
        return _ProbeCalibration(0, {}, 0.0)
    k = min(probes, CALIBRATION_PROBES)
    return _ProbeCalibration(k, {("alpha",): 0.5, ("guarantee",): "marginal"}, probes / k)


def _galilai_design(det: Any, probes: int) -> _Design:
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
                                   ("detect_search", "n_iterations"): 1, ("detect_search", "n_plans"): 2},
                   _per_probe_calibration(det, probes))


def _pnn_design(det: Any, probes: int) -> _Design:
    # every phase costs a + b I + c I E: rollouts and KL grow with the search's iterations I (the
    # experiments), training with I times the epochs E of the phase's models: the fit's training
    # model ``epochs``, the calibration's and the cells' test models ``test_epochs`` when the
    # detector sets them apart (else ``epochs`` too). Probes at (1, low), (I', low), (I', high)
    # with I' and the high epochs a quarter of the full values solve for a, b, c; a search of up
    # to 3 iterations, or epochs of up to 3, are probed at their full size.
    full_i, full_e = det.search.n_iterations, det.train_params["epochs"]
    full_t = getattr(det, "test_epochs", None)
    i_lo, i_hi = _linear_points(full_i, 1)
    # per phase: (its epochs parameter, the epochs at the low and the high probe, the full value)
    e_pts = (*_linear_points(full_e, 1), full_e)
    t_pts = e_pts if full_t is None else (*_linear_points(full_t, 1), full_t)
    flat = e_pts[0] == e_pts[1] and t_pts[0] == t_pts[1]  # no epochs budget to extrapolate
    levels = [(i_lo, 0), (i_hi, 0), (i_hi, 1)]
    if i_lo == i_hi:
        levels = [(i_lo, 0), (i_hi, 1)]
    if flat:
        levels = [(i_lo, 0), (i_hi, 0)]
    levels = list(dict.fromkeys(levels))

    def overrides(i: int, level: int) -> dict[tuple[str, ...], Any]:
        out: dict[tuple[str, ...], Any] = {("search", "n_iterations"): i, ("epochs",): e_pts[level]}
        if full_t is not None:
            out[("test_epochs",)] = t_pts[level]
        return out

    points = tuple(overrides(i, level) for i, level in levels)

    def at_full(epochs: tuple[int, int, int], t: tuple[float, ...]) -> float:
        e_lo, e_hi, e_full = epochs
        if len(t) == 1:
            return t[0]
        if len(t) == 2:
            if i_lo == i_hi:  # the search at its full size: linear in the epochs
                return _extrapolate((e_lo, e_hi), (t[0], t[1]), e_full)
            return _extrapolate((i_lo, i_hi), (t[0], t[1]), full_i)
        if e_lo == e_hi:  # this phase's epochs at their full value in both (I', .) probes
            return _extrapolate((i_lo, i_hi), (t[0], (t[1] + t[2]) / 2), full_i)
        c = (t[2] - t[1]) / (i_hi * (e_hi - e_lo))
        b = (t[1] - t[0]) / (i_hi - i_lo) - c * e_lo
        a = t[0] - b * i_lo - c * i_lo * e_lo
        return max(t[2], a + b * full_i + c * full_i * e_full)

    def solve(m: list[PhaseSeconds]) -> PhaseSeconds:
        return PhaseSeconds(at_full(e_pts, tuple(x.fit for x in m)), at_full(t_pts, tuple(x.calibration for x in m)),
                            at_full(t_pts, tuple(x.cell for x in m)),
                            source="measured, extrapolated" if len(m) > 1 else "measured")

    calibration = _per_probe_calibration(det, probes)
    if calibration.probes and getattr(det, "verdict", None) == "paper":
        # the paper's threshold scores calibration_envs of the probes over its seeds, however many
        # there are: probe with as many as it scores, the cost is the sweep's
        k = min(probes, det.calibration_envs)
        calibration = _ProbeCalibration(k, {}, 1.0)
    warm_up: dict[tuple[str, ...], Any] = {("search", "n_iterations"): 1, ("search", "n_plans"): 2, ("epochs",): 1}
    if full_t is not None:
        warm_up[("test_epochs",)] = 1
    return _Design(points, solve, warm_up, calibration)


#: A probe unit estimated to take at most this many seconds at full settings is run at them...
FULL_PROBE_SECONDS = 30.0
#: ... when that costs at most this share of the detector's estimated worker-seconds (so the plan
#: of a small sweep does not cost as much as the sweep).
PROBE_SHARE = 0.1

#: Detectors whose cost grows linearly with budgets the probe can shrink, by registry name: a
#: function of the built detector and the sweep's calibration probes per unit.
DESIGNS: dict[str, Callable[[Any, int], _Design]] = {"galilai": _galilai_design, "pnn": _pnn_design}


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


def measure_phases(sweep: Sweep, spec: DetectorSpec, template: WorkUnit, pool: Any,
                   unit_cells: Sequence[int] | None = None) -> PhaseSeconds:
    """The seconds of ``spec``'s fit, calibration and cells at the sweep's settings, from probe
    units run on ``pool`` (see the module docstring); ``unit_cells``: the cells of each of the
    detector's units in the run (default: the template's), which bound what a measurement at
    full settings may cost (:data:`PROBE_SHARE`)."""
    cls = resolve_detector_class(spec.name)
    det = make_detector(cls, spec.params)
    design_fn = next((f for name, f in DESIGNS.items() if cls is resolve_detector_class(name)), None)
    cells = _probe_cells(sweep)
    if design_fn is None:  # unknown cost structure: one unit at full settings
        return dataclasses.replace(_run_probe(pool, template, spec, cells, 0, sweep.probes), source="measured")
    design = design_fn(det, sweep.probes)
    cal = design.calibration or _ProbeCalibration(sweep.probes, {}, 1.0)

    def probe(overrides: Overrides, unit_id: int) -> PhaseSeconds:
        t = _run_probe(pool, template, _with_overrides(spec, det, {**overrides, **cal.overrides}), cells, unit_id,
                       cal.probes)
        return dataclasses.replace(t, calibration=t.calibration * cal.scale)

    startup = 0.0
    if design.warm_up is not None:  # imports and first-use costs, paid once per worker, kept out of the fit
        startup = _run_probe(pool, template, _with_overrides(spec, det, design.warm_up), cells[:1], 0, 0,
                             check=False).fit
    estimate = design.solve([probe(p, i + 1) for i, p in enumerate(design.points)])
    total = sum(estimate.unit(n) for n in (unit_cells or (len(template.cells),)))
    # what measuring at full settings costs: the unit's fit, the probes' calibration, two cells
    full_cost = estimate.fit + estimate.calibration / (cal.scale or 1.0) + len(cells) * estimate.cell
    if len(design.points) > 1 and full_cost <= min(FULL_PROBE_SECONDS, PROBE_SHARE * total):
        # cheap at full settings: measure them directly rather than trust an extrapolation from
        # sub-second probes, whose timing noise it magnifies
        full = probe({}, len(design.points) + 1)
        return dataclasses.replace(full, source="measured", startup=startup)
    return dataclasses.replace(estimate, startup=startup)


def stored_phases(sweep: Sweep, spec: DetectorSpec, directory: str | Path) -> PhaseSeconds | None:
    """Seconds per phase from the ``ok`` rows of ``directory``'s store with the sweep's task and
    ``spec``'s configuration (``None``: there are none, :func:`why_none_stored` says why)."""
    rows = [r for r in _stored_rows(directory)
            if r["task_id"] == sweep.task_identity() and r["detector_config"] == spec.config_id()]
    if not rows:
        return None
    # the cells of a unit share its fit: one value per (seed, fit_time) pair
    fits = {(r["seed"], r["fit_time"]): (r["fit_time"] or 0.0, r["calibration_time"] or 0.0) for r in rows}
    return PhaseSeconds(statistics.median(f for f, _ in fits.values()), statistics.median(c for _, c in fits.values()),
                        statistics.fmean(r["wall_time"] for r in rows), f"{len(rows)} stored rows")


def _stored_rows(directory: str | Path) -> list[dict[str, Any]]:
    path = Path(directory) / DB_NAME
    if not path.is_file():
        raise ValueError(f"no results store at {path}")
    with ResultStore(path) as store:
        return store.rows(status=RowStatus.OK)


def why_none_stored(sweep: Sweep, spec: DetectorSpec, directory: str | Path) -> str:
    """Why ``directory``'s store has no ``ok`` rows :func:`stored_phases` can use for ``spec``: one
    phrase (the rows it has of the detector are of another task or configuration, or there are none)."""
    rows = _stored_rows(directory)
    task = [r for r in rows if r["task_id"] == sweep.task_identity()]
    mine = [r for r in rows if r["detector"] == spec.key or r["detector_name"] == spec.name]
    if not rows:
        return f"{directory} holds no ok rows"
    if not task:
        return (f"none of the {len(rows)} ok rows in {directory} is of this sweep's task (its env, factors or "
                "values differ)")
    same_task = [r for r in mine if r["task_id"] == sweep.task_identity()]
    if same_task:
        return (f"{directory} has {len(same_task)} ok rows of {spec.name!r} on this task, but with other params "
                "than the sweep's")
    return f"{directory} has {len(task)} ok rows of this task, none of {spec.key!r}"


def load_factor(load: float, cpus: int, workers: int) -> float:
    """How many times as long a unit takes in the run as in the probe, given ``load`` other
    runnable processes on ``cpus`` CPUs (the load average when the plan began).

    The cores are shared evenly: the probe's one worker ran beside the load, at
    ``min(1, cpus / (load + 1))`` of a core; each of the run's ``workers`` will run at
    ``min(1, cpus / (load + workers))``. On 2 CPUs with one other busy process, a probe has a core
    to itself while 2 workers get two thirds of one each: units take 1.5x as long. The estimate
    assumes the load stays as it was.
    """
    cpus = max(1, cpus)
    probe = max(1.0, (load + 1) / cpus)
    run = max(1.0, (load + workers) / cpus)
    return run / probe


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
               stored: str | Path | None = None, cells_per_unit: int | None = None,
               log: Callable[[str], None] | None = None) -> SweepCost:
    """The cost of running ``sweep`` from scratch on ``workers`` local workers.

    Args:
        sweep: The sweep.
        workers: Worker processes of the run to plan (default: this machine's CPUs).
        detectors: Only these detectors (labels or names), as ``bench run --detector``.
        stored: A run directory whose stored rows give the seconds (detectors without matching
            rows are measured, and ``log`` says why they had none).
        cells_per_unit: As ``bench run --cells-per-unit``.
        log: Called with a line before each detector is measured (and why, under ``stored``).

    Raises:
        ValueError: the sweep does not fit its env, a detector is unknown or refuses its
            params, ``workers`` is below 1, or the sweep is a passive one (whose cost is its
            episodes: run its ``-quick`` variant to see it).
        RuntimeError: a probe unit failed (its error is in the message).
    """
    t0 = time.perf_counter()
    load = os.getloadavg()  # before any probe adds to it: the machine's own load
    say = log or (lambda line: None)
    sweep = check_plan(sweep, workers=workers, detectors=detectors)
    cpus = max(1, os.cpu_count() or 1)
    workers = workers or cpus
    with tempfile.TemporaryDirectory() as tmp, ResultStore(Path(tmp) / DB_NAME) as empty:
        units = plan_units(sweep, empty, workers=workers, cells_per_unit=cells_per_unit)
    costs, pool, from_rows = [], None, set()
    try:
        for spec in sweep.detectors:
            mine = [u for u in units if u.detector.key == spec.key]
            n_cells = tuple(len(u.cells) for u in mine)
            calibrated = uses_calibration(make_detector(resolve_detector_class(spec.name), spec.params))
            seconds = stored_phases(sweep, spec, stored) if stored is not None else None
            if seconds is not None:
                from_rows.add(spec.key)
                if not calibrated:  # rows of a version that calibrated it anyway: the run will not
                    seconds = dataclasses.replace(seconds, calibration=0.0)
            else:
                why = f" ({why_none_stored(sweep, spec, stored)})" if stored is not None else ""
                say(f"measuring {spec.key}{why}: a few probe units at reduced budgets ...")
                pool = pool or make_executor("local", workers=1)
                seconds = measure_phases(sweep, spec, mine[0], pool, n_cells)
                if stored is not None:
                    seconds = dataclasses.replace(seconds, source=f"{seconds.source} (none stored)")
            costs.append(DetectorCost(spec.key, len(mine), len(mine), len(mine) * sweep.probes * calibrated,
                                      sum(n_cells), seconds, n_cells, workers))
    finally:
        if pool is not None:
            pool.close()
    factor = load_factor(load[0], cpus, workers)
    probe_slowdown = max(1.0, (load[0] + 1) / cpus)  # of the probes' worker: idle = measured / this

    def makespan(scale: float) -> float:
        # stored rows are a real run's seconds, under that run's load: kept as they are
        by_key = {c.label: (c.seconds, 1.0 if c.label in from_rows else scale) for c in costs}
        schedule = [(u.detector.key, by_key[u.detector.key][0].unit(len(u.cells)) * by_key[u.detector.key][1])
                    for u in units]
        return _makespan(schedule, {k: t.startup * f for k, (t, f) in by_key.items()}, workers)

    return SweepCost(sweep, workers, tuple(costs), makespan(factor), time.perf_counter() - t0, load, cpus,
                     factor, makespan(1.0 / probe_slowdown))
