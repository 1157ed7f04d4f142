"""Test statistics of a detection: how strongly the evidence says the test env is OOTD.

Each statistic is a pure function of what a detection computed (:class:`Examination`), higher
meaning more OOTD. The paper's verdict looks only at the second search's best bipartition; a
calibrated verdict compares one of these statistics with its values on in-distribution probe envs
(:mod:`galilai_detect.conformal`), so it only needs them to rank OOTD envs above in-distribution
ones, not to be on any particular scale.

| statistic | from | what it measures |
|---|---|---|
| `isolation` | second search | the best reward, over all plans, of the bipartition {test env} vs the belief set (0.1's score) |
| `isolation_margin` | second search | the same, minus the best reward of isolating any belief-set training env under the same plan |
| `nearest_ratio` | learned experiment | distance to the nearest training env, over that env's distance to its own nearest neighbour |
| `interpolation` | learned experiment | distance to the segment between the two nearest training trajectories, over the segment's length |
| `local_interpolation` | learned experiment | `interpolation` over the same measure for those two training envs, each left out of the rest |
| `multi_experiment` | the fit's search's first 40 plans | `interpolation` and `nearest_ratio` under each, the mean of their logarithms |
| `multi_experiment_median` | the same | the same, the median over experiments: robust to a few outlying ones |
| `local_views` | the same | each experiment's `local_interpolation` (its departure, :mod:`~galilai_detect.galilai.verification`), the mean of their logarithms |
| `local_views_iqm` | the same | the same departures, their interquartile mean: robust to a quarter of the views jumping either way |
| `local_views_median` | the same | the same departures, their median |
| `active` | the active verification | the largest departure over the views and a search for the experiment under which the test env departs most |
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from galilai_detect.galilai.verification import Verification, departures
from galilai_detect.galilai.verification import segment_residual as _segment_residual

__all__ = ["Examination", "Statistic", "STATISTICS", "StatisticFn", "isolation", "isolation_margin",
           "nearest_ratio", "interpolation", "local_interpolation", "multi_experiment", "multi_experiment_median",
           "local_views", "local_views_iqm", "local_views_median", "interquartile_mean", "active", "view_terms", "statistic_entry", "resolve_statistic", "available"]

_TINY = 1e-12


@dataclass(frozen=True)
class Examination:
    """What one detection computed, before any verdict.

    Attributes:
        train_trajectories: ``(n_train, frames, obs_dim)`` the training envs under the learned experiment.
        test_trajectory: ``(frames, obs_dim)`` the test env under it.
        distances: ``(n_train + 1, n_train + 1)`` pairwise distances under it, the test env last.
        belief: indices of the belief-set training envs, nearest first.
        isolation: ``(plans, len(belief) + 1)`` for every plan of the second search, the reward of
            isolating each env of (belief set, test env); ``-inf`` for unstable plans. No rows
            when the second search was skipped (a first-stage statistic needs none).
        labels: ``(plans, len(belief) + 1)`` every plan's best bipartition.
        rewards: ``(plans,)`` every plan's curiosity reward, in evaluation order.
        plans: ``(plans, n_actions, action_dim)`` the second search's plans, in evaluation order.
        view_train: ``(views, n_train, frames, obs_dim)`` the training envs under the fit's further
            experiments (see :class:`~galilai_detect.galilai.views.Views`), or ``None``.
        view_test: ``(views, frames, obs_dim)`` the test env under them (NaN where it diverged).
        verification: the active verification's search and departures, or ``None`` when it did not run.
    """

    train_trajectories: np.ndarray
    test_trajectory: np.ndarray
    distances: np.ndarray
    belief: np.ndarray
    isolation: np.ndarray
    labels: np.ndarray
    rewards: np.ndarray
    plans: np.ndarray
    view_train: np.ndarray | None = None
    view_test: np.ndarray | None = None
    verification: Verification | None = None

    @property
    def searched(self) -> bool:
        """Whether the second search ran."""
        return len(self.rewards) > 0

    @property
    def best(self) -> int:
        """Index of the second search's best plan (the first maximum, as the search picks it)."""
        return int(np.argmax(self.rewards))


