"""Thresholds at a chosen false-alarm rate, from held-out in-distribution episodes."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from galilai_detect.passive.aggregates import Aggregate, Raw, as_scores
from galilai_detect.passive.base import PassiveDetector
from galilai_detect.passive.transitions import Transitions

__all__ = ["Calibration", "calibrate", "calibrate_scores", "aggregate_scores", "conformal_threshold",
           "first_alarms"]


@dataclass(frozen=True)
class Calibration:
    """A threshold on an aggregated statistic: an alarm is raised when the statistic exceeds it.

    Attributes:
        threshold: Alarm when ``statistic > threshold``.
        false_alarm_rate: The rate it was set for: per step (the fraction of in-distribution
            steps above it) or per episode (of in-distribution episodes that alarm at all).
        per: ``"step"`` or ``"episode"``.
        aggregate: The aggregate the statistic is computed with (:mod:`.aggregates`).
        n: In-distribution steps or episodes the threshold was computed from.
    """

    threshold: float
    false_alarm_rate: float
    per: Literal["step", "episode"]
    aggregate: Any
    n: int


def conformal_threshold(values: np.ndarray, false_alarm_rate: float) -> float:
    """The smallest of ``values`` that at most ``false_alarm_rate`` of a new exchangeable value exceeds.

    The ``ceil((n + 1)(1 - alpha))``-th smallest of the n values: a new value drawn like them is
    above it with probability at most alpha (the split-conformal bound). That order statistic
    exists only for ``n >= 1 / alpha - 1`` (99 values for alpha = 0.01): fewer raise ValueError.
    """
    if not (isinstance(false_alarm_rate, (int, float)) and not isinstance(false_alarm_rate, bool)
            and 0.0 < false_alarm_rate < 1.0):
        raise ValueError(f"false_alarm_rate must be a number in (0, 1), got {false_alarm_rate!r}")
    v = np.sort(as_scores(values))
    n = len(v)
    rank = math.ceil((n + 1) * (1.0 - false_alarm_rate) - 1e-9)
    if rank > n:
        need = math.ceil(1.0 / false_alarm_rate - 1 - 1e-9)
        raise ValueError(f"a false-alarm rate of {false_alarm_rate} needs at least {need} in-distribution "
                         f"values to calibrate on, got {n}")
    return float(v[rank - 1])


def aggregate_scores(scores: Any, transitions: Transitions | None, aggregate: Aggregate) -> np.ndarray:
    """The aggregated statistic at every row, the aggregate restarted at every episode's first row.

    Without ``transitions`` (or without episode ids, for :class:`Raw` only) the rows are one run.
    """
    x = as_scores(scores)
    if isinstance(aggregate, Raw) and (transitions is None or transitions.episode is None):
        return x.copy()
    if transitions is None or transitions.episode is None:
        raise ValueError("aggregating over steps needs transitions with episode ids")
    if len(transitions) != len(x):
        raise ValueError(f"{len(x)} scores for {len(transitions)} transitions")
    out = np.empty_like(x)
    for s in transitions.episode_slices():
        out[s] = aggregate.apply(x[s])
    return out


def calibrate_scores(scores: Any, transitions: Transitions, *, false_alarm_rate: float = 0.01,
                     per: Literal["step", "episode"] = "episode", aggregate: Aggregate | None = None) -> Calibration:
    """:func:`calibrate` from scores already computed on ``transitions``."""
    if per not in ("step", "episode"):
        raise ValueError(f"per must be 'step' or 'episode', got {per!r}")
    aggregate = Raw() if aggregate is None else aggregate
    if not (callable(getattr(aggregate, "apply", None)) and callable(getattr(aggregate, "online", None))):
        raise ValueError(f"aggregate must have apply(scores) and online(), got {aggregate!r}")
    if per == "episode" and transitions.episode is None:
        raise ValueError("per-episode calibration needs transitions with episode ids")
    stats = aggregate_scores(scores, transitions, aggregate)
    if len(stats) == 0:
        raise ValueError("no in-distribution transitions to calibrate on")
    values = stats if per == "step" else np.array([stats[s].max() for s in transitions.episode_slices()])
    return Calibration(conformal_threshold(values, false_alarm_rate), float(false_alarm_rate), per, aggregate,
                       len(values))


def calibrate(detector: PassiveDetector, transitions: Transitions, *, false_alarm_rate: float = 0.01,
              per: Literal["step", "episode"] = "episode", aggregate: Aggregate | None = None) -> Calibration:
    """The threshold at which ``detector`` alarms at ``false_alarm_rate`` on in-distribution data.

    ``transitions`` must be held-out in-distribution episodes, not the ones the detector was fitted
    on: a detector scores its own training rows lower than new ones (k-NN finds each at distance
    0), which would set the threshold too low and raise false alarms in deployment.

    Per step, the threshold is the conformal quantile of the aggregated per-step statistic over
    all rows (steps within an episode are correlated, so the bound holds on average, not
    exactly). Per episode, it is the conformal quantile of each episode's maximum statistic:
    the probability that a new in-distribution episode raises any alarm is then at most
    ``false_alarm_rate`` (a sticky alarm is raised when the running statistic first exceeds it).

    Args:
        detector: A fitted passive detector.
        transitions: Held-out in-distribution transitions (with episode ids for per-episode rates
            or any aggregate other than :class:`Raw`).
        false_alarm_rate: alpha in (0, 1); per episode it needs at least ``1 / alpha - 1``
            episodes, per step as many rows.
        per: ``"episode"`` or ``"step"``.
        aggregate: :class:`Raw` (default), :class:`WindowMean` or :class:`CUSUM`.
    """
    if per == "episode" and transitions.episode is None:  # fail before scoring
        raise ValueError("per-episode calibration needs transitions with episode ids")
    return calibrate_scores(detector.score(transitions), transitions, false_alarm_rate=false_alarm_rate,
                            per=per, aggregate=aggregate)


def first_alarms(scores: Any, transitions: Transitions, calibration: Calibration) -> np.ndarray:
    """Per episode, the step index (within the episode) of the first alarm, or -1 for none."""
    stats = aggregate_scores(scores, transitions, calibration.aggregate)
    out = []
    for s in transitions.episode_slices():
        above = np.flatnonzero(stats[s] > calibration.threshold)
        out.append(int(above[0]) if len(above) else -1)
    return np.array(out, dtype=np.int64)
