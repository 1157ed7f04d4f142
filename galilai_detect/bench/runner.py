"""The driver: plan the work units a sweep still needs, run them, commit every row.

Planning: for each (detector, seed), the cells without a finished row (see the store's resume
semantics) in canonical order, as one work unit, or split into several when there are fewer
(detector, seed) pairs than workers (or when ``cells_per_unit`` says so). A split costs one
extra fit (and calibration, if the sweep has probes) per piece and never changes a result (see
:mod:`galilai_detect.bench.work`).

Running: a unit goes to an executor when one of its workers is free, after its cells are
claimed in the store (:mod:`galilai_detect.bench.lease`): only the cells no other driver holds or
has finished are run, so several drivers on one store split the work. Each cell's row is
committed as soon as it arrives, releasing its claim. A cell that raises is an ``error`` row
with its traceback. When the process running a unit dies (or the unit fails outside any cell),
the cell it was computing becomes an ``error`` row saying so, and the unit's remaining cells are
resubmitted as a new unit. When a unit is lost with the machine running it (a Ray node that
died), no cell is at fault: all its remaining cells, the one in flight included, are resubmitted,
up to :data:`LOST_RETRIES` times per cell (a cell lost more often may be what kills its nodes,
and becomes an ``error`` row). When nothing is left to claim but other drivers still hold cells, the
driver waits for them (taking over the cells whose lease expires) unless told not to.
"""

from __future__ import annotations

import collections
import contextlib
import math
import os
import tempfile
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
from tqdm.auto import tqdm

from galilai_detect.bench.executors import CellResult, Executor, UnitFailed, UnitLost, make_executor
from galilai_detect.bench.lease import DEFAULT_LEASE_SECONDS, JOURNAL_MODES, Heartbeat, LeaseOwner, check_lease_seconds
from galilai_detect.bench.protocol import WorkUnitLike
from galilai_detect.bench.protocols import protocol_of
from galilai_detect.bench.provenance import package_versions
from galilai_detect.bench.row import Row, RowStatus, utc_now
from galilai_detect.bench.store import DB_NAME, ResultStore, RowKey
from galilai_detect.bench.sweep import AnySweep, DetectorSpec, canonical_json
from galilai_detect.jsonable import to_jsonable
from galilai_detect.registry import DetectorImportError, detector_params

__all__ = ["RunSummary", "plan_units", "run_sweep", "DB_NAME", "LOST_RETRIES", "check_detector_params",
           "check_workers", "check_out_dir"]

#: How many times a cell lost with the machine running it is run again; lost once more, it is
#: recorded as an ``error`` row.
LOST_RETRIES = 2


@dataclass
class RunSummary:
    """What a run did. ``ok`` and ``errors`` count the rows this driver computed and stored;
    with other drivers on the store, ``ok + errors + by_others + in_progress_elsewhere == planned``."""

    sweep: AnySweep
    sweep_id: str
    database: Path
    planned: int = 0
    """Rows the sweep lacked when the run started."""
    already_done: int = 0
    ok: int = 0
    errors: int = 0
    units: int = 0
    """Work units this driver ran."""
    seconds: float = 0.0
    skipped_detectors: dict[str, str] = field(default_factory=dict)
    by_others: int = 0
    """Planned rows that other drivers on the store computed during the run."""
    in_progress_elsewhere: int = 0
    """Planned rows still held by other drivers when this one left (``wait_for_others=False``)."""
    discarded: int = 0
    """Cells computed here whose row another driver had stored first (after a lease this driver
    failed to renew in time was taken over); counted in none of the above."""
    units_lost: int = 0
    """Work units lost with the machine running them (a Ray node that died): their remaining
    cells ran again elsewhere (except a cell lost more than :data:`LOST_RETRIES` times, then an
    ``error`` row)."""

    def __str__(self) -> str:
        shared = "".join(f"; {n} {what}" for n, what in (
            (self.by_others, "left to other drivers"), (self.in_progress_elsewhere, "still running in other drivers"),
            (self.discarded, "computed here but stored first by another driver"),
            (self.units_lost, "units lost with their node and run again")) if n)
        text = (f"{self.sweep.name}: {self.ok} ok, {self.errors} errors of {self.planned} rows to compute "
                f"({self.already_done} already in {self.database}{shared}), {self.units} work units, "
                f"{self.seconds:.1f} s")
        for label, why in self.skipped_detectors.items():
            text += f"\n  skipped detector {label!r}: {why}"
        return text


