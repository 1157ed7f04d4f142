"""The report of a run directory: metrics table (printed and CSV), raw rows as CSV, PNGs.

For every sweep registered in ``DIR/results.db``, with the rows of the detectors that have any:

* ``DIR/metrics.csv``: one row per (sweep, detector), every metric with its bootstrap interval;
* ``DIR/results.csv``: every result row (without the bulky ``info`` and ``traceback`` columns);
* ``DIR/<sweep>-heatmaps.png``: the detectors' heatmaps side by side;
* ``DIR/<sweep>-detection-vs-shift.png``: detection rate against the unseen factor's shift.

Passive sweeps (``protocol = "passive"``) get their own lines
(:mod:`~galilai_detect.bench.passive_report`): a second printed table, one line per (sweep,
robot, factor, shift size, detector, aggregate), and ``DIR/passive_metrics.csv``; the
passive rows are in ``DIR/passive_results.csv``.

``<sweep>`` is the sweep's name, or name and short identity when several registered sweeps
share the name (for example the same sweep run with different ``--seeds``). When rows record a
``calibration_time``, the printed table has a column with each detector's mean seconds per
calibration.
"""

from __future__ import annotations

import csv
import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from galilai_detect.bench.metrics import DEFAULT_BOOTSTRAP, METRICS, DetectorMetrics, detector_metrics, write_metrics_csv
from galilai_detect.bench.passive_report import PassiveMetrics, format_passive_table, passive_metrics, write_passive_csv
from galilai_detect.bench.passive_sweep import PassiveSweep
from galilai_detect.bench.plots import plot_detection_vs_shift, plot_heatmaps
from galilai_detect.bench.runner import DB_NAME
from galilai_detect.bench.store import PASSIVE_COLUMNS, RESULT_COLUMNS, ResultStore

__all__ = ["Report", "make_report", "format_table", "mean_calibration_time"]

_LABELS = {"fpr": "FPR (ID col)", "detection_rate": "detection", "balanced_accuracy": "bal. acc.",
           "auroc": "AUROC", "average_precision": "AP", "fpr_at_95tpr": "FPR@95TPR"}


@dataclass
class Report:
    """What :func:`make_report` computed and wrote.

    Attributes:
        metrics: One entry per (sweep, detector).
        files: The files written.
        n_bootstrap: Bootstrap resamples of the intervals.
        calibration_times: Mean seconds per calibration by ``(sweep, detector)``, for those whose
            rows record one (:func:`mean_calibration_time`).
        passive: The lines of the passive sweeps (:func:`~galilai_detect.bench.passive_report.passive_metrics`).
    """

    metrics: list[DetectorMetrics] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)
    n_bootstrap: int = DEFAULT_BOOTSTRAP
    calibration_times: dict[tuple[str, str], float] = field(default_factory=dict)
    passive: list[PassiveMetrics] = field(default_factory=list)

    def table(self) -> str:
        """The printed tables: the active sweeps' (if any), then the passive sweeps' (if any)."""
        parts = []
        if self.metrics or not self.passive:
            parts.append(format_table(self.metrics, self.n_bootstrap, self.calibration_times))
        if self.passive:
            parts.append(format_passive_table(self.passive))
        return "\n\n".join(parts)


def mean_calibration_time(rows: Sequence[Mapping[str, Any]]) -> float | None:
    """Mean seconds per calibration of one detector's rows (``None`` when none records one).

    The rows of a work unit share their fit's calibration time: each calibration counts once.
    """
    times = sorted({(r["seed"], r["calibration_time"]) for r in rows if r.get("calibration_time") is not None})
    return math.fsum(t for _, t in times) / len(times) if times else None


def _cell(value: float, ci: tuple[float, float]) -> str:
    if math.isnan(value):
        return "n/a"
    lo, hi = ci
    return f"{value:.2f} [{lo:.2f}, {hi:.2f}]" if not math.isnan(lo) else f"{value:.2f}"


