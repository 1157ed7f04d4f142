"""Split-conformal testing: a verdict whose false-positive rate is held at a chosen ``alpha``.

The one conformal test of the package, used by both families of detectors. An active detector
computes a test statistic for the test env (higher = more OOTD) and compares it with the same
statistic on ``n`` in-distribution *probe* envs; a passive detector compares a running statistic
with a threshold set on in-distribution episodes (:func:`threshold`, the same test written as
a bound). The conformal p-value

    p = (1 + #{probes whose statistic >= the test env's}) / (n + 1)

is at most ``alpha`` with probability at most ``alpha`` when the test env is in distribution and
exchangeable with the probes (drawn the same way, examined the same way). Flagging ``p <= alpha``
therefore gives a false-positive rate of at most ``alpha``, whatever the statistic's scale. The
smallest attainable p-value is ``1 / (n + 1)``: ``alpha = 0.05`` needs at least 19 probes, 0.01
needs 99 (:func:`min_probes`). Flagging ``p <= alpha`` is the same as flagging a statistic above
the ``ceil((n + 1)(1 - alpha))``-th smallest probe value (:func:`threshold`), which is how the
passive detectors' alarms use it.

What the guarantee rests on is the probes. Fresh envs drawn from the training distribution (off
the training grid, as a real test env would be) are exchangeable with an in-distribution test
env drawn the same way. Envs a user picks are as good as their likeness to real test envs. A
leave-one-out scheme over the training envs themselves is only approximately exchangeable (a
training env sits on the grid, and the learned experiment has seen it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["PROBE_SOURCES", "Calibration", "check_alpha", "check_probe_count", "min_probes", "p_value", "threshold"]

#: Where probes come from: drawn from a TaskDistribution, given by the user, or the training envs
#: held out one at a time.
PROBE_SOURCES = ("distribution", "user", "leave-one-out")


def check_alpha(alpha: object) -> float:
    """``alpha`` as a float in (0, 1); ``ValueError`` otherwise."""
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not 0.0 < float(alpha) < 1.0:
        raise ValueError(f"alpha must be a number in (0, 1), got {alpha!r}")
    return float(alpha)


def min_probes(alpha: float) -> int:
    """The fewest probes with which a p-value can reach ``alpha``: ``1 / (n + 1) <= alpha``."""
    return max(1, math.ceil(1.0 / check_alpha(alpha) - 1e-9) - 1)


def check_probe_count(n: int, alpha: float, what: str = "in-distribution probe envs") -> None:
    """``ValueError`` unless ``n`` probes (``what``: what they are, for the message) can give a
    p-value as small as ``alpha``."""
    if n < min_probes(alpha):
        raise ValueError(f"alpha={alpha} needs at least {min_probes(alpha)} {what} "
                         f"(the smallest p-value with n probes is 1/(n+1)), got {n}")


def p_value(statistic: float, probe_statistics: Sequence[float] | np.ndarray) -> float:
    """The conformal p-value of ``statistic`` among ``probe_statistics`` (ties count against it)."""
    probes = np.asarray(probe_statistics, dtype=np.float64)
    if probes.ndim != 1 or probes.size == 0:
        raise ValueError("a p-value needs at least one probe statistic")
    if math.isnan(statistic):
        return 1.0  # no evidence
    return float((1 + np.count_nonzero(probes >= statistic)) / (probes.size + 1))


def threshold(values: Sequence[float] | np.ndarray, alpha: float, what: str = "in-distribution values") -> float:
    """The conformal test of :func:`p_value` as a bound: a new value is flagged (``p <= alpha``)
    exactly when it exceeds the returned one.

    With ``n`` values sorted, that is the ``n + 1 - m``-th smallest, ``m`` the number of counts
    ``c = 0..n`` of values at or above a new one for which ``(1 + c) / (n + 1) <= alpha`` (so
    ``ceil((n + 1)(1 - alpha))`` in exact arithmetic): a new value drawn like them exceeds it
    with probability at most ``alpha``. ``ValueError`` (naming ``what``) for fewer than
    :func:`min_probes` values, NaN among them, or ``alpha`` outside (0, 1).
    """
    alpha = check_alpha(alpha)
    v = np.sort(np.asarray(values, dtype=np.float64).ravel())
    if np.isnan(v).any():
        raise ValueError(f"the {what} hold NaN")
    n = len(v)
    check_probe_count(n, alpha, what)
    # The same division and comparison p_value makes, so the bound and the p-value never disagree.
    allowed = int(np.count_nonzero((1 + np.arange(n + 1)) / (n + 1) <= alpha))
    return float(v[n - allowed])


@dataclass(frozen=True)
class Calibration:
    """The probe statistics a calibrated verdict compares a test env's statistic with.

    Attributes:
        statistic: name of the test statistic.
        alpha: the false-positive rate the verdict holds.
        probe_statistics: the statistic on each in-distribution probe env.
        source: where the probes came from, one of :data:`PROBE_SOURCES`.
    """

    statistic: str
    alpha: float
    probe_statistics: tuple[float, ...]
    source: str

    def __post_init__(self) -> None:
        check_alpha(self.alpha)
        if self.source not in PROBE_SOURCES:
            raise ValueError(f"unknown probe source {self.source!r}; known: {PROBE_SOURCES}")
        check_probe_count(len(self.probe_statistics), self.alpha, "probe statistics")
        if any(math.isnan(s) for s in self.probe_statistics):
            raise ValueError("a probe statistic is NaN")

    def p_value(self, statistic: float) -> float:
        """The test env's conformal p-value."""
        return p_value(statistic, self.probe_statistics)

    def is_ootd(self, statistic: float) -> bool:
        """The verdict: ``p <= alpha`` (what every calibrated active detector flags by)."""
        return self.p_value(statistic) <= self.alpha

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (infinite probe statistics as strings, which JSON lacks)."""
        return {"statistic": self.statistic, "alpha": self.alpha, "source": self.source,
                "probe_statistics": [s if math.isfinite(s) else repr(s) for s in self.probe_statistics]}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Calibration":
        """The calibration :meth:`to_dict` gave; ``ValueError`` for anything else (a statistic that
        is a boolean, a string other than ``"inf"`` or ``"-inf"``, or not a number, say)."""
        statistic, alpha, source, probes = (data["statistic"], data["alpha"], data["source"],
                                            data["probe_statistics"])
        if not isinstance(statistic, str) or not isinstance(source, str):
            raise ValueError(f"statistic and source must be strings, got {statistic!r} and {source!r}")
        if isinstance(alpha, bool) or not isinstance(alpha, (int, float)):
            raise ValueError(f"alpha must be a number, got {alpha!r}")
        if not isinstance(probes, (list, tuple)):
            raise ValueError(f"probe_statistics must be a list, got {probes!r}")
        values = []
        for s in probes:
            if isinstance(s, str) and s in ("inf", "-inf"):
                values.append(float(s))
            elif isinstance(s, (int, float)) and not isinstance(s, bool):
                values.append(float(s))
            else:
                raise ValueError(f"a probe statistic must be a number (or 'inf', '-inf'), got {s!r}")
        return cls(statistic, float(alpha), tuple(values), source)