def _one_line(e: BaseException) -> str:
    return " ".join(f"{type(e).__name__}: {e}".split())


def check_detector_params(sweep: AnySweep, spec: DetectorSpec) -> None:
    """Build ``spec``'s detector once, not fitted, as the sweep's workers will
    (:meth:`SweepProtocol.build_detector <galilai_detect.bench.protocol.SweepProtocol.build_detector>`):
    ``ValueError`` naming its label when the constructor refuses its params (``ValueError`` or
    ``TypeError``). Any other failure is left to the cells, which record it."""
    try:
        protocol_of(sweep).build_detector(sweep, spec)
    except (ValueError, TypeError) as e:
        named = f" ({spec.name})" if spec.key != spec.name else ""
        raise ValueError(f"detector {spec.key!r}{named} refuses its params {canonical_json(spec.params)}: "
                         f"{_one_line(e)}") from None
    except Exception:  # not a parameter problem: every cell will record it
        pass


#: Parameters that say how a row was computed, not what: runs may differ in them.
_EXECUTION_PARAMS = frozenset({"n_threads", "torch_threads", "progress", "device", "seed"})


def check_resumable(sweep: AnySweep, store: ResultStore, specs: Sequence[DetectorSpec]) -> None:
    """``ValueError`` when a detector's finished rows in ``store`` were computed with other resolved
    parameters than its entry builds here: a library default changed since (a row's id hashes
    only the parameters the sweep names). Resuming would mix rows of two detectors in one pane."""
    protocol = protocol_of(sweep)
    for spec in specs:
        stored = store.stored_params(sweep, spec)
        if not isinstance(stored, dict) or not stored or stored == to_jsonable(spec.params, default=repr):
            continue  # no rows yet, or rows that record nothing resolved (only what the entry names) to compare
        try:
            detector = protocol.build_detector(sweep, spec)
        except Exception:  # check_detector_params has spoken; the cells record the rest
            continue
        now = to_jsonable(detector_params(detector, spec.params), default=repr)
        if not isinstance(now, dict):
            continue
        changed = sorted(k for k in set(stored) | set(now)
                         if k not in _EXECUTION_PARAMS and stored.get(k, "(absent)") != now.get(k, "(absent)"))
        if changed:
            diff = "; ".join(f"{k}: {canonical_json(stored.get(k, '(absent)'))} -> {canonical_json(now.get(k, '(absent)'))}"
                             for k in changed)
            raise ValueError(f"sweep {sweep.name!r}: detector {spec.key!r}: the rows in {store.path} were computed with "
                             f"other parameters than its entry gives now ({diff}): a default changed since. Run into "
                             "a new --out directory (naming the old values in the entry's params makes another "
                             "configuration, computed afresh, not these rows)")


def _available(sweep: AnySweep, chosen: Sequence[str] | None,
               skip_unavailable: bool = False) -> tuple[list[DetectorSpec], dict[str, str]]:
    """The detectors to run and those skipped (label -> why). A detector whose module does not
    import here is a ``ValueError`` naming every such detector, unless ``skip_unavailable`` (and
    ``chosen`` does not name it): then it is skipped. An unknown name, or params its constructor
    refuses, is a ``ValueError`` (checked for every detector, before any cell runs)."""
    specs = list(sweep.select(chosen).detectors) if chosen else list(sweep.detectors)
    protocol = protocol_of(sweep)
    usable, unavailable = [], {}
    for spec in specs:
        try:
            protocol.resolve_detector(spec.name)
        except DetectorImportError as e:
            if chosen:
                raise ValueError(f"detector {spec.key!r} is not available: {e}") from None
            unavailable[spec.key] = str(e)
            continue
        except ValueError as e:
            raise ValueError(f"sweep {sweep.name!r}: detector {spec.key!r}: {e}") from None
        check_detector_params(sweep, spec)
        usable.append(spec)
    if unavailable and not skip_unavailable:
        listed = "; ".join(f"{label!r}: {why}" for label, why in unavailable.items())
        raise ValueError(f"sweep {sweep.name!r}: {len(unavailable)} of its detectors cannot be imported here ({listed}). "
                         "Install what they need, choose the others with --detector, or pass --skip-unavailable "
                         "(skip_unavailable=True) to run the others without them")
    return usable, unavailable


def check_workers(workers: int | None) -> int | None:
    """``workers`` if None or a positive int; ``ValueError`` naming it otherwise."""
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1):
        raise ValueError(f"workers must be a positive number of worker processes (or Ray tasks), got {workers!r}")
    return workers


