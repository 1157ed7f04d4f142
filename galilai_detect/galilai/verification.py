"""GalilAI's active verification, calibrated: experiment until the shift shows.

At detection, a CEM search in the test env's copy and in the copies of its nearest training envs
looks for the experiment under which the test env departs most from what those training envs
predict. The objective, an experiment's *departure*, is the test trajectory's residual from the
segment between its two nearest training trajectories, over how well those two training envs are
themselves interpolated by their own nearest others (leave one out), in logarithms: where the seen
factor changes the outcome fast, in-distribution envs interpolate badly too, and the ratio asks
for a departure beyond that local spread. The search starts from the fit's views (the first plans
of its curiosity search), narrowed on those under which the test env departs most.

The verdict's statistic is the largest departure found. It is calibrated like every other one:
each probe goes through the same search, with its own seed, so the conformal guarantee holds for
the whole procedure, search included.

| stage | rollouts | what it reads |
|---|---|---|
| views | `views` in the test env (shared with the views statistics) | the fit's training trajectories under the views |
| search | `n_iterations x n_plans x (neighbours + 1)` | fresh rollouts of the test env and its nearest training envs |
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from galilai_detect.backends import ExperimentBackend
from galilai_detect.galilai.planner import CEMConfig, cem_search, expand_plan

__all__ = ["VERIFY_SEARCH", "NEIGHBOURS", "Verification", "departure", "departures", "nearest_by_views",
           "segment_residual", "verify"]

#: The active verification's search: short, because it starts where the views say the test env
#: departs most rather than from the whole action range.
VERIFY_SEARCH = CEMConfig(n_plans=20, n_iterations=3)
#: Training envs the search rolls out beside the test env: its nearest under the views (the two a
#: departure interpolates from need two more each to be interpolated themselves).
NEIGHBOURS = 5

_TINY = 1e-12


@dataclass(frozen=True)
class Verification:
    """What the active verification found.

    Attributes:
        plans: ``(plans, n_actions, action_dim)`` the plans it evaluated, in order.
        departures: ``(plans,)`` the test env's departure under each (``+inf``: it diverged where
            no training env did; ``-inf``: a training env diverged, no evidence).
        neighbours: indices of the training envs it compared with.
    """

    plans: np.ndarray
    departures: np.ndarray
    neighbours: np.ndarray


def _standardize(train: np.ndarray, test: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flattened trajectories, each observation dimension over its spread among the training envs.

    A dimension the training envs hardly vary in is kept, its spread floored at a thousandth of
    the widest one's: a test env that moves it is departing in a way no training env does.
    """
    mean, std = train.mean(axis=(0, 1)), train.std(axis=(0, 1))
    std = np.maximum(std, 1e-3 * std.max() + 1e-12)
    return ((train - mean) / std).reshape(len(train), -1), ((test - mean) / std).ravel()


def segment_residual(z: np.ndarray, point: np.ndarray, candidates: np.ndarray) -> tuple[float, int, int]:
    """Distance from ``point`` to the segment joining its two nearest ``candidates``, over the
    segment's length; and those two."""
    near = candidates[np.argsort(np.linalg.norm(z[candidates] - point, axis=1), kind="stable")[:2]]
    a, b = z[near[0]], z[near[1]]
    ab = b - a
    length2 = max(float(ab @ ab), _TINY)
    lam = float(np.clip((point - a) @ ab / length2, 0.0, 1.0))
    return float(np.linalg.norm(point - (a + lam * ab)) / np.sqrt(length2)), int(near[0]), int(near[1])


def departure(train: np.ndarray, test: np.ndarray) -> float:
    """How far the test trajectory departs from the training envs' under one experiment.

    ``train``: ``(n_train, frames, obs_dim)``, at least three; ``test``: ``(frames, obs_dim)``.
    The log of the test env's interpolation residual (standardised per observation dimension
    over the training envs) over the larger leave-one-out residual of the two training envs it
    is interpolated from. ``+inf`` when the test trajectory is not finite.
    """
    if not np.isfinite(test).all():
        return float("inf")
    z, t = _standardize(train, test)
    everyone = np.arange(len(z))
    residual, a, b = segment_residual(z, t, everyone)
    if len(z) < 3:  # no training env can be interpolated from two others
        return float(np.log(residual + _TINY))
    local = max(segment_residual(z, z[j], everyone[everyone != j])[0] for j in (a, b))
    return float(np.log(residual + _TINY) - np.log(local + _TINY))


def departures(train: np.ndarray, test: np.ndarray, train_valid: np.ndarray | None = None) -> np.ndarray:
    """:func:`departure` under each of several experiments: ``train`` ``(plans, n_train, frames,
    obs_dim)``, ``test`` ``(plans, frames, obs_dim)``; ``-inf`` where ``train_valid`` (``(plans,
    n_train)``) says a training env diverged."""
    out = np.array([departure(tr, te) for tr, te in zip(train, test, strict=True)])
    if train_valid is not None:
        out[~train_valid.all(axis=1)] = -np.inf
    return out


def nearest_by_views(view_train: np.ndarray, view_test: np.ndarray, k: int) -> np.ndarray:
    """The ``k`` training envs nearest the test env over the views (the sum over views of the
    standardised distance; views under which the test env diverged left out), nearest first."""
    total = np.zeros(view_train.shape[1])
    for train, test in zip(view_train, view_test, strict=True):
        if np.isfinite(test).all():
            z, t = _standardize(train, test)
            total += np.linalg.norm(z - t, axis=1)
    return np.argsort(total, kind="stable")[: min(k, len(total))]


def verify(backend_cls: type[ExperimentBackend], train_copies: list[Any], test_copy: Any, view_plans: np.ndarray,
           view_train: np.ndarray, view_test: np.ndarray, hold: int, config: CEMConfig, rng: np.random.Generator,
           n_threads: int | None = None, neighbours: int = NEIGHBOURS) -> Verification:
    """The active verification of a test env (its ``test_copy``) against the training envs.

    ``view_plans``/``view_train``/``view_test``: the fit's views and the trajectories under them
    (the test env's NaN where it diverged). The search rolls out the test env and its
    ``neighbours`` nearest training envs (over the views) under every plan; its first sampling box
    is fitted to the views under which the test env departs most.
    """
    near = nearest_by_views(view_train, view_test, neighbours)
    view_departures = departures(view_train[:, near], view_test)
    order = np.argsort(-view_departures, kind="stable")
    start = view_plans[order[: config.n_elites]]
    found: list[np.ndarray] = []
    with backend_cls([train_copies[i] for i in near] + [test_copy], n_threads) as backend:
        low, high = backend.action_bounds

        def evaluate(plans: np.ndarray) -> np.ndarray:
            traj = backend.rollout(expand_plan(plans, hold))
            test = np.where(traj.valid[:, -1, None, None], traj.obs[:, -1], np.nan)
            d = departures(traj.obs[:, :-1], test, traj.valid[:, :-1])
            found.append(d)
            return d

        result = cem_search(evaluate, low, high, config, rng, start=start)
    assert result.plans is not None
    plans = np.concatenate([view_plans, result.plans.reshape(-1, *result.plans.shape[2:])])
    return Verification(plans, np.concatenate([view_departures, *found]), near)
