"""What a worker does: fit a detector once, then detect on a group of cells.

A :class:`WorkUnit` is (detector, seed, some cells of the sweep). :func:`run_unit` fits the
detector on the training envs with the unit's seed (:func:`fit_unit`) and yields one
:class:`~galilai_detect.bench.row.ResultRow` per cell (:func:`detect_cell`). Results do not
depend on how cells are grouped into units, nor on which executor or process runs them (given
the same package versions). Every seed descends from the run seed by ``SeedSequence`` spawning
(:mod:`galilai_detect.seeding`; the harness's seeds are :mod:`galilai_detect.bench.seeds`):

* the fit depends only on the run seed: the global ``random``/``numpy``/``torch`` generators are
  seeded with :func:`~galilai_detect.bench.seeds.globals_seed` before the detector is built and fitted, training env ``i`` is
  reset with :func:`~galilai_detect.bench.seeds.train_env_seed`, and ``fit(train_envs, seed=seed)`` gets the run seed;
* when the sweep has calibration probes (``[calibration] probes = N``) and the detector has
  ``calibrate`` (:class:`~galilai_detect.detection.CalibratedDetector`) and its verdict reads the
  calibration (:func:`~galilai_detect.detection.uses_calibration`), the fitted detector is
  calibrated on :func:`probe_envs` before any cell: ``N`` in-distribution envs whose seen values
  (:func:`probe_values`) and reset seeds (:func:`~galilai_detect.bench.seeds.probe_env_seed`) depend only on the run seed and
  the sweep, so every detector of a seed gets the same probes, whatever the grouping;
* each cell is detected on a deep copy of the fitted detector (so a detector must support
  :func:`copy.deepcopy`; GalilAI's copy takes milliseconds), so nothing one detection changes
  can reach another, and with its own *cell seed*, a function of the run seed and the cell's two
  values alone (:func:`~galilai_detect.bench.seeds.cell_seed`): the test env is reset with it, the global generators are
  seeded with it, and ``detect(test_env, seed=cell_seed)`` gets it;
* a detector whose ``batches_detections`` is true (the PNN stacking its test models, on an
  accelerator) detects :data:`BATCHED_CELLS` cells at a time with ``detect_many(test_envs,
  seeds)``, on one deep copy, each env reset with its cell seed: the same detections as one
  ``detect`` per cell (the detector's promise; the PNN's are the same to float roundoff), each
  row's seconds its share of the batch's. A batch that raises is detected again cell by cell, so
  a failure stays one cell's.

Execution settings that do not change results (:data:`EXECUTION_DEFAULTS`: one thread per
worker and one torch thread, since the workers are the parallelism, and no progress bars) go to the detectors whose
constructors take them, unless the sweep sets them (:func:`galilai_detect.registry.make_detector`).
They are not part of the detector's identity.
"""

from __future__ import annotations

import copy
import time
import traceback
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

import galilai_envs  # noqa: F401  (registers the GalilAI ids in worker processes)
from galilai_detect.bench.active_sweep import is_nominal
from galilai_detect.bench.protocol import UnitCells
from galilai_detect.bench.provenance import package_versions, worker_id
from galilai_detect.bench.row import ResultRow, RowStatus, utc_now
from galilai_detect.bench.seeds import (
    cell_seed,
    globals_seed,
    probe_env_seed,
    probe_seed,
    seed_globals,
    train_env_seed,
)
from galilai_detect.bench.sweep_base import DetectorSpec
from galilai_detect.detection import CalibratedDetector, uses_calibration
from galilai_detect.jsonable import to_jsonable
from galilai_detect.registry import detector_params, make_detector, resolve_detector_class
from galilai_envs import TaskDistribution

__all__ = ["WorkUnit", "FittedUnit", "run_unit", "fit_unit", "detect_cell", "detect_cells", "BATCHED_CELLS", "cell_seed", "train_env_seed",
           "globals_seed", "seed_globals", "probe_values", "probe_env_seed", "probe_envs", "package_versions",
           "EXECUTION_DEFAULTS"]

#: Cells a detector that ``batches_detections`` detects in one ``detect_many`` call.
BATCHED_CELLS = 32

#: Constructor arguments filled in when a sweep does not set them (results do not depend on them).
EXECUTION_DEFAULTS: dict[str, Any] = {"n_threads": 1, "torch_threads": 1, "progress": False}

Cell = tuple[float, float]


