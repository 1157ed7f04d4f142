"""The fit's views: more experiments than the learned one, for the ``multi_experiment`` statistics.

The views are the first :data:`FIRST_PLANS` plans the fit's search evaluated, rolled out once more
in the training envs. Those are drawn (nearly) uniformly over the action range, before the search
narrows on plans that separate the training envs: diverse experiments, and measured as better
views than the best plan of each iteration (``benchmarks/views_study.py``, ``bench_verdict.py``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from galilai_detect.backends import ExperimentBackend
from galilai_detect.detection import check_stable
from galilai_detect.galilai.planner import expand_plan
from galilai_detect.galilai.search import Experiment

__all__ = ["FIRST_PLANS", "Views", "fit_views"]

#: How many of the fit's search's first plans are its views (a 20-plan search's first two iterations).
FIRST_PLANS = 40


@dataclass(frozen=True)
class Views:
    """Several experiments and the training envs' outcomes under each.

    Attributes:
        plans: ``(views, n_actions, action_dim)``; the first :data:`FIRST_PLANS` plans of the fit's
            search, those under which some training env went unstable left out.
        trajectories: ``(views, n_train, frames, obs_dim)`` the training envs under each.
    """

    plans: np.ndarray
    trajectories: np.ndarray


def fit_views(backend_cls: type[ExperimentBackend], copies: list[Any], experiment: Experiment,
              train_envs: Sequence[gym.Env], n_threads: int | None = None, required: str | None = None) -> Views | None:
    """The views of a fit whose search gave ``experiment``, rolled out in the training envs' ``copies``.

    Plans under which some training env diverged are left out; ``None`` when that is all of them,
    unless ``required`` (the name of the statistic that needs them) is given: then a
    ``ValueError`` names the training env that diverged most.
    """
    plans = experiment.evaluated_plans[:FIRST_PLANS]
    with backend_cls(copies, n_threads) as backend:
        traj = backend.rollout(expand_plan(plans, experiment.hold))
    stable = traj.valid.all(axis=1)
    if not stable.any():
        if required is not None:
            check_stable(traj.valid, train_envs, "training env",
                         f"the search's first {len(plans)} plans, which the {required!r} statistic "
                         "compares under and none of which kept every training env stable")
        return None
    return Views(plans[stable], traj.obs[stable])
