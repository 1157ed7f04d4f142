"""Detection metrics of a sweep (numpy only).

A row's label is *positive* (OOTD) when its unseen value is off the nominal one; the nominal
column is the negatives. From the verdicts: per-cell counts (the heatmap), the false-positive
rate (share of in-distribution rows flagged), the detection rate (share of OOTD rows flagged)
and the balanced accuracy (their mean with 1 - FPR). From the scores (higher = more OOTD, read
one-sided: an AUROC below 0.5 stays below 0.5): AUROC, average precision and the FPR at 95% TPR.

Ties: AUROC counts a tied positive/negative pair as one half (the Mann-Whitney statistic with
mid-ranks); AP and FPR@95TPR put tied scores at one threshold, as a thresholded detector would.
Scores may be ``inf``/``-inf`` (ranked above/below every finite score, tied among themselves);
NaN scores (and error rows) are left out of the score metrics.

Confidence intervals: the two rates (``k`` of ``n`` rows flagged) get the exact Clopper-Pearson
interval (:func:`galilai_detect.conformal.exact_interval`), which stays wide on few rows: 0 of 6
in-distribution rows flagged is an FPR in [0, 0.46], not [0, 0]; balanced accuracy gets the two
joined (:func:`rate_intervals`). The score metrics get a percentile bootstrap over rows, resampled with replacement (``n_bootstrap``
resamples, 1000 by default, a seeded generator); a resample without both a positive and a
negative row is left out of the score metrics' and balanced accuracy's intervals.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from galilai_detect.conformal import exact_interval

__all__ = [
    "auroc", "average_precision", "fpr_at_tpr", "rates", "heatmap_counts", "bootstrap_ci",
    "rate_intervals", "RATE_METRICS", "DetectorMetrics", "detector_metrics", "write_metrics_csv", "METRICS", "DEFAULT_BOOTSTRAP",
]

DEFAULT_BOOTSTRAP = 1000
#: Metric names, in table order.
METRICS = ("fpr", "detection_rate", "balanced_accuracy", "auroc", "average_precision", "fpr_at_95tpr")
#: The metrics read from the verdicts' counts: their intervals in :func:`detector_metrics` are exact
#: (:func:`rate_intervals`), not bootstrapped.
RATE_METRICS = ("fpr", "detection_rate", "balanced_accuracy")


def _split(scores: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    scores = np.asarray(scores, dtype=float)
    labels = np.asarray(labels, dtype=bool)
    if scores.shape != labels.shape or scores.ndim != 1:
        raise ValueError("scores and labels must be 1-d arrays of one length")
    if np.isnan(scores).any():
        raise ValueError("scores contain NaN; drop those rows first")
    return scores, labels


def _midranks(values: np.ndarray) -> np.ndarray:
    """1-based ranks, ties sharing the mean of their ranks (infinities compare as usual)."""
    order = np.argsort(values, kind="mergesort")
    sorted_ = values[order]
    starts = np.flatnonzero(np.r_[True, sorted_[1:] != sorted_[:-1]])
    ends = np.r_[starts[1:], len(values)]
    ranks = np.empty(len(values))
    ranks[order] = np.repeat((starts + ends + 1) / 2.0, ends - starts)
    return ranks


def auroc(scores: Sequence[float], labels: Sequence[bool]) -> float:
    """P(score of a random OOTD row > that of a random in-distribution row), ties counting 1/2."""
    s, y = _split(np.asarray(scores), np.asarray(labels))
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return math.nan
    r = _midranks(s)
    return float((r[y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def _curve(scores: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative true and false positives at each distinct threshold, highest first."""
    order = np.argsort(-scores, kind="mergesort")
    s, y = scores[order], labels[order]
    last = np.r_[np.flatnonzero(s[1:] != s[:-1]), len(s) - 1]  # last index of each tie group
    tps = np.cumsum(y)[last]
    fps = (last + 1) - tps
    return tps, fps


