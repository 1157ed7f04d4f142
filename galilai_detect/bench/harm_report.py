"""The report of harm sweeps: one line per sweep, a CSV of the lines and a return-ratio heatmap.

Each line (:class:`HarmLine`) counts the sweep's ``ok`` rows (cells x seeds): the share of the
shifted cells (unseen value off nominal) that are harmful, the share of the in-distribution cells
that are (about ``alpha`` by construction, up to chance), and the share of the probes below the
threshold, with the mean threshold and in-distribution median over seeds. ``DIR/harm_metrics.csv``
holds the lines, ``DIR/harm_results.csv`` every harm row, and ``DIR/<sweep>-harm.<format>`` the pane's
return ratio per cell (mean over seeds; harmful cells framed: :func:`~galilai_detect.bench.plots.plot_harm_heatmap`).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from galilai_detect.bench.protocol import ReportSection
from galilai_detect.bench.tables import format_columns, write_rows_csv

__all__ = ["HarmLine", "HarmSection", "harm_line", "harm_grid", "format_harm_table", "write_harm_csv"]


@dataclass(frozen=True)
class HarmLine:
    """One harm sweep's figures.

    Attributes:
        sweep: The sweep's name (with a short identity when several registered sweeps share it).
        env_id: The robot's env id.
        policy: The policy's label.
        seen_factor: The pane's seen factor.
        unseen_factor: The pane's unseen factor.
        n_rows: ``ok`` rows (cells x seeds).
        n_errors: ``error`` rows.
        shifted: ``ok`` rows off the in-distribution column.
        harmful_shifted: The share of them that are harmful (NaN: none).
        in_distribution: ``ok`` rows in the in-distribution column.
        harmful_in_distribution: The share of them that are harmful (NaN: none).
        probes_below: Mean over seeds of the share of probes below the threshold.
        harm_threshold: Mean over seeds of the harm threshold.
        in_distribution_median: Mean over seeds of the probes' median return.
        alpha: The threshold's quantile.
    """

    sweep: str
    env_id: str
    policy: str
    seen_factor: str
    unseen_factor: str
    n_rows: int
    n_errors: int
    shifted: int
    harmful_shifted: float
    in_distribution: int
    harmful_in_distribution: float
    probes_below: float
    harm_threshold: float
    in_distribution_median: float
    alpha: float


def _share(flags: Sequence[bool]) -> float:
    return sum(flags) / len(flags) if flags else math.nan


def _seed_mean(rows: Sequence[Mapping[str, Any]], column: str) -> float:
    """The mean over seeds of a column every row of a seed shares."""
    per_seed = {r["seed"]: r[column] for r in rows if r[column] is not None}
    return math.fsum(per_seed.values()) / len(per_seed) if per_seed else math.nan


def harm_line(rows: Sequence[Mapping[str, Any]], sweep: Any, stem: str) -> HarmLine:
    """The line of one harm ``sweep``'s store rows (:meth:`ResultStore.rows` of the sweep)."""
    ok = [r for r in rows if r["status"] == "ok"]
    shifted = [bool(r["harmful"]) for r in ok if not r["in_distribution"]]
    in_dist = [bool(r["harmful"]) for r in ok if r["in_distribution"]]
    return HarmLine(sweep=stem, env_id=sweep.env_id, policy=sweep.policy.key, seen_factor=sweep.seen_factor,
                    unseen_factor=sweep.unseen_factor, n_rows=len(ok), n_errors=len(rows) - len(ok),
                    shifted=len(shifted), harmful_shifted=_share(shifted), in_distribution=len(in_dist),
                    harmful_in_distribution=_share(in_dist), probes_below=_seed_mean(ok, "probes_below"),
                    harm_threshold=_seed_mean(ok, "harm_threshold"),
                    in_distribution_median=_seed_mean(ok, "in_distribution_median"), alpha=sweep.alpha)