StatisticFn = Callable[[Examination], float]


def isolation(ex: Examination) -> float:
    """The best reward of isolating the test env from the belief set, over the second search."""
    return float(np.max(ex.isolation[:, -1]))


def isolation_margin(ex: Examination) -> float:
    """Isolating the test env against isolating a belief-set training env, under the same plans.

    An in-distribution test env lies among its belief set, so some training env there is as easy
    to single out as it is; an OOTD one stands apart. The null comes from the same rollouts.
    """
    iso = ex.isolation
    margin = iso[:, -1] - iso[:, :-1].max(axis=1)
    margin = margin[np.isfinite(iso).all(axis=1)]
    return float(margin.max()) if margin.size else float("inf")


def _nearest_spacing(train: np.ndarray) -> np.ndarray:
    """Each training env's distance to its nearest other training env."""
    d = train.copy()
    np.fill_diagonal(d, np.inf)
    return d.min(axis=1)


def nearest_ratio(ex: Examination) -> float:
    """Distance to the nearest training env relative to the training envs' local spacing there."""
    to_test, train = ex.distances[-1, :-1], ex.distances[:-1, :-1]
    nearest = int(np.argmin(to_test))
    return float(to_test[nearest] / max(_nearest_spacing(train)[nearest], _TINY))


def _standardize(train: np.ndarray, test: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flattened trajectories, each observation dimension standardised over the training envs."""
    mean, std = train.mean(axis=(0, 1)), train.std(axis=(0, 1))
    keep = std > 1e-8
    z = (train[..., keep] - mean[keep]) / std[keep]
    return z.reshape(len(z), -1), ((test[..., keep] - mean[keep]) / std[keep]).ravel()


def _standardized(ex: Examination) -> tuple[np.ndarray, np.ndarray]:
    return _standardize(ex.train_trajectories, ex.test_trajectory)


def interpolation(ex: Examination) -> float:
    """How far the test trajectory lies from the segment joining its two nearest training ones.

    Trajectories are standardised per observation dimension over the training envs, so every
    dimension counts alike; the residual is divided by the segment's length, so dense and
    sparse regions of the seen range compare alike. Between two neighbouring training values an
    in-distribution env's trajectory lies near that segment; a shift in another factor moves it off.
    """
    z, t = _standardized(ex)
    return _segment_residual(z, t, np.arange(len(z)))[0]


def local_interpolation(ex: Examination) -> float:
    """:func:`interpolation` relative to how well the training envs there interpolate each other.

    Where the seen factor changes the outcome fast (a light robot), even in-distribution
    trajectories lie far from the segments between training envs. Each of the two training envs
    nearest the test env is interpolated from its own two nearest others (leave one out); the
    test env's residual is divided by the larger of theirs, so a global threshold fits the
    whole seen range.
    """
    z, t = _standardized(ex)
    everyone = np.arange(len(z))
    residual, a, b = _segment_residual(z, t, everyone)
    if len(z) < 3:  # no training env can be interpolated from two others
        return residual
    local = max(_segment_residual(z, z[j], everyone[everyone != j])[0] for j in (a, b))
    return residual / max(local, _TINY)


def view_terms(ex: Examination) -> np.ndarray:
    """Per view (the fit's further experiments), the test env's log interpolation residual and log
    nearest-neighbour ratio: shape ``(views, 2)``; all ``+inf`` when the test env diverges under a
    view no training env diverged under."""
    view_train, view_test = _require_views(ex)
    terms = []
    for train, test in zip(view_train, view_test, strict=True):
        if not np.isfinite(test).all():
            return np.full((len(ex.view_train), 2), np.inf)
        z, t = _standardize(train, test)
        everyone = np.arange(len(z))
        residual = _segment_residual(z, t, everyone)[0]
        to_test = np.linalg.norm(z - t, axis=1)
        nearest = int(np.argmin(to_test))
        spacing = np.delete(np.linalg.norm(z - z[nearest], axis=1), nearest).min()
        terms += [np.log(residual + _TINY), np.log(to_test[nearest] / max(spacing, _TINY) + _TINY)]
    return np.array(terms).reshape(-1, 2)


def multi_experiment(ex: Examination) -> float:
    """Interpolation residual and nearest-neighbour ratio, in agreement over many experiments.

    Under each of the fit's further experiments (the first 40 plans its search evaluated, drawn
    nearly uniformly over the action range: diverse experiments), the test trajectory's residual from
    the segment between its two nearest training trajectories (over the segment's length) and its
    distance to the nearest (over that env's own nearest-neighbour distance); the statistic is the
    mean of their logarithms over experiments and the two measures (:func:`view_terms`). One
    experiment's outcome can be far from the training envs' by chance where the seen factor's effect
    is strongly non-linear; a shift in an unseen factor moves the outcome off under most of them.
    Infinite when the test env diverges under an experiment no training env diverged under.
    """
    return _mean_over_views(view_terms(ex))


def multi_experiment_median(ex: Examination) -> float:
    """:func:`multi_experiment` with the median over views instead of the mean.

    Robust to a few views whose outcome jumps for an in-distribution env (a contact that starts or
    ends between neighbouring training envs): such probes no longer set the threshold above every
    shift, while a shift that moves most views' outcomes moves the median as much as the mean.
    """
    return _median_over_views(view_terms(ex))


def _require_views(ex: Examination) -> tuple[np.ndarray, np.ndarray]:
    if ex.view_train is None or ex.view_test is None or len(ex.view_train) == 0:
        raise ValueError("the views statistics need the fit's views (a detector fitted by 0.1 has none)")
    return ex.view_train, ex.view_test


def local_views(ex: Examination) -> float:
    """The test env's departure (:func:`~galilai_detect.galilai.verification.departure`: the
    interpolation residual over the local leave-one-out residual of the training envs it is
    interpolated from) under each of the fit's views, the mean over views. The views alone,
    normalised by the local spread of the training envs; ``+inf`` when the test env diverges under
    a view no training env diverged under."""
    return _mean_departure(_view_departures(ex))


def _view_departures(ex: Examination) -> np.ndarray:
    train, test = _require_views(ex)
    return departures(train, test)


def _mean_departure(d: np.ndarray) -> float:
    return float(np.mean(d))


def interquartile_mean(values: np.ndarray) -> float:
    """The mean of the values between the lower and upper quartile (a quarter dropped on each side,
    rounded down; all of them when fewer than four); ``+inf`` if any value is ``+inf`` (a
    divergence is evidence, never trimmed away)."""
    values = np.sort(np.asarray(values, dtype=np.float64).ravel())
    if np.isposinf(values).any():
        return float("inf")
    cut = len(values) // 4
    return float(values[cut:len(values) - cut].mean())


def local_views_iqm(ex: Examination) -> float:
    """:func:`local_views` with the interquartile mean over views instead of the mean.

    A view can make an in-distribution env's departure jump either way: where no training env
    touches an object that the env does touch (a contact between neighbouring training values),
    or where the training envs' outcomes coincide and their leave-one-out residual is numerical
    noise. A few such views set a mean's threshold above every shift (TriFinger's perception
    pane on MuJoCo); the interquartile mean ignores a quarter of the views on each side and still
    averages the half in between, where a shift that moves most views shows.
    """
    return interquartile_mean(_view_departures(ex))


def local_views_median(ex: Examination) -> float:
    """:func:`local_views` with the median over views: the most robust, the least efficient."""
    return _median_departure(_view_departures(ex))


def _median_departure(d: np.ndarray) -> float:
    return float("inf") if np.isposinf(d).any() else float(np.median(d))


def active(ex: Examination) -> float:
    """The largest departure the active verification found: GalilAI's second search with a stated
    rate (:mod:`~galilai_detect.galilai.verification`)."""
    if ex.verification is None:
        raise ValueError("the 'active' statistic needs the active verification (examine(..., verify=True))")
    return float(np.max(ex.verification.departures))


def _mean_over_views(terms: np.ndarray) -> float:
    return float(np.mean(terms.ravel()))  # the same order of summation as 0.2's


def _median_over_views(terms: np.ndarray) -> float:
    return float(np.median(terms.mean(axis=1)))


@dataclass(frozen=True)
class Statistic:
    """One entry of the catalogue: a statistic and what computing it needs.

    Calling the entry computes the statistic. ``second_search``: it reads the second search (a
    detection or a probe that uses it searches again on the belief set, seconds instead of one
    rollout); ``views``: it compares under the fit's views, as a reduction (``reduce``) of the
    per-view terms (:func:`view_terms`), which :func:`available` computes once for all of them;
    ``over_departures``: it is a reduction of the test env's departure under each view, which
    :func:`available` also computes once; ``reads_views``: it reads the views otherwise; ``verify``: it reads the active verification
    (:mod:`~galilai_detect.galilai.verification`), a search at every detection and probe.
    """

    name: str
    fn: StatisticFn
    second_search: bool = False
    reduce: Callable[[np.ndarray], float] | None = None
    over_departures: Callable[[np.ndarray], float] | None = None
    reads_views: bool = False
    verify: bool = False

    @property
    def views(self) -> bool:
        """Whether the statistic compares under the fit's views."""
        return self.reduce is not None or self.over_departures is not None or self.reads_views or self.verify

    def __call__(self, ex: Examination) -> float:
        return self.fn(ex)

    def applies(self, ex: Examination) -> bool:
        """Whether ``ex`` holds what the statistic needs (the second search; the views)."""
        return ((ex.searched or not self.second_search) and (not self.views or ex.view_train is not None)
                and (ex.verification is not None or not self.verify))


def _catalogue(*entries: Statistic) -> dict[str, Statistic]:
    return {entry.name: entry for entry in entries}


#: By name: what ``GalilAIDetector(statistic=...)`` accepts; each entry says what it needs.
STATISTICS: dict[str, Statistic] = _catalogue(
    Statistic("isolation", isolation, second_search=True),
    Statistic("isolation_margin", isolation_margin, second_search=True),
    Statistic("nearest_ratio", nearest_ratio),
    Statistic("interpolation", interpolation),
    Statistic("local_interpolation", local_interpolation),
    Statistic("multi_experiment", multi_experiment, reduce=_mean_over_views),
    Statistic("multi_experiment_median", multi_experiment_median, reduce=_median_over_views),
    Statistic("local_views", local_views, over_departures=_mean_departure),
    Statistic("local_views_iqm", local_views_iqm, over_departures=interquartile_mean),
    Statistic("local_views_median", local_views_median, over_departures=_median_departure),
    Statistic("active", active, verify=True),
)


def statistic_entry(name: str) -> Statistic:
    """The catalogue's entry called ``name``; ``ValueError`` naming the known ones otherwise."""
    if not isinstance(name, str) or name not in STATISTICS:
        raise ValueError(f"unknown statistic {name!r}; known: {sorted(STATISTICS)}")
    return STATISTICS[name]


def resolve_statistic(name: str) -> StatisticFn:
    """The statistic called ``name`` (its function); ``ValueError`` naming the known ones otherwise."""
    return statistic_entry(name).fn


def available(ex: Examination) -> dict[str, float]:
    """Every statistic the examination can give (:meth:`Statistic.applies`), in catalogue order;
    the views' terms and departures, the costliest parts, are computed once for every statistic
    that uses them."""
    entries = [entry for entry in STATISTICS.values() if entry.applies(ex)]
    terms = view_terms(ex) if any(entry.reduce is not None for entry in entries) else None
    deps = _view_departures(ex) if any(entry.over_departures is not None for entry in entries) else None
    out = {}
    for entry in entries:
        if entry.reduce is not None and terms is not None:
            out[entry.name] = entry.reduce(terms)
        elif entry.over_departures is not None and deps is not None:
            out[entry.name] = entry.over_departures(deps)
        else:
            out[entry.name] = entry(ex)
    return out
