"""The report of active sweeps: one line per (sweep, detector), heatmaps and detection curves.

Each line holds the detector's metrics over the sweep's cells and seeds with their bootstrap
intervals (:mod:`~galilai_detect.bench.metrics`); ``DIR/metrics.csv`` holds the same lines,
``DIR/results.csv`` the rows, and ``DIR/<sweep>-heatmaps.<format>`` and
``DIR/<sweep>-detection-vs-shift.<format>`` the figures (:mod:`~galilai_detect.bench.plots`),
titled with the robot and the pane's factors (:func:`sweep_title`) and marking the seen
factor's training range. When rows record a ``calibration_time``, the printed table has a
column with each detector's mean seconds per calibration.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from galilai_detect.bench.metrics import DEFAULT_BOOTSTRAP, METRICS, DetectorMetrics, detector_metrics, write_metrics_csv
from galilai_detect.bench.plots import FigureStyle, detection_vs_shift_figure, heatmap_figure, save_figure
from galilai_detect.bench.protocol import ReportSection
from galilai_detect.bench.tables import format_columns, write_rows_csv

__all__ = ["ActiveSection", "format_table", "mean_calibration_time", "sweep_title"]

_LABELS = {"fpr": "FPR (ID col)", "detection_rate": "detection", "balanced_accuracy": "bal. acc.",
           "auroc": "AUROC", "average_precision": "AP", "fpr_at_95tpr": "FPR@95TPR"}


def mean_calibration_time(rows: Sequence[Mapping[str, Any]]) -> float | None:
    """Mean seconds per calibration of one detector's rows (``None`` when none records one).

    The rows of a work unit share their fit's calibration time: each calibration counts once.
    """
    times = sorted({(r["seed"], r["calibration_time"]) for r in rows if r.get("calibration_time") is not None})
    return math.fsum(t for _, t in times) / len(times) if times else None


def sweep_title(sweep: Any, n_seeds: int | None = None) -> str:
    """A figure's title for an active or harm ``sweep``: its robot, unseen and seen factors and
    seeds (``n_seeds``, default the sweep's); never a run's name or hash."""
    n = len(sweep.seeds) if n_seeds is None else n_seeds
    robot = sweep.env_id.split("/")[-1]
    return f"{robot}: unseen {sweep.unseen_factor} \u00d7 seen {sweep.seen_factor}, {n} seed{'s' if n != 1 else ''}"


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
    out = format_columns(header, lines)
    out.append(f"[95% intervals: FPR and detection exact (Clopper-Pearson, k of n rows), bal. acc. the two joined, "
               f"the score metrics percentile bootstrap, {n_bootstrap} resamples of rows; FPR on the "
               "in-distribution column, detection rate off it; scores read one-sided, higher = more OOTD]")
    if calibration_times:
        out.append("[calib. s: mean seconds of one calibration on the sweep's probes, once per fit]")
    return "\n".join(out)


class ActiveSection(ReportSection):
    """The active sweeps' part of a report: :attr:`metrics`, one per (sweep, detector), and
    :attr:`calibration_times`."""

    def __init__(self, n_bootstrap: int = DEFAULT_BOOTSTRAP, seed: int = 0, plots: bool = True,
                 style: FigureStyle | None = None) -> None:
        self.n_bootstrap, self.seed, self.plots = n_bootstrap, seed, plots
        self.style = style or FigureStyle()
        self.metrics: list[DetectorMetrics] = []
        self.calibration_times: dict[tuple[str, str], float] = {}

    @property
    def empty(self) -> bool:
        return not self.metrics

    plot_suffixes = ("-heatmaps", "-detection-vs-shift")

    def add(self, store: Any, sweep: Any, stem: str, directory: Path, current: bool = True) -> list[Path]:
        rows = store.rows(sweep)
        by_detector = {d.key: [r for r in rows if r["detector"] == d.key] for d in sweep.detectors}
        by_detector = {k: v for k, v in by_detector.items() if v}
        if not by_detector:
            return []
        found = []
        for label, det_rows in by_detector.items():
            found.append(detector_metrics(
                det_rows, sweep.unseen_values, sweep.seen_test_values, sweep=stem, sweep_id=sweep.identity(),
                detector=label, n_seeds=len(sweep.seeds), n_bootstrap=self.n_bootstrap, seed=self.seed))
            calibration = mean_calibration_time(det_rows)
            if calibration is not None:
                self.calibration_times[(stem, label)] = calibration
        self.metrics += found
        if not (self.plots and current):
            return []
        counts = {m.detector: (m.flagged, m.total) for m in found}
        title = sweep_title(sweep)
        heat = heatmap_figure(counts, sweep.unseen_values, sweep.seen_test_values, sweep.nominal, len(sweep.seeds),
                              unseen_factor=sweep.unseen_factor, seen_factor=sweep.seen_factor, title=title,
                              train_values=sweep.train_values, width=self.style.width)
        curve = detection_vs_shift_figure(counts, sweep.unseen_values, sweep.nominal,
                                          unseen_factor=sweep.unseen_factor, title=title, width=self.style.width)
        return [*save_figure(heat, directory / f"{stem}-heatmaps", self.style),
                *save_figure(curve, directory / f"{stem}-detection-vs-shift", self.style)]

    def table(self) -> str:
        return format_table(self.metrics, self.n_bootstrap, self.calibration_times)

    def write(self, store: Any, directory: Path) -> list[Path]:
        return [write_metrics_csv(self.metrics, directory / "metrics.csv"),
                write_rows_csv(store, directory / "results.csv", "active")]
