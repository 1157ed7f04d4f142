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

``<sweep>`` is the sweep's name. When several registered sweeps share a name (the same sweep run
with different ``--seeds`` or ``--probes``, or an edited file), the one run last is the current
one: it alone has the plain name and the plots; each other is named ``<name>-older-<identity[:8]>``
in the tables and CSVs, and the printed report says how it differs from the current one. Plots
that earlier reports wrote and this one did not write again (those of a registration now older,
or named by an earlier naming) are removed, so the directory holds one current set per pane.
When rows record a ``calibration_time``, the printed table has a column with each detector's
mean seconds per calibration.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from galilai_detect.bench.active_report import format_table, mean_calibration_time
from galilai_detect.bench.metrics import DEFAULT_BOOTSTRAP, DetectorMetrics
from galilai_detect.bench.passive_report import PassiveMetrics
from galilai_detect.bench.protocol import ReportSection
from galilai_detect.bench.protocols import DEFAULT_PROTOCOL, PROTOCOLS, protocol_of
from galilai_detect.bench.store import DB_NAME, ResultStore

__all__ = ["Report", "make_report", "older_stem", "format_table", "mean_calibration_time"]


@dataclass
class Report:
    """What :func:`make_report` computed and wrote.

    Attributes:
        sections: Each protocol's part, by protocol name, in :data:`~galilai_detect.bench.protocols.PROTOCOLS` order.
        files: The files written.
        n_bootstrap: Bootstrap resamples of the intervals.
        older: For each registration older than the latest of its name, its name in the tables
            (``<name>-older-<id>``) and how it differs from the latest.
        removed: Plots of earlier reports this one removed (stale: not written again).
    """

    sections: dict[str, ReportSection] = field(default_factory=dict)
    files: list[Path] = field(default_factory=list)
    n_bootstrap: int = DEFAULT_BOOTSTRAP
    older: dict[str, str] = field(default_factory=dict)
    removed: list[Path] = field(default_factory=list)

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
        """The printed tables of the sections with lines (the active sweeps', then the passive
        ones'), then a line per older registration."""
        out = "\n\n".join(s.table() for s in self.shown())
        if self.older:
            out += "\n\n" + "\n".join(f"[{stem}: {what}]" for stem, what in self.older.items())
        return out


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
        latest = {s.name: s for s in sweeps}  # the last registered of each name: the one run last
        for sweep in sweeps:
            current = latest[sweep.name]
            if sweep is current:
                stem = sweep.name
            else:
                stem = older_stem(sweep)
                report.older[stem] = _how_older(sweep, current)
            report.files += report.sections[protocol_of(sweep).name].add(store, sweep, stem, directory,
                                                                         current=sweep is current)
        for section in report.shown():
            report.files += section.write(store, directory)
    if plots:
        report.removed = _remove_stale_plots(directory, sweeps, report.files)
    return report


def older_stem(sweep: Any) -> str:
    """How a report names a registration older than the latest of its name."""
    return f"{sweep.name}-older-{sweep.identity()[:8]}"


def _how_older(sweep: Any, current: Any) -> str:
    """One phrase: what ``sweep`` is and where it differs from ``current``, the latest of its name."""
    mine, theirs = sweep.to_dict(), current.to_dict()
    differ = [k for k in sorted(set(mine) | set(theirs)) if k != "description" and mine.get(k) != theirs.get(k)]
    return (f"an older run of {sweep.name} in this directory, {len(sweep.seeds)} seeds, differing from the latest "
            f"({current.identity()[:8]}, {len(current.seeds)} seeds) in {', '.join(differ) or 'nothing but order'}; "
            "its lines are in the CSVs, the plots are the latest's")


def _remove_stale_plots(directory: Path, sweeps: list[Any], written: list[Path]) -> list[Path]:
    """Remove the plots a report of ``directory`` could have written for a registered sweep, under
    this naming or the earlier one (``<name>-<identity[:8]>``), that this report did not write:
    older registrations and former names. Other files are never touched."""
    keep = {Path(p).resolve() for p in written}
    suffixes = {x for name in PROTOCOLS for x in PROTOCOLS[name].report_section(1, 0, False).plot_suffixes}
    stems = {s.name for s in sweeps}
    stems |= {f"{s.name}-{s.identity()[:8]}" for s in sweeps} | {older_stem(s) for s in sweeps}
    removed = []
    for stem in sorted(stems):
        for suffix in sorted(suffixes):
            path = directory / f"{stem}{suffix}"
            if path.is_file() and path.resolve() not in keep:
                path.unlink()
                removed.append(path)
    return removed
