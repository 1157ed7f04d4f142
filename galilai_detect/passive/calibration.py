"""Alarm thresholds at a chosen false-alarm rate ``alpha``, from held-out in-distribution episodes.

The threshold is the split-conformal test of :mod:`galilai_detect.conformal` written as a bound
(:func:`galilai_detect.conformal.threshold`): a new in-distribution statistic exceeds it with
probability at most ``alpha``, exactly when its conformal p-value among the calibration values
would be at most ``alpha``. That rate holds on average over calibration draws; one draw's rate
may be above it (with 199 episodes at ``alpha = 0.05``, above 0.07 for about one draw in ten).
With ``delta`` the threshold is instead a higher calibration value
(:func:`galilai_detect.conformal.conditional_threshold_rank`), so that with probability at least
``1 - delta`` over the draw *this* threshold's rate is at most ``alpha``: the guarantee GalilAI's
default verdict gives, at the price of later alarms.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from galilai_detect import conformal
from galilai_detect.passive.aggregates import Aggregate, Raw, as_scores
from galilai_detect.passive.base import PassiveDetector
from galilai_detect.passive.transitions import Transitions

__all__ = ["AlarmThreshold", "calibrate", "calibrate_scores", "aggregate_scores", "first_alarms"]


@dataclass(frozen=True)
class AlarmThreshold:
    """A threshold on an aggregated statistic: an alarm is raised when the statistic exceeds it.

    Attributes:
        threshold: Alarm when ``statistic > threshold``.
        alpha: The false-alarm rate it was set for: per step (the fraction of in-distribution
            steps above it) or per episode (of in-distribution episodes that alarm at all).
        per: ``"step"`` or ``"episode"``.
        aggregate: The aggregate the statistic is computed with (:mod:`.aggregates`).
        n: In-distribution steps or episodes the threshold was computed from.
        delta: ``None``: the rate holds on average over calibration draws; a number: it holds for
            this threshold with probability at least ``1 - delta``.
    """

    threshold: float
    alpha: float
    per: Literal["step", "episode"]
    aggregate: Any
    n: int
    delta: float | None = None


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


def calibrate_scores(scores: Any, transitions: Transitions, *, alpha: float = 0.01,
                     per: Literal["step", "episode"] = "episode", aggregate: Aggregate | None = None,
                     delta: float | None = None) -> AlarmThreshold:
    """:func:`calibrate` from scores already computed on ``transitions``."""
    alpha = conformal.check_alpha(alpha)
    if delta is not None:
        delta = conformal.check_delta(delta)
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
    what = "in-distribution steps" if per == "step" else "in-distribution episodes"
    bound = conformal.threshold(as_scores(values), alpha, what, delta)
    return AlarmThreshold(bound, alpha, per, aggregate, len(values), delta)


def calibrate(detector: PassiveDetector, transitions: Transitions, *, alpha: float = 0.01,
              per: Literal["step", "episode"] = "episode", aggregate: Aggregate | None = None,
              delta: float | None = None) -> AlarmThreshold:
    """The threshold at which ``detector`` alarms at a rate ``alpha`` on in-distribution data.

    ``transitions`` must be held-out in-distribution episodes, not the ones the detector was fitted
    on: a detector scores its own training rows lower than new ones (k-NN finds each at distance
    0), which would set the threshold too low and raise false alarms in deployment.

    Per step, the threshold is the conformal quantile of the aggregated per-step statistic over
    all rows (steps within an episode are correlated, so the bound holds on average, not
    exactly). Per episode, it is the conformal quantile of each episode's maximum statistic:
    the probability that a new in-distribution episode raises any alarm is then at most
    ``alpha`` (a sticky alarm is raised when the running statistic first exceeds it).

    Args:
        detector: A fitted passive detector.
        transitions: Held-out in-distribution transitions (with episode ids for per-episode rates
            or any aggregate other than :class:`Raw`).
        alpha: the false-alarm rate, in (0, 1); per episode it needs at least ``1 / alpha - 1``
            episodes (:func:`galilai_detect.conformal.min_probes`), per step as many rows.
        per: ``"episode"`` or ``"step"``.
        aggregate: :class:`Raw` (default), :class:`WindowMean` or :class:`CUSUM`.
        delta: ``None`` (default): the rate ``alpha`` holds on average over calibration draws. A
            number in (0, 1): with probability at least ``1 - delta`` over the draw it holds for
            this threshold (per episode; per step only approximately, the steps being
            correlated); it needs more episodes (``alpha = 0.05, delta = 0.1``: 45;
            :func:`galilai_detect.conformal.min_probes_conditional`).
    """
    if per == "episode" and transitions.episode is None:  # fail before scoring
        raise ValueError("per-episode calibration needs transitions with episode ids")
    if delta is not None:  # fail before scoring
        conformal.check_delta(delta)
    return calibrate_scores(detector.score(transitions), transitions, alpha=alpha, per=per, aggregate=aggregate,
                            delta=delta)


def first_alarms(scores: Any, transitions: Transitions, threshold: AlarmThreshold) -> np.ndarray:
    """Per episode, the step index (within the episode) of the first alarm, or -1 for none."""
    stats = aggregate_scores(scores, transitions, threshold.aggregate)
    out = []
    for s in transitions.episode_slices():
        above = np.flatnonzero(stats[s] > threshold.threshold)
        out.append(int(above[0]) if len(above) else -1)
    return np.array(out, dtype=np.int64)
