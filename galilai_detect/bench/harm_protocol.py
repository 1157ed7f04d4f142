"""The harm protocol: how much each cell of a pane costs a policy, calibrated on in-distribution returns.

Its sweep is :class:`~galilai_detect.bench.harm_sweep.HarmSweep` (``protocol = "harm"`` in a
sweep file), its rows :class:`~galilai_detect.bench.row.HarmRow` in the store's ``harm_results``
table, its cells ``(unseen value, seen test value)`` as an active sweep's, its work units
:class:`~galilai_detect.bench.harm_work.HarmUnit`
(:func:`~galilai_detect.bench.harm_work.run_harm_unit`) and its report lines
:mod:`~galilai_detect.bench.harm_report`.

The protocol has no detector: the slot a detector fills in the other protocols (a unit's
``detector``, the rows' ``detector``, ``detector_config`` and ``detector_name``, ``bench run
--detectors``) holds the sweep's policy, a :class:`~galilai_detect.bench.sweep_base.DetectorSpec`
whose ``params`` are the policy's settings. So "resolving a detector" is resolving the policy's
factory (:func:`~galilai_detect.passive.policies.resolve_policy`): a sweep whose policy this
package lacks is refused when it runs, with the names it has.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from typing import Any, ClassVar

from galilai_detect.bench.active_sweep import check_against_env
from galilai_detect.bench.harm_sweep import HarmSweep
from galilai_detect.bench.protocol import ReportSection, SweepProtocol
from galilai_detect.bench.row import HarmRow, RowStatus
from galilai_detect.bench.sweep_base import DetectorSpec

__all__ = ["HarmProtocol"]


class HarmProtocol(SweepProtocol):
    """The ``"harm"`` protocol (see the module docstring)."""

    name: ClassVar[str] = "harm"
    table: ClassVar[str] = "harm_results"
    table_checks: ClassVar[tuple[str, ...]] = (
        f"CHECK (status = '{RowStatus.ERROR.value}' OR (mean_return IS NOT NULL AND harmful IS NOT NULL))",)
    claim_prefix: ClassVar[tuple[str, ...]] = ("harm",)
    detectors_word: ClassVar[str] = "policy"

    @property
    def sweep_class(self) -> type[HarmSweep]:
        return HarmSweep

    @property
    def row_class(self) -> type[HarmRow]:
        return HarmRow

    def cells(self, sweep: HarmSweep) -> tuple[tuple[float, float], ...]:
        return sweep.cells

    def unit(self, sweep: HarmSweep, detector: DetectorSpec, seed: int, cells: tuple[Any, ...], sweep_id: str,
             unit_id: int) -> Any:
        from galilai_detect.bench.harm_work import HarmUnit

        return HarmUnit(
            sweep_id=sweep_id, task_id=sweep.task_identity(), env_id=sweep.env_id, env_kwargs=dict(sweep.env_kwargs),
            seen_factor=sweep.seen_factor, unseen_factor=sweep.unseen_factor, train_values=sweep.train_values,
            nominal=sweep.nominal, episodes=sweep.episodes, probes=sweep.probes, alpha=sweep.alpha,
            max_steps=sweep.max_steps, detector=detector, seed=seed, cells=cells, unit_id=unit_id)

    def run_unit(self, unit: Any) -> Iterator[HarmRow]:
        from galilai_detect.bench.harm_work import run_harm_unit

        return run_harm_unit(unit)

    def resolve_detector(self, name: str) -> Any:
        """The policy factory ``name`` names (``ValueError``: none)."""
        from galilai_detect.passive.policies import resolve_policy

        return resolve_policy(name)

    def build_detector(self, sweep: HarmSweep, detector: DetectorSpec) -> Any:
        """The sweep's policy built once in an env of the sweep, as a worker builds it (its
        "detector" is its policy), so that a policy its factory refuses is reported before any cell."""
        import gymnasium as gym

        from galilai_detect.bench.harm_work import build_policy

        env = gym.make(sweep.env_id, **dict(sweep.env_kwargs))
        try:
            return build_policy(detector, env, 0)
        finally:
            env.close()

    def check_against_env(self, sweep: HarmSweep) -> None:
        check_against_env(sweep)  # type: ignore[arg-type]  (a harm sweep has a pane's fields)

    def describe(self, sweep: HarmSweep) -> str:
        steps = f" of <= {sweep.max_steps} steps" if sweep.max_steps else ""
        return (f"{sweep.env_id:24s} harm: {sweep.unseen_factor} unseen, {sweep.seen_factor} seen; "
                f"{len(sweep.seen_test_values)} x {len(sweep.unseen_values)} cells, {sweep.probes} probes, "
                f"{sweep.episodes} episodes{steps} each, {len(sweep.seeds)} seeds; policy {sweep.policy.key}")

    def with_probes(self, sweep: HarmSweep, probes: int) -> HarmSweep:
        """``sweep`` with ``probes`` in-distribution probe envs per seed (its ``[harm] probes``)."""
        return dataclasses.replace(sweep, probes=probes)

    def check_plannable(self, sweep: HarmSweep) -> None:
        raise ValueError(f"{sweep.name} is a harm sweep: plan estimates active sweeps only (a harm sweep's cost "
                         "is its episodes: (cells + probes) x episodes per seed; run its -quick variant to see it)")

    def report_section(self, n_bootstrap: int, seed: int, plots: bool, style: Any = None) -> ReportSection:
        from galilai_detect.bench.harm_report import HarmSection

        return HarmSection(plots, style)