def average_precision(scores: Sequence[float], labels: Sequence[bool]) -> float:
    """Sum over thresholds of (recall step) x precision, ties at one threshold."""
    s, y = _split(np.asarray(scores), np.asarray(labels))
    n_pos = int(y.sum())
    if n_pos == 0:
        return math.nan
    tps, fps = _curve(s, y)
    precision = tps / (tps + fps)
    recall = tps / n_pos
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def fpr_at_tpr(scores: Sequence[float], labels: Sequence[bool], tpr: float = 0.95) -> float:
    """The lowest false-positive rate of a threshold that flags at least ``tpr`` of the OOTD rows."""
    s, y = _split(np.asarray(scores), np.asarray(labels))
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return math.nan
    tps, fps = _curve(s, y)
    reach = tps / n_pos >= tpr - 1e-12
    return float(np.min(fps[reach]) / n_neg)


def rates(flags: Sequence[bool], labels: Sequence[bool]) -> dict[str, float]:
    """FPR on the in-distribution rows, detection rate on the others, balanced accuracy."""
    f = np.asarray(flags, dtype=bool)
    y = np.asarray(labels, dtype=bool)
    fpr = float(f[~y].mean()) if (~y).any() else math.nan
    tpr = float(f[y].mean()) if y.any() else math.nan
    return {"fpr": fpr, "detection_rate": tpr, "balanced_accuracy": (tpr + 1.0 - fpr) / 2.0}


def rate_intervals(flags: Sequence[bool], labels: Sequence[bool], level: float = 0.95) -> dict[str, tuple[float, float]]:
    """The interval at ``level`` of each of :data:`RATE_METRICS`, from the verdicts' counts: the
    exact (Clopper-Pearson) interval of the FPR from the flagged share of the in-distribution rows, the detection rate from that of the others;
    ``(nan, nan)`` for a rate without rows. Balanced accuracy's interval joins the two rates' exact
    intervals at ``(1 + level) / 2`` each, so that both hold together with probability at least
    ``level`` (a union bound: conservative).

    A bootstrap over rows cannot widen an interval past the rows it resamples: when every row
    agrees it gives ``[0, 0]`` or ``[1, 1]`` however few the rows are. The exact interval covers the
    true rate with probability at least ``level`` at any number of rows.
    """
    f = np.asarray(flags, dtype=bool)
    y = np.asarray(labels, dtype=bool)
    out, joint = {}, {}
    for metric, rows in (("fpr", ~y), ("detection_rate", y)):
        n, k = int(rows.sum()), int(f[rows].sum())
        out[metric] = exact_interval(k, n, level) if n else (math.nan, math.nan)
        joint[metric] = exact_interval(k, n, (1 + level) / 2) if n else (math.nan, math.nan)
    (fpr_lo, fpr_hi), (tpr_lo, tpr_hi) = joint["fpr"], joint["detection_rate"]
    out["balanced_accuracy"] = ((tpr_lo + 1 - fpr_hi) / 2, (tpr_hi + 1 - fpr_lo) / 2)
    return out


