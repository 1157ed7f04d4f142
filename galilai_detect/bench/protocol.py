"""The seam between the harness and its protocols: what a sweep protocol gives the driver.

A *protocol* says what a sweep of its kind holds, what its cells are, how a worker computes them
and how they are reported. The harness knows protocols only through :class:`SweepProtocol`: the
driver (:mod:`~galilai_detect.bench.runner`), the store, the executors, the report, the planner
and the command line ask the sweep's protocol (:func:`~galilai_detect.bench.protocols.protocol_of`)
rather than testing which one it is. The two implementations:

* ``"active"`` (:mod:`~galilai_detect.bench.active_protocol`): the paper's heatmap protocol, a
  detector experimenting in each test env (:class:`~galilai_detect.bench.active_sweep.Sweep`);
* ``"passive"`` (:mod:`~galilai_detect.bench.passive_protocol`): passive detectors watching
  episodes shifted mid-way (:class:`~galilai_detect.bench.passive_sweep.PassiveSweep`).

A new protocol is a subclass of :class:`SweepProtocol` added to
:data:`~galilai_detect.bench.protocols.PROTOCOLS`, with a sweep class (deriving from
:class:`~galilai_detect.bench.sweep_base.SweepBase`), a row class (deriving from
:class:`~galilai_detect.bench.row.Row`) and a work unit (:class:`WorkUnitLike`).

Every row key is ``(task_id, detector, detector_config, seed, *cell)``: a protocol's cells are
tuples of its row class's :attr:`~galilai_detect.bench.row.Row.cell_fields`.
"""

from __future__ import annotations

import abc
import dataclasses
import json
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

if TYPE_CHECKING:
    from galilai_detect.bench.row import Row
    from galilai_detect.bench.sweep_base import DetectorSpec, SweepBase

__all__ = ["SweepProtocol", "WorkUnitLike", "UnitCells", "ReportSection"]


class WorkUnitLike(Protocol):
    """What the driver and the executors need of a work unit: one detector, one seed, some cells
    (a frozen dataclass of the protocol's :mod:`work <galilai_detect.bench.work>` module)."""

    protocol: ClassVar[str]
    detector: DetectorSpec
    seed: int
    cells: tuple[Any, ...]
    unit_id: int

    def with_cells(self, cells: Sequence[Any], unit_id: int) -> Any:
        """A copy for other cells, under another id."""

    def keys(self, cells: Sequence[Any]) -> list[tuple[Any, ...]]:
        """The row keys of ``cells``."""

    def cell_row(self, cell: Any, **outcome: Any) -> Row:
        """The row of ``cell`` with the other fields from ``outcome``."""


class UnitCells:
    """The cell handling every protocol's work unit shares (mixed into their frozen dataclasses):
    a unit's copies for other cells, and the row keys ``(task_id, detector, detector_config,
    seed, *cell)`` of its cells."""

    def with_cells(self, cells: Sequence[Any], unit_id: int) -> Any:
        """A copy for other cells, under another id."""
        return dataclasses.replace(self, cells=tuple(cells), unit_id=unit_id)  # type: ignore[type-var]

    def keys(self, cells: Sequence[Any]) -> list[tuple[Any, ...]]:
        """The store keys of ``cells``."""
        spec = self.detector  # type: ignore[attr-defined]
        return [(self.task_id, spec.key, spec.config_id(), self.seed, *c) for c in cells]  # type: ignore[attr-defined]


class ReportSection(abc.ABC):
    """One protocol's part of a run directory's report (:func:`~galilai_detect.bench.report.make_report`):
    the sweeps' lines, their printed table, their CSVs and plots."""

    #: How the section's plots of a sweep are named: ``<stem><suffix>`` in the run directory (the
    #: report removes those of earlier reports that it did not write again).
    plot_suffixes: tuple[str, ...] = ()

    @abc.abstractmethod
    def add(self, store: Any, sweep: Any, stem: str, directory: Path, current: bool = True) -> list[Path]:
        """Take in the rows of one registered ``sweep`` of this protocol from ``store`` (a
        :class:`~galilai_detect.bench.store.ResultStore`; ``stem``: how files and tables name
        the sweep; ``current``: whether it is the latest run of its name, the only one plotted);
        return the files written for it (plots)."""

    @property
    @abc.abstractmethod
    def empty(self) -> bool:
        """Whether no sweep added lines."""

    @abc.abstractmethod
    def table(self) -> str:
        """The printed table of the lines."""

    @abc.abstractmethod
    def write(self, store: Any, directory: Path) -> list[Path]:
        """Write the section's CSVs (metrics and raw rows) into ``directory``; return them."""