def harm_grid(rows: Sequence[Mapping[str, Any]], sweep: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(mean return ratio, harmful seeds, finished seeds)`` per cell, shaped seen x unseen."""
    shape = (len(sweep.seen_test_values), len(sweep.unseen_values))
    ratio_sum, ratio_n = np.zeros(shape), np.zeros(shape)
    harmful, total = np.zeros(shape, dtype=int), np.zeros(shape, dtype=int)
    rows_of = {s: i for i, s in enumerate(sweep.seen_test_values)}
    cols_of = {u: j for j, u in enumerate(sweep.unseen_values)}
    for r in rows:
        if r["status"] != "ok" or r["seen_value"] not in rows_of or r["unseen_value"] not in cols_of:
            continue
        i, j = rows_of[r["seen_value"]], cols_of[r["unseen_value"]]
        total[i, j] += 1
        harmful[i, j] += bool(r["harmful"])
        if r["return_ratio"] is not None:
            ratio_sum[i, j] += r["return_ratio"]
            ratio_n[i, j] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(ratio_n > 0, ratio_sum / np.maximum(ratio_n, 1), np.nan)
    return ratio, harmful, total


def _fmt(v: float, digits: int = 2) -> str:
    return "n/a" if math.isnan(v) else f"{v:.{digits}f}"


def format_harm_table(lines: Sequence[HarmLine]) -> str:
    """A plain-text table, one line per :class:`HarmLine`."""
    header = ["sweep", "robot", "policy", "unseen", "seen", "rows", "errors", "harmful shifted",
              "harmful in-dist.", "probes below", "threshold", "ID median"]
    body = [[m.sweep, m.env_id.split("/")[-1], m.policy, m.unseen_factor, m.seen_factor, str(m.n_rows),
             str(m.n_errors), f"{_fmt(m.harmful_shifted)} (n={m.shifted})",
             f"{_fmt(m.harmful_in_distribution)} (n={m.in_distribution})", _fmt(m.probes_below),
             _fmt(m.harm_threshold, 1), _fmt(m.in_distribution_median, 1)] for m in lines]
    alphas = sorted({m.alpha for m in lines})
    note = ("[harm: a cell is harmful when the policy's mean return is below the "
            f"{', '.join(f'{a:g}' for a in alphas)}-quantile of its mean returns on in-distribution probe envs "
            "(so about that share of in-distribution cells and probes is harmful by chance); shares over cells x "
            "seeds, threshold and median means over seeds]")
    return "\n".join([*format_columns(header, body), note])


def write_harm_csv(lines: Sequence[HarmLine], path: str | Path) -> Path:
    """One CSV row per :class:`HarmLine`."""
    path = Path(path)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(HarmLine.__dataclass_fields__))
        writer.writeheader()
        writer.writerows(asdict(m) for m in lines)
    return path


class HarmSection(ReportSection):
    """The harm sweeps' part of a report: :attr:`lines`, one :class:`HarmLine` per sweep;
    ``DIR/harm_metrics.csv``, ``DIR/harm_results.csv`` and, with ``plots``, ``DIR/<sweep>-harm.<format>``
    for each of ``style``'s formats."""

    def __init__(self, plots: bool = True, style: Any = None) -> None:
        from galilai_detect.bench.plots import FigureStyle

        self.plots = plots
        self.style = style or FigureStyle()
        self.lines: list[HarmLine] = []

    @property
    def empty(self) -> bool:
        return not self.lines

    plot_suffixes = ("-harm",)

    def add(self, store: Any, sweep: Any, stem: str, directory: Path, current: bool = True) -> list[Path]:
        rows = store.rows(sweep)
        if not rows:
            return []
        self.lines.append(harm_line(rows, sweep, stem))
        if not (self.plots and current):
            return []
        from galilai_detect.bench.active_report import sweep_title
        from galilai_detect.bench.plots import harm_figure, save_figure

        ratio, harmful, total = harm_grid(rows, sweep)
        fig = harm_figure(ratio, harmful, total, sweep.unseen_values, sweep.seen_test_values, sweep.nominal,
                          unseen_factor=sweep.unseen_factor, seen_factor=sweep.seen_factor,
                          title=f"{sweep.policy.key}'s return ratio, {sweep_title(sweep)}",
                          train_values=sweep.train_values, width=self.style.width)
        return save_figure(fig, directory / f"{stem}-harm", self.style)

    def table(self) -> str:
        return format_harm_table(self.lines)

    def write(self, store: Any, directory: Path) -> list[Path]:
        return [write_harm_csv(self.lines, directory / "harm_metrics.csv"),
                write_rows_csv(store, directory / "harm_results.csv", "harm")]
