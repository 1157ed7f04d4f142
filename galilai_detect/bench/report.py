"""The report of a run directory: metrics tables (printed and CSV), raw rows as CSV, figures.

For every sweep registered in ``DIR/results.db``, its protocol's report section
(:meth:`SweepProtocol.report_section <galilai_detect.bench.protocol.SweepProtocol.report_section>`)
takes in its rows. Active sweeps (:mod:`~galilai_detect.bench.active_report`), with the rows of
the detectors that have any:

* ``DIR/metrics.csv``: one row per (sweep, detector), every metric with its bootstrap interval;
* ``DIR/results.csv``: every result row (without the bulky ``info`` and ``traceback`` columns);
* ``DIR/<sweep>-heatmaps.png``: the detectors' heatmaps, each titled with its FPR and detection rate;
* ``DIR/<sweep>-detection-vs-shift.png``: detection rate against the unseen factor's signed shift.

Passive sweeps (``protocol = "passive"``) get their own lines
(:mod:`~galilai_detect.bench.passive_report`): a second printed table, one line per (sweep,
robot, factor, shift size, detector, aggregate), ``DIR/passive_metrics.csv`` and
``DIR/<sweep>-passive.png``, their alarm rates and detection delays; the passive rows are in
``DIR/passive_results.csv``. A store without rows reports an empty active table.

Figures (:mod:`~galilai_detect.bench.plots`) follow a :class:`~galilai_detect.bench.plots.FigureStyle`:
their width (a paper's column, its page, or inches; text at least 7 pt at that size), their
file types (PNG, PDF, SVG, one file of each per figure) and the PNGs' dpi. ``detectors`` and
``sweeps`` select what is reported: the tables, the metrics and raw-row CSVs and the figures
hold only the sweeps of those names and the rows of those detectors (a harm sweep's detector
is its policy).

``<sweep>`` is the sweep's name, or name and short identity when several registered sweeps
share the name (for example the same sweep run with different ``--seeds``). When rows record a
``calibration_time``, the printed table has a column with each detector's mean seconds per
calibration.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from galilai_detect.bench.active_report import format_table, mean_calibration_time
from galilai_detect.bench.metrics import DEFAULT_BOOTSTRAP, DetectorMetrics
from galilai_detect.bench.passive_report import PassiveMetrics
from galilai_detect.bench.plots import FigureStyle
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


class _Selection:
    """A :class:`~galilai_detect.bench.store.ResultStore` seen through a report's filters: the
    rows of the chosen sweeps and detectors only (what the sections and the raw-row CSVs read)."""

    def __init__(self, store: ResultStore, sweeps: Sequence[Any], detectors: set[str]) -> None:
        self._store, self._sweeps, self._detectors = store, list(sweeps), detectors

    def _wanted(self, row: dict[str, Any]) -> bool:
        return not self._detectors or bool(self._detectors & {row["detector"], row.get("detector_name")})

    def rows(self, sweep: Any = None, status: Any = None, protocol: str = DEFAULT_PROTOCOL) -> list[dict[str, Any]]:
        if sweep is not None:
            return [r for r in self._store.rows(sweep, status) if self._wanted(r)]
        found: dict[int, dict[str, Any]] = {}  # sweeps of one task share rows: each once
        for s in self._sweeps:
            if protocol_of(s).name == protocol:
                found.update((r["id"], r) for r in self._store.rows(s, status) if self._wanted(r))
        return [found[k] for k in sorted(found)]

    def __getattr__(self, name: str) -> Any:
        return getattr(self._store, name)


def _select(sweeps: Sequence[Any], stems: Sequence[str], names: Sequence[str] | None,
            detectors: Sequence[str] | None) -> list[int]:
    """Indices of the sweeps ``names`` choose (by name or stem), after checking that every name and
    detector is there (``ValueError`` otherwise, before anything is written)."""
    chosen = list(range(len(sweeps)))
    if names:
        missing = [n for n in names if not any(n in (s.name, stem) for s, stem in zip(sweeps, stems, strict=True))]
        if missing:
            raise ValueError(f"no sweep {', '.join(map(repr, missing))} in this store "
                             f"(it has: {', '.join(dict.fromkeys(stems)) or 'none'})")
        chosen = [i for i in chosen if sweeps[i].name in names or stems[i] in names]
    if detectors:
        known = {x for i in chosen for d in sweeps[i].detectors for x in (d.key, d.name)}
        missing = [d for d in detectors if d not in known]
        if missing:
            raise ValueError(f"no detector {', '.join(map(repr, missing))} in the reported sweeps "
                             f"(they have: {', '.join(sorted(known)) or 'none'})")
        chosen = [i for i in chosen if {x for d in sweeps[i].detectors for x in (d.key, d.name)} & set(detectors)]
    return chosen


def make_report(directory: str | Path, n_bootstrap: int = DEFAULT_BOOTSTRAP, seed: int = 0,
                plots: bool = True, style: FigureStyle | None = None, detectors: Sequence[str] | None = None,
                sweeps: Sequence[str] | None = None) -> Report:
    """Compute metrics and write the CSVs and figures of a run directory.

    Args:
        directory: The run directory (holds ``results.db``).
        n_bootstrap: Bootstrap resamples of the intervals.
        seed: The bootstrap generator's seed.
        plots: Draw the figures.
        style: Their width, file types and dpi (default :class:`~galilai_detect.bench.plots.FigureStyle()`:
            page width, PNG at 300 dpi).
        detectors: Only these detectors (labels or names; a harm sweep's policy).
        sweeps: Only the sweeps of these names (or stems, ``name-<identity>``).

    Raises:
        ValueError: No store in ``directory``, or a sweep or detector asked for is not in it
            (nothing is written then).
    """
    directory = Path(directory)
    db = directory / DB_NAME
    if not db.exists():
        raise ValueError(f"no {DB_NAME} in {directory}: run `galilai bench run SWEEP --out {directory}` first")
    style = style or FigureStyle()
    report = Report({name: p.report_section(n_bootstrap, seed, plots, style=style) for name, p in PROTOCOLS.items()},
                    n_bootstrap=n_bootstrap)
    with ResultStore(db) as store:
        registered = store.sweeps()
        names = Counter(s.name for s in registered)
        stems = [s.name if names[s.name] == 1 else f"{s.name}-{s.identity()[:8]}" for s in registered]
        chosen = _select(registered, stems, sweeps, detectors)
        view = _Selection(store, [registered[i] for i in chosen], set(detectors or ())) \
            if sweeps or detectors else store
        for i in chosen:
            sweep = registered[i]
            report.files += report.sections[protocol_of(sweep).name].add(view, sweep, stems[i], directory)
        for section in report.shown():
            report.files += section.write(view, directory)
    return report