class SweepProtocol(abc.ABC):
    """One sweep protocol: its sweep and row classes, its table, its cells and units, how a unit is
    run, how its detectors are resolved, checked and reported. Implementations are stateless
    singletons (:data:`~galilai_detect.bench.protocols.PROTOCOLS`)."""

    #: The name a sweep file's ``protocol`` key gives (``"active"``, ``"passive"``).
    name: ClassVar[str]
    #: The name of the store's table of its rows (fixed by stored files).
    table: ClassVar[str]
    #: SQL ``CHECK`` constraints of the table beyond those every row table has.
    table_checks: ClassVar[tuple[str, ...]] = ()
    #: Entries put before a row key in the claims table (so the keys of two protocols never meet).
    claim_prefix: ClassVar[tuple[str, ...]] = ()
    #: What ``galilai bench list -v`` calls the sweep's detectors.
    detectors_word: ClassVar[str] = "detectors"

    # -- classes -------------------------------------------------------------------------------
    @property
    @abc.abstractmethod
    def sweep_class(self) -> type[SweepBase]:
        """The class of the protocol's sweeps (it reads their files: ``sweep_class.from_dict``)."""

    @property
    @abc.abstractmethod
    def row_class(self) -> type[Row]:
        """The class of the protocol's rows (its fields are the table's columns)."""

    @property
    def key_fields(self) -> tuple[str, ...]:
        """The fields that identify a row: ``(task_id, detector, detector_config, seed, *cell)``."""
        return self.row_class.key_fields

    # -- cells and units -----------------------------------------------------------------------
    @abc.abstractmethod
    def cells(self, sweep: Any) -> tuple[tuple[Any, ...], ...]:
        """Every cell of ``sweep``, in canonical order."""

    @abc.abstractmethod
    def unit(self, sweep: Any, detector: DetectorSpec, seed: int, cells: tuple[Any, ...], sweep_id: str,
             unit_id: int) -> WorkUnitLike:
        """The work unit that fits ``detector`` with ``seed`` and computes ``cells`` of ``sweep``."""

    @abc.abstractmethod
    def run_unit(self, unit: Any) -> Iterator[Row]:
        """Fit once and yield one row per cell of ``unit``, in its order (run in a worker)."""

    def cell_key(self, key: Sequence[Any]) -> str:
        """How the store's claims table names the cell of row key ``key``: JSON of the
        :attr:`claim_prefix` and the key, the seed an int and the cell's numbers floats."""
        task, detector, config, seed, *cell = key
        values = [float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v for v in cell]
        return json.dumps([*self.claim_prefix, task, detector, config, int(seed), *values])

    # -- detectors and envs --------------------------------------------------------------------
    @abc.abstractmethod
    def resolve_detector(self, name: str) -> type:
        """The detector class a sweep's detector ``name`` names (``ValueError``: none;
        :class:`~galilai_detect.registry.DetectorImportError`, a ``ValueError``, when the name's
        module does not import here)."""

    def build_detector(self, sweep: Any, detector: DetectorSpec) -> Any:
        """``detector`` built from its params as a worker of ``sweep`` builds it, not fitted: the
        driver builds each detector once before any cell runs, so that parameters its constructor
        refuses (``ValueError``, ``TypeError``) are reported at once rather than in every row."""
        return self.resolve_detector(detector.name)(**detector.params)

    @abc.abstractmethod
    def check_against_env(self, sweep: Any) -> None:
        """Raise ``ValueError`` naming every factor or value of ``sweep`` its env rejects (an env
        that cannot be made raises its own error)."""

    # -- command line --------------------------------------------------------------------------
    @abc.abstractmethod
    def describe(self, sweep: Any) -> str:
        """One line of ``galilai bench list`` about ``sweep`` (after its name)."""

    def with_probes(self, sweep: Any, probes: int) -> Any:
        """``sweep`` with ``probes`` calibration probe envs per seed (``bench run --probes``)."""
        raise ValueError(f"--probes is for active sweeps; {sweep.name} is a {self.name} sweep")

    def check_plannable(self, sweep: Any) -> None:
        """``ValueError`` unless ``galilai bench plan`` can estimate ``sweep``'s cost."""
        raise ValueError(f"{sweep.name} is a {self.name} sweep: plan estimates active sweeps only")

    # -- report --------------------------------------------------------------------------------
    @abc.abstractmethod
    def report_section(self, n_bootstrap: int, seed: int, plots: bool, style: Any = None) -> ReportSection:
        """A new, empty section of a report (``style``: its figures'
        :class:`~galilai_detect.bench.plots.FigureStyle`, ``None`` for the default)."""
