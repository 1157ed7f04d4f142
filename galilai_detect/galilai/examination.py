"""Examining an env: everything a detection computes before its verdict.

:class:`Examiner` holds the detection's settings (distance, belief rule, the second search) and
examines a backend copy of an env against a fit: the learned experiment and the views in one
batched rollout, the belief set of training envs nearest the env under it, then (when the
statistic needs it) the second search on the belief set plus the env. The result is the
:class:`~galilai_detect.galilai.statistics.Examination` every statistic is a function of.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from galilai_detect.galilai.belief import belief_set
from galilai_detect.galilai.distances import DistanceFn
from galilai_detect.galilai.planner import CEMConfig, expand_plan
from galilai_detect.galilai.search import run_search
from galilai_detect.galilai.state import FittedGalilAI
from galilai_detect.galilai.statistics import Examination
from galilai_detect.galilai.verification import VERIFY_SEARCH, verify as active_verification
from galilai_detect.seeding import Stream, make_rng

__all__ = ["Examiner"]


@dataclass(frozen=True)
class Examiner:
    """How a fitted GalilAI detector examines an env.

    Attributes:
        distance_fn: the trajectory distance.
        belief: the belief-set rule (:data:`~galilai_detect.galilai.belief.BELIEF_RULES`).
        k: the belief set's size for ``"knn"`` (an upper bound: with fewer training envs it holds them all).
        epsilon: the radius for ``"epsilon"``.
        search: the second search's CEM parameters.
        n_threads: workers of the experiment backend.
        progress: show the second search's progress bar.
        verify_search: the active verification's CEM parameters.
    """

    distance_fn: DistanceFn
    belief: str
    k: int
    epsilon: float | None
    search: CEMConfig
    n_threads: int | None
    progress: bool
    verify_search: CEMConfig = VERIFY_SEARCH

    def examine(self, fitted: FittedGalilAI, test_copy: Any, seed: int, exclude: int | None = None,
                second_search: bool = True, verify: bool = False) -> Examination | None:
        """The examination of ``test_copy`` (a copy of ``fitted.backend``), the second search seeded
        from ``seed``'s detection stream; ``exclude``: leave that training env out (leave-one-out
        calibration); ``verify``: run the active verification (seeded from ``seed``'s verification
        stream; needs the fit's views). ``None``: the experiment made the env's simulation diverge."""
        cls, exp = fitted.backend, fitted.experiment
        keep = np.array([i for i in range(len(fitted.copies)) if i != exclude])
        views = fitted.views
        plans = exp.plan[None] if views is None else np.concatenate([exp.plan[None], views.plans])
        with cls([test_copy], self.n_threads) as backend:  # the experiment and the views in one batch
            outcome = backend.rollout(expand_plan(plans, exp.hold))
        if not outcome.valid[0].all():
            return None
        train = exp.trajectories[keep]
        distances = self.distance_fn(np.concatenate([train, outcome.obs[0]])[None])[0]
        to_test = distances[-1, :-1]
        belief = belief_set(to_test, exp.labels[keep], self.belief, min(self.k, len(to_test)), self.epsilon)
        view_train = view_test = None
        if views is not None:
            view_train = views.trajectories[:, keep]
            view_test = np.where(outcome.valid[1:, 0, None, None], outcome.obs[1:, 0], np.nan)  # NaN: diverged
        verification = None
        if verify:
            if views is None or view_train is None or view_test is None:
                raise ValueError("the active verification starts from the fit's views, which this fit has none of")
            verification = active_verification(cls, [fitted.copies[i] for i in keep], test_copy, views.plans,
                                               view_train, view_test, exp.hold, self.verify_search,
                                               make_rng(seed, Stream.VERIFY), self.n_threads)
            verification = replace(verification, neighbours=keep[verification.neighbours])
        first = {"train_trajectories": train, "test_trajectory": outcome.obs[0, 0], "distances": distances,
                 "view_train": view_train, "view_test": view_test, "verification": verification}
        if not second_search:
            n = len(belief) + 1
            return Examination(belief=keep[belief], isolation=np.empty((0, n)), labels=np.empty((0, n), dtype=np.int8),
                               rewards=np.empty(0), plans=np.empty((0, *exp.plan.shape)), **first)
        copies = [fitted.copies[i] for i in keep[belief]] + [test_copy]
        second = run_search(cls, copies, exp.hold, self.search, make_rng(seed, Stream.DETECT), self.distance_fn,
                            n_threads=self.n_threads, desc="GalilAI detect" if self.progress else None, isolate=True)
        assert second.isolation is not None and second.plan_labels is not None
        assert second.search.rewards is not None
        return Examination(belief=keep[belief], isolation=second.isolation, labels=second.plan_labels,
                           rewards=second.search.rewards.ravel(), plans=second.evaluated_plans, **first)
