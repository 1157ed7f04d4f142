"""The report of a run directory: metrics tables (printed and CSV), raw rows as CSV, PNGs.

For every sweep registered in ``DIR/results.db``, its protocol's report section
(:meth:`SweepProtocol.report_section <galilai_detect.bench.protocol.SweepProtocol.report_section>`)
takes in its rows. Active sweeps (:mod:`~galilai_detect.bench.active_report`), with the rows of
the detectors that have any:

* ``DIR/metrics.csv``: one row per (sweep, detector), every metric with its bootstrap interval;
* ``DIR/results.csv``: every result row (without the bulky ``info`` and ``traceback`` columns);
* ``DIR/<sweep>-heatmaps.png``: the detectors' heatmaps side by side;
* ``DIR/<sweep>-detection-vs-shift.png``: detection rate against the unseen factor's shift.

Passive sweeps (``protocol = "passive"``) get their own lines
(:mod:`~galilai_detect.bench.passive_report`): a second printed table, one line per (sweep,
robot, factor, shift size, detector, aggregate), and ``DIR/passive_metrics.csv``; the
passive rows are in ``DIR/passive_results.csv``. A store without rows reports an empty active
table.

``<sweep>`` is the sweep's name, or name and short identity when several registered sweeps
share the name (for example the same sweep run with different ``--seeds``). When rows record a
``calibration_time``, the printed table has a column with each detector's mean seconds per
calibration.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from galilai_detect.bench.active_report import format_table, mean_calibration_time
from galilai_detect.bench.metrics import DEFAULT_BOOTSTRAP, DetectorMetrics
from galilai_detect.bench.passive_report import PassiveMetrics
from galilai_detect.bench.protocol import ReportSection
from galilai_detect.bench.protocols import DEFAULT_PROTOCOL, PROTOCOLS, protocol_of
from galilai_detect.bench.store import DB_NAME, ResultStore

__all__ = ["Report", "make_report", "format_table", "mean_calibration_time"]


@dataclass
class Report:
    """What :func:`make_report` computed and wrote.

    Attributes:
        sections: Each protocol's part, by protocol name, in :data:`~galilai_detect.bench.protocols.PROTOCOLS` order.
        files: The files written.
        n_bootstrap: Bootstrap resamples of the intervals.
    """

    sections: dict[str, ReportSection] = field(default_factory=dict)
    files: list[Path] = field(default_factory=list)
    n_bootstrap: int = DEFAULT_BOOTSTRAP

    @property
    def metrics(self) -> list[DetectorMetrics]:
        """The active sweeps' lines: one per (sweep, detector)."""
        return self._section("active").metrics

    @property
    def calibration_times(self) -> dict[tuple[str, str], float]:
        """Mean seconds per calibration by ``(sweep, detector)``, for those whose rows record one
        (:func:`~galilai_detect.bench.active_report.mean_calibration_time`)."""
        return self._section("active").calibration_times

    @property
    def passive(self) -> list[PassiveMetrics]:
        """The passive sweeps' lines (:func:`~galilai_detect.bench.passive_report.passive_metrics`)."""
        return self._section("passive").lines

    def _section(self, name: str) -> Any:
        return self.sections.get(name) or PROTOCOLS[name].report_section(self.n_bootstrap, 0, False)

    def shown(self) -> list[ReportSection]:
        """The sections with lines, in order; the default protocol's alone when none has any."""
        found = [s for s in self.sections.values() if not s.empty]
        return found or [self._section(DEFAULT_PROTOCOL)]

    def table(self) -> str:
        """The printed tables of the sections with lines (the active sweeps', then the passive ones')."""
        return "\n\n".join(s.table() for s in self.shown())


def make_report(directory: str | Path, n_bootstrap: int = DEFAULT_BOOTSTRAP, seed: int = 0,
                plots: bool = True) -> Report:
    """Compute metrics and write the CSVs and PNGs of a run directory."""
    directory = Path(directory)
    db = directory / DB_NAME
    if not db.exists():
        raise ValueError(f"no {DB_NAME} in {directory}: run `galilai bench run SWEEP --out {directory}` first")
    report = Report({name: p.report_section(n_bootstrap, seed, plots) for name, p in PROTOCOLS.items()},
                    n_bootstrap=n_bootstrap)
    with ResultStore(db) as store:
        sweeps = store.sweeps()
        names = Counter(s.name for s in sweeps)
        for sweep in sweeps:
            stem = sweep.name if names[sweep.name] == 1 else f"{sweep.name}-{sweep.identity()[:8]}"
            report.files += report.sections[protocol_of(sweep).name].add(store, sweep, stem, directory)
        for section in report.shown():
            report.files += section.write(store, directory)
    return report
