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

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["PROBE_SOURCES", "Calibration", "binomial_tail", "check_alpha", "check_delta", "check_probe_count",
           "conditional_threshold_rank", "fewest_probes", "min_probes", "probes_for_top_rank", "min_probes_conditional", "p_value", "threshold",
           "RateEstimate", "exact_interval"]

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


def threshold(values: Sequence[float] | np.ndarray, alpha: float, what: str = "in-distribution values",
              delta: float | None = None) -> float:
    """The conformal test of :func:`p_value` as a bound: a new value is flagged (``p <= alpha``)
    exactly when it exceeds the returned one.

    With ``n`` values sorted, that is the ``n + 1 - m``-th smallest, ``m`` the number of counts
    ``c = 0..n`` of values at or above a new one for which ``(1 + c) / (n + 1) <= alpha`` (so
    ``ceil((n + 1)(1 - alpha))`` in exact arithmetic): a new value drawn like them exceeds it
    with probability at most ``alpha``. With ``delta``, the training-conditional bound instead:
    the :func:`conditional_threshold_rank`-th smallest, so that with probability at least
    ``1 - delta`` over the values drawn the rate is at most ``alpha``. ``ValueError`` (naming
    ``what``) for fewer values than the guarantee needs, NaN among them, or ``alpha`` or
    ``delta`` outside (0, 1).
    """
    alpha = check_alpha(alpha)
    v = np.sort(np.asarray(values, dtype=np.float64).ravel())
    if np.isnan(v).any():
        raise ValueError(f"the {what} hold NaN")
    n = len(v)
    if delta is not None:
        try:
            return float(v[conditional_threshold_rank(n, alpha, delta) - 1])
        except ValueError as exc:
            raise ValueError(f"{what}: {exc}") from None
    check_probe_count(n, alpha, what)
    # The same division and comparison p_value makes, so the bound and the p-value never disagree.
    allowed = int(np.count_nonzero((1 + np.arange(n + 1)) / (n + 1) <= alpha))
    return float(v[n - allowed])


def check_delta(delta: object) -> float:
    """``delta`` as a float in (0, 1); ``ValueError`` otherwise."""
    if isinstance(delta, bool) or not isinstance(delta, (int, float)) or not 0.0 < float(delta) < 1.0:
        raise ValueError(f"delta must be a number in (0, 1), got {delta!r}")
    return float(delta)


def binomial_tail(j: int, n: int, p: float) -> float:
    """``P(X >= j)`` for ``X ~ Binomial(n, p)``, summed in log space (no SciPy needed).

    Only the terms within 40 standard deviations of the mean are summed (the others are below
    ``exp(-800)``), so the cost is that of the spread, not of ``n``.
    """
    if j <= 0:
        return 1.0
    if j > n:
        return 0.0
    mean, sd = n * p, math.sqrt(n * p * (1 - p))
    lo, hi = max(j, math.floor(mean - 40 * sd - 1)), min(n, math.ceil(mean + 40 * sd + 1))
    if lo > hi:
        return 0.0
    log_p, log_q = math.log(p), math.log1p(-p)
    terms = [math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) + i * log_p + (n - i) * log_q
             for i in range(lo, hi + 1)]
    top = max(terms)
    return min(1.0, math.exp(top) * sum(math.exp(t - top) for t in terms))


@functools.lru_cache(maxsize=256)  # pure, and asked at every detection of a conditional calibration
def conditional_threshold_rank(n: int, alpha: float, delta: float) -> int:
    """The rank ``j`` (1-based, ascending) of the probe statistic to threshold at so that, with
    probability at least ``1 - delta`` over the ``n`` probes drawn, the verdict's false-positive
    rate is at most ``alpha`` (a training-conditional guarantee, not only one on average over draws).

    Flagging statistics above the ``j``-th smallest of ``n`` exchangeable probe statistics gives a
    false-positive rate ``1 - F(S_(j))``, which exceeds ``alpha`` exactly when at least ``j`` of the
    ``n`` probes fall below ``F``'s ``1 - alpha`` quantile: a ``Binomial(n, 1 - alpha)`` count. The
    smallest ``j`` with ``P(count >= j) <= delta`` is returned. ``ValueError`` when even ``j = n``
    (the largest probe) does not reach it: :func:`min_probes_conditional` probes are needed.
    """
    alpha, delta = check_alpha(alpha), check_delta(delta)
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    lo, hi = 1, n  # P(count >= j) decreases in j: bisect for the first j that reaches delta
    if binomial_tail(n, n, 1 - alpha) > delta:
        raise ValueError(f"alpha={alpha} with delta={delta} needs at least {min_probes_conditional(alpha, delta)} "
                         f"probes (a rate that holds for this fit with probability {1 - delta}), got {n}")
    while lo < hi:
        mid = (lo + hi) // 2
        lo, hi = (lo, mid) if binomial_tail(mid, n, 1 - alpha) <= delta else (mid + 1, hi)
    return lo