def check_out_dir(out: Path) -> None:
    """``ValueError`` unless ``out`` is a directory this process can write in, or one it can make
    (it is not made here): checked before any work."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"output directory {out} is a file, not a directory")
    existing = out
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(f"output directory {out} lies under {existing}, which is a file, not a directory")
    try:
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as e:
        reason = e.strerror or str(e)
        if existing == out:
            raise ValueError(f"output directory {out} is not writable ({reason})") from None
        raise ValueError(f"cannot make output directory {out}: {existing} is not writable ({reason})") from None
    db = out / DB_NAME
    if db.is_file() and not os.access(db, os.R_OK | os.W_OK):
        raise ValueError(f"results store {db} is not writable")


def plan_units(sweep: AnySweep, store: ResultStore, detectors: Sequence[DetectorSpec] | None = None,
               keep_errors: bool = False, workers: int = 1, cells_per_unit: int | None = None,
               sweep_id: str | None = None) -> list[Any]:
    """The work units still to run, ids from 0 (the units of the sweep's protocol:
    :class:`~galilai_detect.bench.work.WorkUnit` of an active sweep,
    :class:`~galilai_detect.bench.passive_work.PassiveUnit` of a passive one)."""
    protocol = protocol_of(sweep)
    done = store.done_keys(sweep, include_errors=keep_errors)
    specs = list(detectors) if detectors is not None else list(sweep.detectors)
    all_cells = protocol.cells(sweep)
    sweep_id = sweep_id or sweep.identity()
    pairs = []
    for seed in sweep.seeds:
        for spec in specs:
            cells = tuple(c for c in all_cells if (spec.key, seed, *c) not in done)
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
            units.append(protocol.unit(sweep, spec, seed, cells[start:start + size], sweep_id, len(units)))
    return units


def _lost_cell_row(unit: WorkUnitLike, cell: Any, reason: str, elapsed: float, started: str) -> Row:
    """The row of a cell whose worker died while computing it (or whose unit failed outside a cell)."""
    return unit.cell_row(cell, status=RowStatus.ERROR, wall_time=elapsed, params=dict(unit.detector.params),
                         versions=package_versions(), error=reason.strip().splitlines()[-1], traceback=reason,
                         started_at=started, finished_at=utc_now())


def run_sweep(sweep: AnySweep, out: str | Path, *, detectors: Sequence[str] | None = None,
              executor: str | Executor = "local", workers: int | None = None, address: str | None = None,
              keep_errors: bool = False, cells_per_unit: int | None = None, progress: bool = True,
              lease_seconds: float = DEFAULT_LEASE_SECONDS, wait_for_others: bool = True,
              journal_mode: str | None = None, skip_unavailable: bool = False) -> RunSummary:
    """Run what ``sweep`` still lacks in ``out``/results.db and return a summary.

    Several drivers may run on one output directory at once (on one machine, or on several that
    share it with ``journal_mode="delete"``): they claim the cells they run, and each cell is
    computed by one of them.

    Args:
        sweep: The sweep: an active :class:`Sweep` or a
            :class:`~galilai_detect.bench.passive_sweep.PassiveSweep` (rows in the store's
            ``passive_results`` table).
        out: Output directory (created); the database is ``out/results.db``.
        detectors: Labels or names of the detectors to run (default: all the sweep's detectors).
        executor: ``"local"``, ``"ray"``, ``"inline"`` or an :class:`Executor`.
        workers: Processes of the local pool / Ray tasks in flight.
        address: Ray cluster address (``executor="ray"``).
        keep_errors: Do not retry cells whose row is an error.
        cells_per_unit: Cells per work unit (default: a whole seed, split only to use idle workers).
        progress: Show a progress bar.
        lease_seconds: How long the cells this driver claims stay claimed without a heartbeat
            (renewed every sixth of it): how soon another driver takes over if this one is killed
            or freezes on another machine (on this one, a dead driver's cells are taken over at once).
        wait_for_others: When nothing is left to claim but other drivers hold cells, wait for
            them and take over those whose lease expires (default); else return, counting them in
            :attr:`RunSummary.in_progress_elsewhere`.
        journal_mode: The SQLite journal mode of a new store (:data:`~galilai_detect.bench.store.JOURNAL_MODES`):
            ``"wal"`` (default), or ``"delete"`` for a directory that several machines share; an
            existing store keeps its own (None: whichever it has; another: ``ValueError``).
        skip_unavailable: Run the sweep's other detectors when some cannot be imported here (an
            optional dependency not installed), with a warning and their labels in
            :attr:`RunSummary.skipped_detectors`; by default that is a ``ValueError``.

    Raises:
        ValueError: Before any cell runs: a bad setting (``workers`` or ``cells_per_unit``
            below 1, say); an output directory that is a file, lies under a file or is not
            writable; a file at ``out``/results.db that is not a sound results store (empty,
            corrupt, another database: it is left as it is, see :class:`ResultStore`); a factor
            or value the env refuses; a detector name no detector has, or params its
            constructor refuses (:func:`check_detector_params`); a detector that cannot be
            imported here, unless ``skip_unavailable``.
    """
    t0 = time.perf_counter()
    lease_seconds = check_lease_seconds(lease_seconds)
    if journal_mode is not None and journal_mode not in JOURNAL_MODES:
        raise ValueError(f"unknown journal mode {journal_mode!r}; use one of {JOURNAL_MODES}")
    check_workers(workers)
    if cells_per_unit is not None and cells_per_unit < 1:
        raise ValueError(f"cells_per_unit must be at least 1, got {cells_per_unit}")
    out = Path(out)
    check_out_dir(out)
    protocol = protocol_of(sweep)
    try:
        protocol.check_against_env(sweep)
    except (ImportError, gym.error.Error) as e:
        if executor != "ray":  # on Ray the env may exist only on the cluster's nodes: the workers will say
            raise ValueError(f"cannot load env {sweep.env_id!r}: {type(e).__name__}: {e}") from None
    specs, skipped = _available(sweep, detectors, skip_unavailable)
    for label, why in skipped.items():
        warnings.warn(f"skipping detector {label!r}: {why}", stacklevel=2)
    if not specs:
        raise ValueError(f"none of the sweep's detectors can be imported: {skipped}")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"cannot make output directory {out}: {e.strerror or e}") from None
    with contextlib.ExitStack() as owned:  # the executors made here, closed (cancelled on error) on leaving
        pool = executor if isinstance(executor, Executor) else None
        if executor == "ray" and workers is None:
            # the cluster's CPUs, not this driver's, decide how finely the work is split
            pool = owned.enter_context(make_executor("ray", None, address))
        if pool is not None:
            n_workers = pool.workers
        else:
            n_workers = 1 if executor == "inline" else max(1, workers or os.cpu_count() or 1)
        store = owned.enter_context(ResultStore(out / DB_NAME, journal_mode))
        check_resumable(sweep, store, specs)
        sweep_id = store.register_sweep(sweep)
        summary = RunSummary(sweep, sweep_id, store.path, skipped_detectors=skipped)
        # the error rows this run retries, as they are now: one retried or written since (by
        # another driver) is done for this run, so drivers never retry each other's errors in turn
        retry = {} if keep_errors else store.error_attempts(sweep)
        units = plan_units(sweep, store, specs, keep_errors, n_workers, cells_per_unit, sweep_id)
        summary.planned = sum(len(u.cells) for u in units)
        summary.already_done = len(protocol.cells(sweep)) * len(sweep.seeds) * len(specs) - summary.planned
        if units:
            if pool is None:
                # no more local workers than units (each would only pay its start-up)
                n = min(n_workers, len(units)) if executor == "local" else workers
                pool = owned.enter_context(make_executor(executor, n, address))
            owner = LeaseOwner.this_process()
            path, mode = store.path, store.journal_mode
            heartbeat = Heartbeat(lambda: ResultStore(path, mode), owner, lease_seconds)
            heartbeat.start()
            try:
                _Driver(pool, store, summary, owner, lease_seconds, retry, wait_for_others).run(units, progress)
            finally:
                heartbeat.stop()
                store.release(owner)  # what is left (an interrupted run): back to the other drivers at once
    summary.seconds = time.perf_counter() - t0
    return summary


class _Driver:
    """Claims units as workers free up, commits every row as it arrives, resubmits what a dead
    worker left, and waits for the cells other drivers hold."""

    def __init__(self, pool: Executor, store: ResultStore, summary: RunSummary, owner: LeaseOwner, lease: float,
                 retry: dict[RowKey, int], wait_for_others: bool) -> None:
        self.pool, self.store, self.summary, self.owner, self.lease = pool, store, summary, owner, lease
        self.retry, self.wait_for_others = retry, wait_for_others
        # how often cells held elsewhere are asked for again: a lease that expires is taken over
        # within this, and a driver waiting on others notices their end within this
        self.recheck = min(5.0, lease / 4)
        self.pending: collections.deque[WorkUnitLike] = collections.deque()  # not yet asked for
        self.elsewhere: list[WorkUnitLike] = []  # held by other drivers when last asked
        self.remaining: dict[int, list[Any]] = {}  # in flight here: cells still to come
        self.by_id: dict[int, WorkUnitLike] = {}
        self.last: dict[int, tuple[float, str]] = {}
        self.losses: collections.Counter[RowKey] = collections.Counter()  # cell -> times lost with a node
        self.next_id = 0
        self.bar: Any = None

    def run(self, units: list[WorkUnitLike], progress: bool) -> None:
        self.pending.extend(units)
        self.bar = tqdm(total=self.summary.planned, desc=self.summary.sweep.name, unit="cell",
                        disable=not progress, dynamic_ncols=True, smoothing=0.05)
        asked = time.monotonic()
        with self.bar:
            while True:
                self._claim()
                if not self.remaining:
                    if not self.elsewhere:
                        return
                    if not self.wait_for_others:
                        self.summary.in_progress_elsewhere = sum(len(u.cells) for u in self.elsewhere)
                        return
                    time.sleep(max(0.0, asked + self.recheck - time.monotonic()))
                if self.elsewhere and not self.pending and time.monotonic() - asked >= self.recheck:
                    self.pending.extend(self.elsewhere)
                    self.elsewhere.clear()
                    asked = time.monotonic()
                    continue
                if self.remaining:
                    for event in self.pool.poll(timeout=min(1.0, self.recheck)):
                        self._handle(event)

    def _claim(self) -> None:
        """Claim and submit pending units while the executor has free workers."""
        while self.pending and len(self.remaining) < self.pool.workers:
            unit = self.pending.popleft()
            cell_of = dict(zip(unit.keys(unit.cells), unit.cells, strict=True))
            claims = self.store.claim(self.owner, list(cell_of), self.lease, self.retry, protocol=unit.protocol)
            if claims.done:
                self.summary.by_others += len(claims.done)
                self.bar.update(len(claims.done))
            if claims.elsewhere:
                self.elsewhere.append(unit.with_cells(tuple(cell_of[k] for k in claims.elsewhere), unit.unit_id))
            if claims.granted:
                self._submit(unit.with_cells(tuple(cell_of[k] for k in claims.granted), self.next_id))

    def _submit(self, unit: WorkUnitLike) -> None:
        uid = unit.unit_id
        self.next_id = uid + 1
        self.by_id[uid], self.remaining[uid] = unit, list(unit.cells)
        self.last[uid] = (time.perf_counter(), utc_now())
        self.summary.units += 1
        self.pool.submit(unit)

    def _write(self, row: Row) -> None:
        if self.store.write(row, owner=self.owner):
            self.summary.ok += row.status is RowStatus.OK
            self.summary.errors += row.status is RowStatus.ERROR
        else:  # another driver stored this cell first (it took over a lease that ran out here)
            self.summary.discarded += 1
        self.bar.update(1)
        self.bar.set_postfix(errors=self.summary.errors, refresh=False)

    def _handle(self, event: Any) -> None:
        uid = event.unit_id
        if isinstance(event, CellResult):
            row = event.row
            cell = row.cell
            if uid in self.remaining and cell in self.remaining[uid]:
                self.remaining[uid].remove(cell)
                self._write(row)
            self.last[uid] = (time.perf_counter(), utc_now())
            return
        cells = self.remaining.pop(uid, [])
        if not cells:
            return
        unit = self.by_id[uid]
        if isinstance(event, UnitLost):
            # the machine went, not the cell: run them all again (still claimed by this driver)
            self.summary.units_lost += 1
            key = unit.keys(cells[:1])[0]
            self.losses[key] += 1
            if self.losses[key] <= LOST_RETRIES:
                self._submit(unit.with_cells(tuple(cells), self.next_id))
                return
        # the unit ended without its remaining cells: the first was in flight when its process
        # died (or the unit failed outside a cell); the others (still claimed) go to a new unit
        if isinstance(event, UnitLost):
            reason = f"{event.reason}\n(lost with its node {LOST_RETRIES + 1} times: it may be what kills them)"
        elif isinstance(event, UnitFailed):
            reason = event.reason
        else:
            reason = "the worker ended the unit before computing this cell"
        since, started = self.last[uid]
        self._write(_lost_cell_row(unit, cells[0], reason, time.perf_counter() - since, started))
        if len(cells) > 1:
            self._submit(unit.with_cells(tuple(cells[1:]), self.next_id))
