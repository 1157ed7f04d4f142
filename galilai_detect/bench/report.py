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

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from galilai_detect.bench.active_report import format_table, mean_calibration_time
from galilai_detect.bench.metrics import DEFAULT_BOOTSTRAP, DetectorMetrics
from galilai_detect.bench.passive_report import PassiveMetrics
from galilai_detect.bench.plots import FORMATS as FIGURE_FORMATS
from galilai_detect.bench.plots import FigureStyle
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
        latest = {s.name: s for s in registered}  # the last registered of each name: the one run last
        stems = [s.name if s is latest[s.name] else older_stem(s) for s in registered]
        chosen = _select(registered, stems, sweeps, detectors)
        view = _Selection(store, [registered[i] for i in chosen], set(detectors or ())) \
            if sweeps or detectors else store
        for i in chosen:
            sweep, current = registered[i], latest[registered[i].name]
            if sweep is not current:
                report.older[stems[i]] = _how_older(sweep, current)
            report.files += report.sections[protocol_of(sweep).name].add(view, sweep, stems[i], directory,
                                                                         current=sweep is current)
        for section in report.shown():
            report.files += section.write(view, directory)
    if plots and not (sweeps or detectors):  # a filtered report leaves the other sweeps' plots alone
        report.removed = _remove_stale_plots(directory, registered, report.files)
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
            for extension in FIGURE_FORMATS:  # whichever formats earlier reports wrote
                path = directory / f"{stem}{suffix}.{extension}"
                if path.is_file() and path.resolve() not in keep:
                    path.unlink()
                    removed.append(path)
    return removed