# -- probes ----------------------------------------------------------------------------------------
def probe_values(train_values: Sequence[float], n: int, seed: int) -> tuple[float, ...]:
    """The seen factor's values of the ``n`` calibration probe envs of run seed ``seed``.

    Drawn uniformly in ``[min(train_values), max(train_values)]`` by a generator seeded with
    :func:`~galilai_detect.bench.seeds.probe_seed`; a draw within a thousandth of that range of a
    training value is drawn again, so a probe lies between the sweep's training values, as a real
    test env does. (:meth:`galilai_envs.TaskDistribution.probe_points` keeps off an evenly spaced
    grid instead, which a sweep's training values need not be: stored rows were calibrated on
    these draws.)

    Raises:
        ValueError: ``n`` is negative, or the training values leave no room off the grid.
    """
    if n < 0:
        raise ValueError(f"the number of probes must be non-negative, got {n}")
    train = np.asarray(train_values, dtype=np.float64)
    lo, hi = float(train.min()), float(train.max())
    margin = 1e-3 * (hi - lo)
    rng = np.random.default_rng(probe_seed(seed))
    values: list[float] = []
    # A bound against a grid that leaves no room; with fewer than 250 training values a draw is
    # kept with probability above one half.
    for _ in range(1000 * n):
        v = float(rng.uniform(lo, hi))
        if np.abs(train - v).min() > margin:
            values.append(v)
            if len(values) == n:
                break
    if len(values) < n:
        raise ValueError(f"no room for probe values between the {train.size} training values in [{lo}, {hi}]")
    return tuple(values)


# -- work units ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class WorkUnit(UnitCells):
    """One detector, one seed, a group of cells: the unit of scheduling.

    Attributes:
        sweep_id: The sweep's identity.
        task_id: The sweep's task identity.
        env_id: Gymnasium id of the env.
        env_kwargs: Extra ``gym.make`` arguments of every env.
        seen_factor: The factor varied in training.
        unseen_factor: The factor varied at test time only.
        train_values: The seen factor's training values.
        nominal: The unseen factor's training value.
        detector: The detector.
        seed: The run seed.
        cells: ``(unseen value, seen test value)`` pairs, in the order they are computed.
        unit_id: The unit's number within the run.
        execution: Execution settings for the detector's constructor.
        probes: Calibration probe envs per seed (the sweep's; 0: none).
    """

    sweep_id: str
    task_id: str
    env_id: str
    env_kwargs: Mapping[str, Any]
    seen_factor: str
    unseen_factor: str
    train_values: tuple[float, ...]
    nominal: float
    detector: DetectorSpec
    seed: int
    cells: tuple[Cell, ...]
    unit_id: int = 0
    execution: Mapping[str, Any] = field(default_factory=lambda: dict(EXECUTION_DEFAULTS))
    probes: int = 0

    #: The unit's protocol (:mod:`~galilai_detect.bench.active_protocol`).
    protocol: ClassVar[str] = "active"

    def cell_row(self, cell: Cell, **outcome: Any) -> ResultRow:
        """The row of ``cell``: the unit's and the cell's identity, and ``outcome`` (the other fields)."""
        unseen, seen = cell
        spec = self.detector
        return ResultRow(
            task_id=self.task_id, sweep_id=self.sweep_id, detector=spec.key, detector_config=spec.config_id(),
            detector_name=spec.name, seed=self.seed, unseen_value=unseen, seen_value=seen,
            in_distribution=is_nominal(unseen, self.nominal), cell_seed=cell_seed(self.seed, unseen, seen), **outcome,
        )



def probe_envs(unit: WorkUnit) -> list[gym.Env]:
    """The unit's calibration probe envs, reset: the seen factor at :func:`probe_values`, the
    unseen one at its nominal value, the sweep's ``env_kwargs`` (as a test env of the
    in-distribution column). The caller closes them."""
    envs: list[gym.Env] = []
    try:
        for j, value in enumerate(probe_values(unit.train_values, unit.probes, unit.seed)):
            env = gym.make(unit.env_id, do={unit.seen_factor: value, unit.unseen_factor: unit.nominal},
                           **unit.env_kwargs)
            envs.append(env)
            env.reset(seed=probe_env_seed(unit.seed, j))
    except BaseException:
        _close(envs)
        raise
    return envs


def _close(envs: list[Any]) -> None:
    for env in envs:
        env.close()
    envs.clear()