def heatmap_counts(unseen: Sequence[float], seen: Sequence[float], flags: Sequence[bool],
                   unseen_values: Sequence[float], seen_values: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """``(flagged, total)``, each ``(len(seen_values), len(unseen_values))``: per cell, how many
    rows flagged it and how many rows there are (rows are seeds)."""
    col = {float(v): j for j, v in enumerate(unseen_values)}
    row = {float(v): i for i, v in enumerate(seen_values)}
    flagged = np.zeros((len(seen_values), len(unseen_values)), dtype=int)
    total = np.zeros_like(flagged)
    for u, s, f in zip(unseen, seen, flags, strict=True):
        i, j = row[float(s)], col[float(u)]
        total[i, j] += 1
        flagged[i, j] += bool(f)
    return flagged, total


def _all_metrics(flags: np.ndarray, labels: np.ndarray, scores: np.ndarray) -> dict[str, float]:
    out = rates(flags, labels)
    valid = ~np.isnan(scores)
    s, y = scores[valid], labels[valid]
    out["auroc"] = auroc(s, y)
    out["average_precision"] = average_precision(s, y)
    out["fpr_at_95tpr"] = fpr_at_tpr(s, y, 0.95)
    return out


def bootstrap_ci(flags: Sequence[bool], labels: Sequence[bool], scores: Sequence[float],
                 n_bootstrap: int = DEFAULT_BOOTSTRAP, seed: int = 0,
                 level: float = 0.95) -> dict[str, tuple[float, float]]:
    """Percentile intervals of every metric, resampling rows with replacement (the report gives
    :data:`RATE_METRICS` :func:`rate_intervals` instead: a bootstrap of ``k`` of ``n`` collapses at
    0 and n)."""
    f = np.asarray(flags, dtype=bool)
    y = np.asarray(labels, dtype=bool)
    s = np.asarray(scores, dtype=float)
    n = len(f)
    if n == 0 or n_bootstrap < 1:
        return {m: (math.nan, math.nan) for m in METRICS}
    rng = np.random.default_rng(seed)
    draws = {m: np.full(n_bootstrap, math.nan) for m in METRICS}
    for b in range(n_bootstrap):
        idx = rng.integers(0, n, n)
        both = bool(y[idx].any() and (~y[idx]).any())
        for m, v in _all_metrics(f[idx], y[idx], s[idx]).items():
            # AP alone is defined without negatives (it is then 1): keep the documented rule for all
            draws[m][b] = v if both or m != "average_precision" else math.nan
    lo, hi = 100 * (1 - level) / 2, 100 * (1 + level) / 2
    out = {}
    for m, d in draws.items():
        d = d[~np.isnan(d)]
        out[m] = (float(np.percentile(d, lo)), float(np.percentile(d, hi))) if len(d) else (math.nan, math.nan)
    return out


@dataclass
class DetectorMetrics:
    """One detector's metrics on one sweep: ``ci`` holds each metric's 95% interval, from
    exact (Clopper-Pearson) ones for :data:`RATE_METRICS` (:func:`rate_intervals`), percentile bootstrap (``n_bootstrap`` resamples)
    for the others."""

    sweep: str
    sweep_id: str
    detector: str
    n_rows: int
    n_errors: int
    n_seeds: int
    values: dict[str, float]
    ci: dict[str, tuple[float, float]]
    n_bootstrap: int
    flagged: np.ndarray = field(repr=False)
    total: np.ndarray = field(repr=False)

    def as_row(self) -> dict[str, Any]:
        out: dict[str, Any] = {"sweep": self.sweep, "sweep_id": self.sweep_id, "detector": self.detector,
                               "rows": self.n_rows, "errors": self.n_errors, "seeds": self.n_seeds}
        for m in METRICS:
            out[m] = self.values[m]
            out[f"{m}_lo"], out[f"{m}_hi"] = self.ci[m]
        out["n_bootstrap"] = self.n_bootstrap
        return out


def detector_metrics(rows: Sequence[Mapping[str, Any]], unseen_values: Sequence[float], seen_values: Sequence[float],
                     *, sweep: str = "", sweep_id: str = "", detector: str = "", n_seeds: int = 0,
                     n_bootstrap: int = DEFAULT_BOOTSTRAP, seed: int = 0) -> DetectorMetrics:
    """Metrics from one detector's store rows (``status``, ``is_ootd``, ``score``,
    ``in_distribution``, ``unseen_value``, ``seen_value``); error rows are counted and left out.
    The verdicts' metrics get :func:`rate_intervals`, the score metrics bootstrapped ones."""
    ok = [r for r in rows if r["status"] == "ok"]
    flags = np.array([bool(r["is_ootd"]) for r in ok], dtype=bool)
    labels = np.array([not r["in_distribution"] for r in ok], dtype=bool)
    scores = np.array([math.nan if r["score"] is None else float(r["score"]) for r in ok], dtype=float)
    flagged, total = heatmap_counts([r["unseen_value"] for r in ok], [r["seen_value"] for r in ok], flags,
                                    unseen_values, seen_values)
    values = _all_metrics(flags, labels, scores) if ok else {m: math.nan for m in METRICS}
    ci = bootstrap_ci(flags, labels, scores, n_bootstrap, seed)
    ci.update(rate_intervals(flags, labels))
    return DetectorMetrics(sweep, sweep_id, detector, len(ok), len(rows) - len(ok), n_seeds, values, ci,
                           n_bootstrap, flagged, total)


def write_metrics_csv(metrics: Sequence[DetectorMetrics], path: str | Path) -> Path:
    """One CSV row per (sweep, detector): every metric with its interval (``_lo``, ``_hi``; from exact
    intervals for :data:`RATE_METRICS`, bootstrapped for the others)."""
    path = Path(path)
    rows = [m.as_row() for m in metrics]
    header = list(rows[0]) if rows else ["sweep", "sweep_id", "detector"]
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=header)
        writer.writeheader()
        writer.writerows(rows)
    return path
