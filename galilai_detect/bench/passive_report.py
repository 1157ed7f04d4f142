"""The report of passive sweeps: one line per (sweep, robot, factor, shift size, detector, aggregate).

Each line summarises the rows of the sweep's seeds: the mean over seeds of the per-step AUROC,
AP and FPR@95TPR and of the per-episode false-alarm and detection rates, and the median of every
detection delay of every seed's test episodes pooled (the delay distribution, not a mean of
medians). ``DIR/passive_metrics.csv`` holds the same lines, and with plots
``DIR/<sweep>-passive.<format>`` draws them (:func:`~galilai_detect.bench.plots.passive_figure`):
per shifted factor, each (detector, aggregate)'s detection and false-alarm rates against the
calibrated target, and its detection delays; ``DIR/<sweep>-passive-traces.<format>`` the alarm
statistic of the episodes the rows keep, around their shift, with the threshold.
"""

from __future__ import annotations

import csv
import math
import statistics
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from galilai_detect.bench.protocol import ReportSection
from galilai_detect.bench.tables import format_columns, write_rows_csv

__all__ = ["PassiveMetrics", "PassiveSection", "passive_metrics", "format_passive_table", "write_passive_csv",
           "PASSIVE_METRICS"]

#: The averaged metrics, in table order.
PASSIVE_METRICS = ("auroc", "matched_auroc", "average_precision", "fpr_at_95tpr", "false_alarm_rate", "detection_rate")

_LABELS = {"auroc": "AUROC", "matched_auroc": "matched AUROC", "average_precision": "AP", "fpr_at_95tpr": "FPR@95TPR",
           "false_alarm_rate": "false al.",
           "detection_rate": "detected", "median_delay": "median delay"}


@dataclass(frozen=True)
class PassiveMetrics:
    """One detector's figures on one (factor, shift size, aggregate) of a passive sweep.

    Attributes:
        sweep: The sweep's name (with a short identity when several registered sweeps share it).
        env_id: The robot's env id.
        factor: The shifted factor.
        shift: ``"minor"`` or ``"severe"``.
        shift_value: The factor's value after the shift.
        detector: The detector's label.
        aggregate: The aggregate's label.
        n_rows: ``ok`` rows (seeds).
        n_errors: ``error`` rows.
        auroc: Mean over seeds of the per-step AUROC (NaN: none defined).
        matched_auroc: Mean AUROC of shifted steps against the same steps of nominal episodes.
        average_precision: Mean per-step AP.
        fpr_at_95tpr: Mean per-step FPR at 95% TPR.
        false_alarm_rate: Mean share of test episodes alarming before their shift.
        detection_rate: Mean share of shifted episodes alarming at or after the shift.
        median_delay: Median steps from shift to alarm over every detected episode of every seed.
        n_delays: How many delays that median is of.
        target_false_alarm_rate: The rate the thresholds were calibrated for.
    """

    sweep: str
    env_id: str
    factor: str
    shift: str
    shift_value: float
    detector: str
    aggregate: str
    n_rows: int
    n_errors: int
    auroc: float
    matched_auroc: float
    average_precision: float
    fpr_at_95tpr: float
    false_alarm_rate: float
    detection_rate: float
    median_delay: float
    n_delays: int
    target_false_alarm_rate: float


def _mean(values: Sequence[Any]) -> float:
    finite = [float(v) for v in values if v is not None and not math.isnan(float(v))]
    return math.fsum(finite) / len(finite) if finite else math.nan


