"""Streaming aggregates of per-step scores: what an alarm threshold is compared with.

A raw per-step score alarms fast but falsely often; aggregating over steps trades delay for fewer
false alarms. Each aggregate is a small frozen spec with a pure ``apply(scores)`` over one
episode's score sequence and an ``online()`` state that gives the same numbers one score at a
time (the monitor's use). Both refuse a NaN or infinite score with a ``ValueError`` (the online
state unchanged by it):

* :class:`Raw`: the score itself (no delay added).
* :class:`WindowMean`: the mean of the last ``window`` scores (fewer at an episode's start). A
  larger window averages the noise away but needs up to ``window`` steps to reach a new level.
* :class:`CUSUM`: ``S_t = max(0, S_{t-1} + x_t - drift)`` from ``S_{-1} = 0``. Scores below
  ``drift`` pull it back to 0, scores above accumulate; set ``drift`` between the in-distribution
  scores' typical level and the shifted ones' (a higher drift: fewer false alarms, later alarms).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

__all__ = ["Aggregate", "OnlineAggregate", "Raw", "WindowMean", "CUSUM", "window_mean", "cusum", "as_scores"]


def as_scores(scores: Any) -> np.ndarray:
    """``scores`` as a finite float64 vector (ValueError otherwise)."""
    try:
        x = np.asarray(scores, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"scores must be a sequence of numbers: {e}") from None
    if x.ndim != 1:
        raise ValueError(f"scores must be one-dimensional, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("scores contain NaN or infinite values")
    return x


def window_mean(scores: Sequence[float] | np.ndarray, window: int) -> np.ndarray:
    """Mean of the last ``window`` scores at every step (of all so far while fewer)."""
    _check_window(window)
    x = as_scores(scores)
    c = np.concatenate([[0.0], np.cumsum(x)])
    t = np.arange(1, len(x) + 1)
    lo = np.maximum(t - window, 0)
    return (c[t] - c[lo]) / (t - lo)


def cusum(scores: Sequence[float] | np.ndarray, drift: float) -> np.ndarray:
    """One-sided CUSUM ``S_t = max(0, S_{t-1} + x_t - drift)``, ``S_{-1} = 0``, at every step."""
    _check_drift(drift)
    out = np.empty(len(x := as_scores(scores)))
    s = 0.0
    for i, v in enumerate(x):  # a recursion: a Python loop, ~1 us a step
        s = max(0.0, s + v - drift)
        out[i] = s
    return out


def _check_window(window: Any) -> None:
    if not isinstance(window, (int, np.integer)) or isinstance(window, bool) or window < 1:
        raise ValueError(f"window must be a positive int, got {window!r}")


def _check_drift(drift: Any) -> None:
    if not isinstance(drift, (int, float, np.floating)) or isinstance(drift, bool) or not math.isfinite(drift):
        raise ValueError(f"drift must be a finite number, got {drift!r}")


class OnlineAggregate(Protocol):
    """The running state of an aggregate: ``update(score) -> statistic`` (``ValueError`` for a NaN or
    infinite score, as ``apply`` raises); ``reset()`` for a new episode."""

    def update(self, score: float) -> float: ...

    def reset(self) -> None: ...


class Aggregate(Protocol):
    """An aggregate spec: ``apply`` over one episode's scores, ``online()`` for a fresh running state."""

    def apply(self, scores: Sequence[float] | np.ndarray) -> np.ndarray: ...

    def online(self) -> OnlineAggregate: ...


def _online_score(score: Any) -> float:
    """One score for an online state, refused where :func:`as_scores` refuses it in a batch."""
    try:
        value = float(score)
    except (TypeError, ValueError) as e:
        raise ValueError(f"a score must be a number: {e}") from None
    if not math.isfinite(value):
        raise ValueError(f"scores contain NaN or infinite values: got {value!r} (the state is unchanged)")
    return value


class _RawState:
    def update(self, score: float) -> float:
        return _online_score(score)

    def reset(self) -> None:
        pass


class _WindowState:
    def __init__(self, window: int) -> None:
        self.values: deque[float] = deque(maxlen=window)

    def update(self, score: float) -> float:
        self.values.append(_online_score(score))
        return math.fsum(self.values) / len(self.values)

    def reset(self) -> None:
        self.values.clear()


class _CusumState:
    def __init__(self, drift: float) -> None:
        self.drift, self.s = float(drift), 0.0

    def update(self, score: float) -> float:
        self.s = max(0.0, self.s + _online_score(score) - self.drift)
        return self.s

    def reset(self) -> None:
        self.s = 0.0


@dataclass(frozen=True)
class Raw:
    """The per-step score itself."""

    def apply(self, scores: Sequence[float] | np.ndarray) -> np.ndarray:
        return as_scores(scores).copy()

    def online(self) -> OnlineAggregate:
        return _RawState()


@dataclass(frozen=True)
class WindowMean:
    """Mean of the last ``window`` scores (:func:`window_mean`)."""

    window: int

    def __post_init__(self) -> None:
        _check_window(self.window)

    def apply(self, scores: Sequence[float] | np.ndarray) -> np.ndarray:
        return window_mean(scores, self.window)

    def online(self) -> OnlineAggregate:
        return _WindowState(int(self.window))


@dataclass(frozen=True)
class CUSUM:
    """One-sided CUSUM with ``drift`` subtracted from every score (:func:`cusum`)."""

    drift: float

    def __post_init__(self) -> None:
        _check_drift(self.drift)

    def apply(self, scores: Sequence[float] | np.ndarray) -> np.ndarray:
        return cusum(scores, self.drift)

    def online(self) -> OnlineAggregate:
        return _CusumState(self.drift)