def probes_for_top_rank(alpha: float, delta: float | None, from_top: int) -> int:
    """The fewest probes with which the verdict's threshold is the ``from_top``-th highest probe
    statistic or a lower one (``delta=None``: the marginal test, ``ceil((n + 1)(1 - alpha))``-th
    smallest; else :func:`conditional_threshold_rank`). A threshold set by a single extreme probe
    moves far from one draw to the next; a few probes above it steady it."""
    alpha = check_alpha(alpha)
    n = fewest_probes(alpha, delta)
    while True:
        j = math.ceil((n + 1) * (1 - alpha) - 1e-9) if delta is None else conditional_threshold_rank(n, alpha, delta)
        if n + 1 - j >= from_top:
            return n
        n += 1


def fewest_probes(alpha: float, delta: float | None) -> int:
    """The fewest probes a verdict at ``alpha`` allows: :func:`min_probes` for the marginal guarantee
    (``delta=None``), the larger of it and :func:`min_probes_conditional` for the conditional one."""
    if delta is None:
        return min_probes(alpha)
    return max(min_probes(alpha), min_probes_conditional(alpha, delta))


def min_probes_conditional(alpha: float, delta: float) -> int:
    """The fewest probes a training-conditional verdict needs: ``(1 - alpha)^n <= delta``."""
    alpha, delta = check_alpha(alpha), check_delta(delta)
    n = max(1, math.ceil(math.log(delta) / math.log1p(-alpha) - 1e-9))
    while binomial_tail(n, n, 1 - alpha) > delta:  # the closed form's last digit, checked as the rank is
        n += 1
    return n