def passive_metrics(rows: Sequence[Mapping[str, Any]], *, sweep: str = "", env_id: str = "",
                    target_false_alarm_rate: float = math.nan) -> list[PassiveMetrics]:
    """The lines of one passive sweep's store rows (:meth:`ResultStore.rows` of the sweep), grouped
    by (factor, shift, detector, aggregate) in the order they first appear."""
    groups: dict[tuple[Any, ...], list[Mapping[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["factor"], r["shift"], r["shift_value"], r["detector"], r["aggregate"]), []).append(r)
    # side by side: every detector and aggregate of one (factor, shift) together, in the sweep's order
    first: dict[Any, int] = {}
    for k in groups:
        for part in ((k[0],), k[:3], (k[3],), (k[4],)):
            first.setdefault(part, len(first))
    order = sorted(groups, key=lambda k: (first[(k[0],)], first[k[:3]], first[(k[3],)], first[(k[4],)]))
    out = []
    for key in order:
        factor, shift, value, detector, aggregate = key
        group = groups[key]
        ok = [r for r in group if r["status"] == "ok"]
        delays = [d for r in ok for d in (r["info"] or {}).get("delays", [])]
        out.append(PassiveMetrics(
            sweep=sweep, env_id=env_id, factor=factor, shift=shift, shift_value=value, detector=detector,
            aggregate=aggregate, n_rows=len(ok), n_errors=len(group) - len(ok),
            **{m: _mean([r[m] for r in ok]) for m in PASSIVE_METRICS},
            median_delay=float(statistics.median(delays)) if delays else math.nan, n_delays=len(delays),
            target_false_alarm_rate=target_false_alarm_rate))
    return out


def _fmt(v: float) -> str:
    return "n/a" if math.isnan(v) else f"{v:.2f}"


def format_passive_table(metrics: Sequence[PassiveMetrics]) -> str:
    """A plain-text table, one line per :class:`PassiveMetrics`."""
    header = ["sweep", "robot", "factor", "shift", "detector", "aggregate", "rows", "errors",
              *(_LABELS[m] for m in PASSIVE_METRICS), _LABELS["median_delay"]]
    lines = [[m.sweep, m.env_id.split("/")[-1], m.factor, f"{m.shift} ({m.shift_value:g})", m.detector, m.aggregate,
              str(m.n_rows), str(m.n_errors), *(_fmt(getattr(m, k)) for k in PASSIVE_METRICS),
              "n/a" if math.isnan(m.median_delay) else f"{m.median_delay:g} (n={m.n_delays})"] for m in metrics]
    rates = sorted({m.target_false_alarm_rate for m in metrics if not math.isnan(m.target_false_alarm_rate)})
    note = (f"[passive: means over seeds; per-step AUROC/AP/FPR@95TPR (shifted vs pre-shift steps; matched AUROC: "
            "vs the same steps of held-out nominal episodes); false alarms and detections per test "
            f"episode at thresholds calibrated for {', '.join(f'{r:g}' for r in rates) or '?'} false alarms; "
            "median delay in steps after the shift, over all detected episodes]")
    return "\n".join([*format_columns(header, lines), note])


def write_passive_csv(metrics: Sequence[PassiveMetrics], path: str | Path) -> Path:
    """One CSV row per :class:`PassiveMetrics`."""
    path = Path(path)
    fields = list(PassiveMetrics.__dataclass_fields__)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(asdict(m) for m in metrics)
    return path


class PassiveSection(ReportSection):
    """The passive sweeps' part of a report: :attr:`lines`, one :class:`PassiveMetrics` per
    (sweep, factor, shift size, detector, aggregate); ``DIR/passive_metrics.csv``,
    ``DIR/passive_results.csv`` and, with ``plots``, ``DIR/<sweep>-passive.<format>`` and
    ``DIR/<sweep>-passive-traces.<format>`` for each of ``style``'s formats."""

    def __init__(self, plots: bool = True, style: Any = None) -> None:
        from galilai_detect.bench.plots import FigureStyle

        self.plots = plots
        self.style = style or FigureStyle()
        self.lines: list[PassiveMetrics] = []

    @property
    def empty(self) -> bool:
        return not self.lines

    plot_suffixes = ("-passive", "-passive-traces")

    def add(self, store: Any, sweep: Any, stem: str, directory: Path, current: bool = True) -> list[Path]:
        rows = store.rows(sweep)
        self.lines += passive_metrics(rows, sweep=stem, env_id=sweep.env_id,
                                      target_false_alarm_rate=sweep.alarm.false_alarm_rate)
        if not (self.plots and current) or not any(r["status"] == "ok" for r in rows):
            return []
        from galilai_detect.bench.plots import passive_figure, passive_traces_figure, save_figure

        n = len(sweep.seeds)
        done = len({r["seed"] for r in rows if r["status"] == "ok"})  # a partial run says so
        seeds = f"{n} seed{'s' if n != 1 else ''}" if done >= n else f"{done} of {n} seeds"
        title = f"{sweep.env_id.split('/')[-1]}: passive detection of mid-episode shifts, {sweep.policy.name} policy, {seeds}"
        fig = passive_figure(rows, title=title, target_false_alarm_rate=sweep.alarm.false_alarm_rate,
                             width=self.style.width)
        files = save_figure(fig, directory / f"{stem}-passive", self.style)
        if any((r["info"] or {}).get("traces") for r in rows if r["status"] == "ok"):
            traces = passive_traces_figure(rows, title=f"{title}: the alarm statistic around the shift",
                                           width=self.style.width)
            files += save_figure(traces, directory / f"{stem}-passive-traces", self.style)
        return files

    def table(self) -> str:
        return format_passive_table(self.lines)

    def write(self, store: Any, directory: Path) -> list[Path]:
        return [write_passive_csv(self.lines, directory / "passive_metrics.csv"),
                write_rows_csv(store, directory / "passive_results.csv", "passive")]