# -- fitting ---------------------------------------------------------------------------------------
@dataclass
class FittedUnit:
    """A unit's fit: the fitted detector, or why there is none, and what its rows record.

    Attributes:
        unit: The unit.
        detector: The fitted detector (``None`` when the fit failed).
        params: The detector's parameters, plain data (its ``get_params()``, else the sweep's params).
        fit_time: Seconds the construction, training envs and fit took.
        started_at: When the fit started (UTC, ISO 8601).
        versions: :func:`package_versions` of this process.
        worker: ``host:pid`` of this process.
        train_envs: The training envs (closed by :meth:`close`).
        error: One line saying why the fit (or the calibration) failed, or ``None``.
        traceback: The failure's traceback, or ``None``.
        calibration_time: Seconds the probe envs and ``calibrate`` took (``None``: not calibrated).
    """

    unit: WorkUnit
    detector: Any
    params: Any
    fit_time: float
    started_at: str
    versions: dict[str, str]
    worker: str
    train_envs: list[Any] = field(default_factory=list)
    error: str | None = None
    traceback: str | None = None
    calibration_time: float | None = None

    def close(self) -> None:
        """Close the training envs."""
        _close(self.train_envs)


def _calibrate(unit: WorkUnit, detector: CalibratedDetector) -> tuple[Any, float, str | None, str | None]:
    """``(calibrated detector or None, seconds, error, traceback)`` of calibrating on the unit's probes."""
    t0 = time.perf_counter()
    probes: list[gym.Env] = []
    try:
        probes = probe_envs(unit)
        result = detector.calibrate(probes)
        return (detector if result is None else result), time.perf_counter() - t0, None, None
    except Exception as e:
        return None, time.perf_counter() - t0, f"calibrate failed: {type(e).__name__}: {e}", traceback.format_exc()
    finally:
        _close(probes)  # calibrate keeps what it needs of them (GalilAI: simulator copies)


def unit_distribution(unit: WorkUnit) -> TaskDistribution:
    """The training distribution of a unit's sweep: the seen factor over its training values' range
    (where the shared probes are drawn too), the other factors as the sweep's envs have them."""
    return TaskDistribution(unit.env_id, {unit.seen_factor: (min(unit.train_values), max(unit.train_values))},
                            dict(unit.env_kwargs))


def fit_unit(unit: WorkUnit) -> FittedUnit:
    """Build the unit's detector, fit it on the training envs and, if the sweep has probes and the
    detector ``calibrate`` whose verdict reads it (:func:`~galilai_detect.detection.uses_calibration`:
    not GalilAI's paper verdict), calibrate it; a failure of either is recorded, not raised."""
    spec = unit.detector
    started, t0 = utc_now(), time.perf_counter()
    detector: Any = None
    params: Any = dict(spec.params)
    train_envs: list[Any] = []
    error = tb = None
    try:
        cls = resolve_detector_class(spec.name)  # imported before the globals are seeded
        seed_globals(globals_seed(unit.seed))
        detector = make_detector(cls, spec.params, execution=unit.execution)
        params = to_jsonable(detector_params(detector, spec.params), default=repr)
        if spec.fit == "distribution":  # the detector's own training envs and probes, as fit(dist) for a user
            result = detector.fit(unit_distribution(unit), seed=unit.seed)
        else:
            for i, value in enumerate(unit.train_values):
                env = gym.make(unit.env_id, do={unit.seen_factor: value}, **unit.env_kwargs)
                env.reset(seed=train_env_seed(unit.seed, i))
                train_envs.append(env)
            result = detector.fit(train_envs, seed=unit.seed)
        detector = detector if result is None else result  # fit returns self; tolerate None
    except Exception as e:
        detector = None
        error, tb = f"fit failed: {type(e).__name__}: {e}", traceback.format_exc()
    fit_time = time.perf_counter() - t0
    calibration_time = None
    if detector is not None and unit.probes and uses_calibration(detector) and spec.fit == "envs":
        detector, calibration_time, error, tb = _calibrate(unit, detector)
    return FittedUnit(unit, detector, params, fit_time, started, package_versions(), worker_id(), train_envs, error,
                      tb, calibration_time)