def exact_interval(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """The exact (Clopper-Pearson) interval for a rate seen as ``k`` of ``n``: it covers the true
    rate with probability at least ``level`` (bisection on the binomial tail, no SciPy needed)."""
    if n < 1 or not 0 <= k <= n:
        raise ValueError(f"an interval needs 0 <= k <= n and n >= 1, got k={k}, n={n}")
    a = (1 - level) / 2

    def root(f: Any) -> float:  # f increasing in p: the p where it crosses zero
        lo, hi = 0.0, 1.0
        for _ in range(60):
            mid = (lo + hi) / 2
            lo, hi = (lo, mid) if f(mid) > 0 else (mid, hi)
        return (lo + hi) / 2

    lower = 0.0 if k == 0 else root(lambda p: binomial_tail(k, n, p) - a)
    upper = 1.0 if k == n else root(lambda p: a - (1 - binomial_tail(k + 1, n, p)))
    return lower, upper


@dataclass(frozen=True)
class RateEstimate:
    """A rate seen on envs the estimate's owner never learned from: ``flagged`` of ``n``.

    Attributes:
        flagged: how many were flagged.
        n: how many there were.
    """

    flagged: int
    n: int

    def __post_init__(self) -> None:
        for name in ("flagged", "n"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"{name} must be an int, got {value!r}")
        if self.n < 1 or not 0 <= self.flagged <= self.n:
            raise ValueError(f"a rate needs 0 <= flagged <= n and n >= 1, got {self.flagged}/{self.n}")

    @property
    def rate(self) -> float:
        return self.flagged / self.n

    def interval(self, level: float = 0.95) -> tuple[float, float]:
        """The exact (Clopper-Pearson) interval at ``level``."""
        return exact_interval(self.flagged, self.n, level)

    def __str__(self) -> str:
        lo, hi = self.interval()
        return f"{self.flagged}/{self.n} = {self.rate:.3f} (exact 95% CI {lo:.3f}-{hi:.3f})"


@dataclass(frozen=True)
class Calibration:
    """The probe statistics a calibrated verdict compares a test env's statistic with.

    Attributes:
        statistic: name of the test statistic.
        alpha: the false-positive rate the verdict holds.
        probe_statistics: the statistic on each in-distribution probe env.
        source: where the probes came from, one of :data:`PROBE_SOURCES`.
        delta: ``None``: the marginal guarantee (the false-positive rate is at most ``alpha`` on
            average over probe draws); a number in (0, 1): the training-conditional one (with
            probability at least ``1 - delta`` over the probes drawn, *this* calibration's rate is at
            most ``alpha``), by thresholding at :func:`conditional_threshold_rank`.
        held_out: this calibration's false-positive rate seen on in-distribution envs it was not
            calibrated on, when they were examined (``fit`` of a distribution draws them).
    """

    statistic: str
    alpha: float
    probe_statistics: tuple[float, ...]
    source: str
    delta: float | None = None
    held_out: RateEstimate | None = None

    def __post_init__(self) -> None:
        check_alpha(self.alpha)
        if self.source not in PROBE_SOURCES:
            raise ValueError(f"unknown probe source {self.source!r}; known: {PROBE_SOURCES}")
        check_probe_count(len(self.probe_statistics), self.alpha, "probe statistics")
        if self.delta is not None:
            conditional_threshold_rank(len(self.probe_statistics), self.alpha, self.delta)  # enough probes for it
        if any(math.isnan(s) for s in self.probe_statistics):
            raise ValueError("a probe statistic is NaN")

    @property
    def level(self) -> float:
        """The p-value at or below which a test env is flagged: ``alpha`` for the marginal
        guarantee; for the training-conditional one ``(n + 1 - j) / (n + 1)``, flagging exactly
        the statistics above the ``j``-th smallest probe (:func:`conditional_threshold_rank`)."""
        if self.delta is None:
            return self.alpha
        n = len(self.probe_statistics)
        return (n + 1 - conditional_threshold_rank(n, self.alpha, self.delta)) / (n + 1)

    @property
    def p_value_floor(self) -> float:
        """The smallest p-value :meth:`p_value` can give, ``1 / (n + 1)`` with ``n`` probes: that of
        a test env whose statistic is above every probe's. A p-value at the floor says "beyond all
        the probes", not how far beyond; more probes lower the floor."""
        return 1.0 / (len(self.probe_statistics) + 1)

    @property
    def threshold(self) -> float:
        """The statistic's value above which a test env is flagged (:meth:`is_ootd` is
        ``statistic > threshold``), in the statistic's own units: for the marginal guarantee
        :func:`threshold` at ``alpha``, for the training-conditional one the
        :func:`conditional_threshold_rank`-th smallest probe statistic."""
        return threshold(self.probe_statistics, self.alpha, "probe statistics", self.delta)

    def p_value(self, statistic: float) -> float:
        """The test env's conformal p-value: the share of the ``n + 1`` statistics (the probes' and
        the test env's) at or above the test env's, so in ``[p_value_floor, 1]``. The statistic's
        scale (higher = more OOTD, in the units of :attr:`statistic`) plays no part beyond its rank."""
        return p_value(statistic, self.probe_statistics)

    def is_ootd(self, statistic: float) -> bool:
        """The verdict: ``p <= level`` (``alpha`` unless training-conditional; what every
        calibrated active detector flags by)."""
        if self.delta is None:
            return self.p_value(statistic) <= self.alpha
        return not math.isnan(statistic) and statistic > self.threshold

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (infinite probe statistics as strings, which JSON lacks)."""
        out: dict[str, Any] = {"statistic": self.statistic, "alpha": self.alpha, "source": self.source,
                               "probe_statistics": [s if math.isfinite(s) else repr(s) for s in self.probe_statistics]}
        if self.delta is not None:
            out["delta"] = self.delta
        if self.held_out is not None:
            out["held_out"] = [self.held_out.flagged, self.held_out.n]
        return out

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
        delta, held_out = data.get("delta"), data.get("held_out")
        if delta is not None and (isinstance(delta, bool) or not isinstance(delta, (int, float))):
            raise ValueError(f"delta must be a number or absent, got {delta!r}")
        if held_out is not None and not (isinstance(held_out, (list, tuple)) and len(held_out) == 2):
            raise ValueError(f"held_out must be [flagged, n] or absent, got {held_out!r}")
        return cls(statistic, float(alpha), tuple(values), source, None if delta is None else float(delta),
                   None if held_out is None else RateEstimate(*held_out))