def format_table(metrics: list[DetectorMetrics], n_bootstrap: int = DEFAULT_BOOTSTRAP,
                 calibration_times: Mapping[tuple[str, str], float] | None = None) -> str:
    """A plain-text table, one line per (sweep, detector), intervals in brackets; a column of
    mean seconds per calibration when ``calibration_times`` has any."""
    header = ["sweep", "detector", "rows", "errors"] + [_LABELS[m] for m in METRICS]
    lines = [[m.sweep, m.detector, str(m.n_rows), str(m.n_errors)] + [_cell(m.values[k], m.ci[k]) for k in METRICS]
             for m in metrics]
    if calibration_times:
        header.append("calib. s")
        for line, m in zip(lines, metrics, strict=True):
            t = calibration_times.get((m.sweep, m.detector))
            line.append("-" if t is None else f"{t:.2f}")
    widths = [max(len(r[i]) for r in [header] + lines) for i in range(len(header))]
    fmt = lambda r: "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=False)).rstrip()  # noqa: E731
    out = [fmt(header), fmt(["-" * w for w in widths])] + [fmt(r) for r in lines]
    out.append(f"[95% percentile bootstrap intervals, {n_bootstrap} resamples of rows; FPR on the "
               "in-distribution column, detection rate off it; scores read one-sided, higher = more OOTD]")
    if calibration_times:
        out.append("[calib. s: mean seconds of one calibration on the sweep's probes, once per fit]")
    return "\n".join(out)


def make_report(directory: str | Path, n_bootstrap: int = DEFAULT_BOOTSTRAP, seed: int = 0,
                plots: bool = True) -> Report:
    """Compute metrics and write the CSVs and PNGs of a run directory."""
    directory = Path(directory)
    db = directory / DB_NAME
    if not db.exists():
        raise ValueError(f"no {DB_NAME} in {directory}: run `galilai bench run SWEEP --out {directory}` first")
    report = Report(n_bootstrap=n_bootstrap)
    with ResultStore(db) as store:
        sweeps = store.sweeps()
        names = Counter(s.name for s in sweeps)
        for sweep in sweeps:
            stem = sweep.name if names[sweep.name] == 1 else f"{sweep.name}-{sweep.identity()[:8]}"
            rows = store.rows(sweep)
            if isinstance(sweep, PassiveSweep):
                report.passive += passive_metrics(rows, sweep=stem, env_id=sweep.env_id,
                                                  target_false_alarm_rate=sweep.alarm.false_alarm_rate)
                continue
            by_detector = {d.key: [r for r in rows if r["detector"] == d.key] for d in sweep.detectors}
            by_detector = {k: v for k, v in by_detector.items() if v}
            if not by_detector:
                continue
            found = []
            for label, det_rows in by_detector.items():
                found.append(detector_metrics(
                    det_rows, sweep.unseen_values, sweep.seen_test_values, sweep=stem, sweep_id=sweep.identity(),
                    detector=label, n_seeds=len(sweep.seeds), n_bootstrap=n_bootstrap, seed=seed))
                calibration = mean_calibration_time(det_rows)
                if calibration is not None:
                    report.calibration_times[(stem, label)] = calibration
            report.metrics += found
            if plots:
                counts = {m.detector: (m.flagged, m.total) for m in found}
                title = f"{sweep.name}: {sweep.env_id}, {len(sweep.seeds)} seeds"
                report.files.append(plot_heatmaps(
                    counts, sweep.unseen_values, sweep.seen_test_values, sweep.nominal, len(sweep.seeds),
                    directory / f"{stem}-heatmaps.png", unseen_factor=sweep.unseen_factor,
                    seen_factor=sweep.seen_factor, title=title))
                report.files.append(plot_detection_vs_shift(
                    counts, sweep.unseen_values, sweep.nominal, directory / f"{stem}-detection-vs-shift.png",
                    unseen_factor=sweep.unseen_factor, title=title))
        if report.metrics or not report.passive:
            report.files.append(write_metrics_csv(report.metrics, directory / "metrics.csv"))
            report.files.append(_write_rows(store, directory / "results.csv"))
        if report.passive:
            report.files.append(write_passive_csv(report.passive, directory / "passive_metrics.csv"))
            report.files.append(_write_rows(store, directory / "passive_results.csv", "passive"))
    return report


def _write_rows(store: ResultStore, path: Path, kind: str = "active") -> Path:
    names = PASSIVE_COLUMNS if kind == "passive" else RESULT_COLUMNS
    columns = ["id"] + [c for c in names if c not in ("info", "traceback")]
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for row in store.rows(kind=kind):
            row = dict(row)
            for col in ("params", "versions"):
                row[col] = _compact(row[col])
            writer.writerow(row)
    return path


def _compact(value: object) -> str:
    import json
    return json.dumps(value, sort_keys=True, separators=(",", ":"))