# -- detecting -------------------------------------------------------------------------------------
def _detect(fitted: FittedUnit, cell: Cell) -> dict[str, Any]:
    """The outcome fields of detecting on ``cell`` with a copy of the fitted detector."""
    unit = fitted.unit
    unseen, seen = cell
    seed = cell_seed(unit.seed, unseen, seen)
    test_env = None
    try:
        test_env = gym.make(unit.env_id, do={unit.seen_factor: seen, unit.unseen_factor: unseen}, **unit.env_kwargs)
        test_env.reset(seed=seed)
        seed_globals(seed)
        cell_detector = copy.deepcopy(fitted.detector)
        t = time.perf_counter()
        detection = cell_detector.detect(test_env, seed=seed)
        detect_time = time.perf_counter() - t
        return dict(status=RowStatus.OK, is_ootd=bool(detection.is_ootd), score=float(detection.score),
                    info=to_jsonable(detection.info, default=repr), detect_time=detect_time)
    except Exception as e:
        return dict(status=RowStatus.ERROR, error=f"{type(e).__name__}: {e}", traceback=traceback.format_exc())
    finally:
        if test_env is not None:
            test_env.close()


def detect_cell(fitted: FittedUnit, cell: Cell) -> ResultRow:
    """The row of ``cell``: a detection, or an ``error`` row (the detection raised, or the fit did)."""
    t = time.perf_counter()
    if fitted.error is not None:
        started = fitted.started_at
        outcome: dict[str, Any] = dict(status=RowStatus.ERROR, error=fitted.error, traceback=fitted.traceback)
    else:
        started = utc_now()
        outcome = _detect(fitted, cell)
    return fitted.unit.cell_row(cell, **outcome, fit_time=fitted.fit_time, calibration_time=fitted.calibration_time,
                                params=fitted.params, versions=fitted.versions, worker=fitted.worker,
                                wall_time=time.perf_counter() - t, started_at=started, finished_at=utc_now())


def _batches(fitted: FittedUnit) -> bool:
    detector = fitted.detector
    return fitted.error is None and callable(getattr(detector, "detect_many", None)) and \
        getattr(detector, "batches_detections", False) is True


def detect_cells(fitted: FittedUnit, cells: Sequence[Cell]) -> list[ResultRow]:
    """The rows of ``cells`` detected together by ``detect_many`` (see the module docstring); cell
    by cell (:func:`detect_cell`) when the batch raises."""
    unit = fitted.unit
    t, started = time.perf_counter(), utc_now()
    envs: list[gym.Env] = []
    try:
        seeds = [cell_seed(unit.seed, unseen, seen) for unseen, seen in cells]
        for (unseen, seen), seed in zip(cells, seeds, strict=True):
            env = gym.make(unit.env_id, do={unit.seen_factor: seen, unit.unseen_factor: unseen}, **unit.env_kwargs)
            envs.append(env)
            env.reset(seed=seed)
        seed_globals(seeds[0])
        detector = copy.deepcopy(fitted.detector)
        t_detect = time.perf_counter()
        detections = detector.detect_many(envs, seeds)
        detect_time = (time.perf_counter() - t_detect) / len(cells)
        if len(detections) != len(cells):
            raise RuntimeError(f"detect_many returned {len(detections)} detections for {len(cells)} envs")
    except Exception:
        return [detect_cell(fitted, cell) for cell in cells]
    finally:
        _close(envs)
    wall = (time.perf_counter() - t) / len(cells)
    return [unit.cell_row(cell, status=RowStatus.OK, is_ootd=bool(d.is_ootd), score=float(d.score),
                          info=to_jsonable(d.info, default=repr), detect_time=detect_time, fit_time=fitted.fit_time,
                          calibration_time=fitted.calibration_time, params=fitted.params, versions=fitted.versions,
                          worker=fitted.worker, wall_time=wall, started_at=started, finished_at=utc_now())
            for cell, d in zip(cells, detections, strict=True)]


def run_unit(unit: WorkUnit) -> Iterator[ResultRow]:
    """Fit once, then yield one row per cell, in the unit's order.

    Exceptions are caught per cell: a cell that raises, or a fit that raises (then every cell of
    the unit), gives an ``error`` row with the traceback. A detector that ``batches_detections``
    detects :data:`BATCHED_CELLS` cells at a time (:func:`detect_cells`).
    """
    fitted = fit_unit(unit)
    try:
        if _batches(fitted):
            for start in range(0, len(unit.cells), BATCHED_CELLS):
                yield from detect_cells(fitted, unit.cells[start:start + BATCHED_CELLS])
        else:
            for cell in unit.cells:
                yield detect_cell(fitted, cell)
    finally:
        fitted.close()
