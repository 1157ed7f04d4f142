"""The passive protocol: passive detectors watching episodes whose factors shift mid-way.

Its sweep is :class:`~galilai_detect.bench.passive_sweep.PassiveSweep` (``protocol =
"passive"`` in a sweep file), its rows :class:`~galilai_detect.bench.row.PassiveRow` in the
store's ``passive_results`` table, its cells ``(factor, shift, shift value, aggregate)``, its
work units :class:`~galilai_detect.bench.passive_work.PassiveUnit`
(:func:`~galilai_detect.bench.passive_work.run_passive_unit`), its detectors those of
:func:`~galilai_detect.registry.resolve_passive_detector_class` and its report lines
:mod:`~galilai_detect.bench.passive_report`.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any, ClassVar

from galilai_detect.bench.passive_sweep import PassiveSweep, check_passive_against_env
from galilai_detect.bench.protocol import ReportSection, SweepProtocol
from galilai_detect.bench.row import PassiveRow, RowStatus
from galilai_detect.bench.sweep_base import DetectorSpec

__all__ = ["PassiveProtocol"]


class PassiveProtocol(SweepProtocol):
    """The ``"passive"`` protocol (see the module docstring)."""

    name: ClassVar[str] = "passive"
    table: ClassVar[str] = "passive_results"
    table_checks: ClassVar[tuple[str, ...]] = (
        f"CHECK (status = '{RowStatus.ERROR.value}' OR threshold IS NOT NULL)",)
    claim_prefix: ClassVar[tuple[str, ...]] = ("passive",)

    @property
    def sweep_class(self) -> type[PassiveSweep]:
        return PassiveSweep

    @property
    def row_class(self) -> type[PassiveRow]:
        return PassiveRow

    def cells(self, sweep: PassiveSweep) -> tuple[tuple[str, str, float, str], ...]:
        return sweep.cells()

    def unit(self, sweep: PassiveSweep, detector: DetectorSpec, seed: int, cells: tuple[Any, ...], sweep_id: str,
             unit_id: int) -> Any:
        from galilai_detect.bench.passive_work import PassiveUnit

        return PassiveUnit(
            sweep_id=sweep_id, task_id=sweep.task_identity(), env_id=sweep.env_id, env_kwargs=dict(sweep.env_kwargs),
            policy=sweep.policy, episodes=sweep.episodes, alarm=sweep.alarm, aggregates=sweep.aggregates,
            detector=detector, seed=seed, cells=cells, unit_id=unit_id)

    def run_unit(self, unit: Any) -> Iterator[PassiveRow]:
        from galilai_detect.bench.passive_work import run_passive_unit

        return run_passive_unit(unit)

    def resolve_detector(self, name: str) -> type:
        from galilai_detect.registry import resolve_passive_detector_class

        return resolve_passive_detector_class(name)

    def build_detector(self, sweep: PassiveSweep, detector: DetectorSpec) -> Any:
        from galilai_detect.bench.seeds import detector_seed
        from galilai_detect.registry import make_passive_detector

        params = dict(detector.params)
        params.setdefault("seed", detector_seed(sweep.seeds[0]))  # as the worker of the first seed does
        return make_passive_detector(self.resolve_detector(detector.name), params)

    def check_against_env(self, sweep: PassiveSweep) -> None:
        check_passive_against_env(sweep)

    def describe(self, sweep: PassiveSweep) -> str:
        ep = sweep.episodes
        return (f"{sweep.env_id:24s} passive: {', '.join(f.factor for f in sweep.shifts)} shifted "
                f"(minor, severe) at steps {ep.shift_step[0]}-{ep.shift_step[1]}; {ep.train}/{ep.calibration}/"
                f"{ep.test} episodes of {ep.steps} steps, {len(sweep.seeds)} seeds; "
                f"{','.join(d.key for d in sweep.detectors)}")

    def with_probes(self, sweep: PassiveSweep, probes: int) -> Any:
        raise ValueError(f"--probes is for active sweeps; {sweep.name} is passive (its [episodes] calibration "
                         "sets the calibration episodes)")

    def check_plannable(self, sweep: PassiveSweep) -> None:
        raise ValueError(f"{sweep.name} is a passive sweep: plan estimates active sweeps only (a passive "
                         "sweep's cost is its episodes; run its -quick variant to see it)")

    def report_section(self, n_bootstrap: int, seed: int, plots: bool, style: Any = None) -> ReportSection:
        from galilai_detect.bench.passive_report import PassiveSection

        return PassiveSection(plots, style)
