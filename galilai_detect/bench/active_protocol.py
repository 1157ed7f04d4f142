"""The active protocol: the paper's heatmaps, a detector experimenting in every test env.

Its sweep is :class:`~galilai_detect.bench.active_sweep.Sweep`, its rows
:class:`~galilai_detect.bench.row.ResultRow` in the store's ``results`` table, its cells
``(unseen value, seen test value)``, its work units :class:`~galilai_detect.bench.work.WorkUnit`
(fit once, then detect per cell: :func:`~galilai_detect.bench.work.run_unit`), its detectors
those of :func:`~galilai_detect.registry.resolve_detector_class` and its report lines
:mod:`~galilai_detect.bench.active_report`. The worker's and the report's modules are imported
when first needed (they bring gymnasium, the detectors and matplotlib).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import Any, ClassVar

from galilai_detect.bench.active_sweep import Sweep, check_against_env
from galilai_detect.bench.protocol import ReportSection, SweepProtocol
from galilai_detect.bench.row import ResultRow, RowStatus
from galilai_detect.bench.sweep_base import DetectorSpec

__all__ = ["ActiveProtocol"]


class ActiveProtocol(SweepProtocol):
    """The ``"active"`` protocol (see the module docstring)."""

    name: ClassVar[str] = "active"
    table: ClassVar[str] = "results"
    table_checks: ClassVar[tuple[str, ...]] = (f"CHECK (status = '{RowStatus.ERROR.value}' OR is_ootd IS NOT NULL)",)

    @property
    def sweep_class(self) -> type[Sweep]:
        return Sweep

    @property
    def row_class(self) -> type[ResultRow]:
        return ResultRow

    def cells(self, sweep: Sweep) -> tuple[tuple[float, float], ...]:
        return sweep.cells

    def unit(self, sweep: Sweep, detector: DetectorSpec, seed: int, cells: tuple[Any, ...], sweep_id: str,
             unit_id: int) -> Any:
        from galilai_detect.bench.work import EXECUTION_DEFAULTS, WorkUnit

        return WorkUnit(
            sweep_id=sweep_id, task_id=sweep.task_identity(), env_id=sweep.env_id, env_kwargs=dict(sweep.env_kwargs),
            seen_factor=sweep.seen_factor, unseen_factor=sweep.unseen_factor, train_values=sweep.train_values,
            nominal=sweep.nominal, detector=detector, seed=seed, cells=cells, unit_id=unit_id,
            execution=dict(EXECUTION_DEFAULTS), probes=sweep.probes,
        )

    def run_unit(self, unit: Any) -> Iterator[ResultRow]:
        from galilai_detect.bench.work import run_unit

        return run_unit(unit)

    def resolve_detector(self, name: str) -> type:
        from galilai_detect.registry import resolve_detector_class

        return resolve_detector_class(name)

    def build_detector(self, sweep: Sweep, detector: DetectorSpec) -> Any:
        from galilai_detect.bench.work import EXECUTION_DEFAULTS
        from galilai_detect.registry import make_detector

        return make_detector(self.resolve_detector(detector.name), detector.params, execution=EXECUTION_DEFAULTS)

    def check_against_env(self, sweep: Sweep) -> None:
        check_against_env(sweep)

    def describe(self, sweep: Sweep) -> str:
        probes = f", {sweep.probes} probes" if sweep.probes else ""
        return (f"{sweep.env_id:24s} {sweep.unseen_factor} unseen, {sweep.seen_factor} seen; "
                f"{len(sweep.seen_test_values)} x {len(sweep.unseen_values)} cells, {len(sweep.seeds)} seeds{probes}; "
                f"{','.join(d.key for d in sweep.detectors)}")

    def with_probes(self, sweep: Sweep, probes: int) -> Sweep:
        return dataclasses.replace(sweep, probes=probes)

    def check_plannable(self, sweep: Sweep) -> None:
        return None

    def report_section(self, n_bootstrap: int, seed: int, plots: bool, style: Any = None) -> ReportSection:
        from galilai_detect.bench.active_report import ActiveSection

        return ActiveSection(n_bootstrap, seed, plots, style)
