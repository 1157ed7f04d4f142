"""What a GalilAI fit learns, as plain data and back, and the replay that checks it on load.

:class:`FittedGalilAI` is the fitted state; :func:`galilai_state` and :func:`fitted_from_state`
turn it (with the verdict's calibration) into a :class:`~galilai_detect.persistence.DetectorState`
and back, checking everything a state could get wrong; :func:`check_replay` rolls the learned
experiment out again on the training envs' copies and compares with what the fit recorded.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from galilai_detect.backends import BACKENDS, ExperimentBackend
from galilai_detect.conformal import Calibration
from galilai_detect.galilai.planner import CEMConfig, CEMResult, expand_plan
from galilai_detect.galilai.search import Experiment
from galilai_detect.galilai.statistics import resolve_statistic
from galilai_detect.galilai.views import Views
from galilai_detect.persistence import DetectorState, check_number, state_array, state_value

__all__ = ["FittedGalilAI", "REPLAY_RTOL", "REPLAY_ATOL", "galilai_state", "fitted_from_state",
           "calibration_from_state", "check_replay"]

#: How closely a replay of the learned experiment must reproduce the fit's trajectories
#: (:func:`check_replay`); the same simulator gives them bit for bit.
REPLAY_RTOL = 1e-6
REPLAY_ATOL = 1e-6

_ARRAYS = {"plan", "trajectories", "view_plans", "view_trajectories"}


@dataclass(frozen=True)
class FittedGalilAI:
    """What :meth:`GalilAIDetector.fit <galilai_detect.GalilAIDetector.fit>` learns.

    Attributes:
        backend: the experiment backend class the training envs run on.
        copies: the backend's black-box copies of the training envs, in the order given to ``fit``.
        experiment: the learned experiment and the training envs' trajectories under it.
        seed: the fit's seed (detections without a seed of their own derive theirs from it).
        views: more experiments, the first :data:`~galilai_detect.galilai.views.FIRST_PLANS` plans
            the search evaluated, and the training envs' trajectories under each (what the
            ``multi_experiment`` statistics compare).
    """

    backend: type[ExperimentBackend]
    copies: tuple[Any, ...]
    experiment: Experiment
    seed: int
    views: Views | None = None

    def signature(self) -> tuple:
        """What a test env's copy must share with the training envs' (spaces, sizes)."""
        return self.backend.signature(self.copies[0])


def galilai_state(fitted: FittedGalilAI, calibration: Calibration | None, params: dict[str, Any]) -> DetectorState:
    """The fitted state as plain data (the format of :mod:`galilai_detect.persistence`)."""
    exp = fitted.experiment
    meta = {"seed": fitted.seed, "hold": exp.hold, "reward": exp.reward, "labels": exp.labels.tolist(),
            "calibration": calibration.to_dict() if calibration is not None else None,
            "calibration_size": len(calibration.probe_statistics) if calibration is not None else None,
            "search": {"best_reward": exp.search.best_reward, "best_rewards": exp.search.best_rewards,
                       "mean_rewards": exp.search.mean_rewards}}
    arrays = {"plan": exp.plan, "trajectories": exp.trajectories}
    if fitted.views is not None:
        arrays.update(view_plans=fitted.views.plans, view_trajectories=fitted.views.trajectories)
    return DetectorState("galilai", params, meta, arrays, fitted.backend.name, fitted.copies)


def fitted_from_state(state: DetectorState, search: CEMConfig, n_threads: int | None) -> FittedGalilAI:
    """The fitted state of ``state`` (its backend known), checked against the search's parameters.

    Raises:
        ValueError: arrays whose shapes disagree with the number of copies or the search,
            non-finite trajectories or plans, labels other than 0 and 1; nothing is rolled out.
    """
    n = len(state.copies)
    if n < 2:
        raise ValueError(f"a GalilAI state needs the copies of its training envs (at least two), got {n}")
    backend_cls = BACKENDS[state.backend]
    with backend_cls(list(state.copies), n_threads) as backend:  # the copies agree in kind
        low, high = backend.action_bounds
    m = state.meta
    seed, hold = state_value(m, "seed", int), state_value(m, "hold", int)
    if seed < 0 or hold < 1:
        raise ValueError(f"seed must be non-negative and hold positive, got {seed} and {hold}")
    if search.hold is not None and hold != search.hold:
        raise ValueError(f"hold is {hold}, the search's parameters say {search.hold}")
    reward = check_number(state_value(m, "reward", float), "the experiment's reward")
    labels = state_value(m, "labels", list)
    n_traj = len(state.arrays["trajectories"]) if "trajectories" in state.arrays else n
    if len(labels) != n or n_traj != n:
        raise ValueError(f"the copies are of {n} training envs, the labels of {len(labels)} and the "
                         f"trajectories of {n_traj}")
    if any(isinstance(v, bool) or v not in (0, 1) for v in labels):
        raise ValueError(f"labels must be 0 or 1 (the cluster of each training env), got {labels!r}")
    s = state_value(m, "search", dict)
    curves = {k: state_value(s, k, list, "meta['search']") for k in ("best_rewards", "mean_rewards")}
    for k, values in curves.items():
        if len(values) != search.n_iterations:
            raise ValueError(f"search {k} has {len(values)} values, the search ran {search.n_iterations} iterations")
        for v in values:
            check_number(v, f"search {k}", finite=False)
    best_reward = check_number(state_value(s, "best_reward", float, "meta['search']"), "search best_reward",
                               finite=False)
    plan = state_array(state.arrays, "plan", (search.n_actions, len(low)))
    if not ((plan >= low) & (plan <= high)).all():
        raise ValueError("plan leaves the action bounds of the training envs")
    trajectories = state_array(state.arrays, "trajectories", (n, search.n_actions * hold, None))
    views = None
    if ("view_plans" in state.arrays) != ("view_trajectories" in state.arrays):
        raise ValueError("view_plans and view_trajectories come together")
    if "view_plans" in state.arrays:
        view_plans = state_array(state.arrays, "view_plans", (None, *plan.shape))
        if not ((view_plans >= low) & (view_plans <= high)).all():
            raise ValueError("view_plans leave the action bounds of the training envs")
        views = Views(view_plans, state_array(state.arrays, "view_trajectories",
                                              (len(view_plans), *trajectories.shape)))
    unexpected = set(state.arrays) - _ARRAYS
    if unexpected:
        raise ValueError(f"unexpected arrays {sorted(unexpected)}")
    exp = Experiment(plan, hold, reward, np.asarray(labels, dtype=np.int8), trajectories,
                     CEMResult(plan, best_reward, [float(v) for v in curves["best_rewards"]],
                               [float(v) for v in curves["mean_rewards"]]))
    return FittedGalilAI(backend_cls, tuple(state.copies), exp, seed, views)


def calibration_from_state(state: DetectorState, alpha: float) -> Calibration | None:
    """The stored calibration (``None``: none stored), checked against the detector's ``alpha``,
    the count stored beside it and, for a leave-one-out calibration, the number of training envs."""
    data = state.meta.get("calibration")
    if data is None:
        return None
    size = state_value(state.meta, "calibration_size", int)
    try:
        calibration = Calibration.from_dict(data)
        resolve_statistic(calibration.statistic)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"invalid calibration ({type(exc).__name__}: {exc})") from exc
    count = len(calibration.probe_statistics)
    if count != size:
        raise ValueError(f"the calibration holds {count} probe statistics, {size} were stored")
    n_train = len(state.copies)
    if calibration.source == "leave-one-out" and count != n_train:
        raise ValueError(f"a leave-one-out calibration holds one statistic per training env ({n_train}), got {count}")
    if calibration.alpha != alpha:
        raise ValueError(f"the calibration's alpha ({calibration.alpha}) is not the detector's ({alpha})")
    return calibration


def check_replay(fitted: FittedGalilAI, n_threads: int | None = None) -> None:
    """Replay the learned experiment on the fitted copies of the training envs and compare the
    trajectories with those the fit recorded (to ``rtol=REPLAY_RTOL``, ``atol=REPLAY_ATOL``).

    Raises:
        ValueError: naming the first training env whose trajectory differs.
    """
    exp = fitted.experiment
    with fitted.backend(list(fitted.copies), n_threads) as backend:
        replay = backend.rollout(expand_plan(exp.plan[None], exp.hold))
    for i, recorded in enumerate(exp.trajectories):
        obs = replay.obs[0, i]
        if not replay.valid[0, i]:
            why = "its simulation diverges under the learned experiment"
        elif obs.shape != recorded.shape:
            why = f"its trajectory has shape {obs.shape}, the fit's {recorded.shape}"
        elif not np.allclose(obs, recorded, rtol=REPLAY_RTOL, atol=REPLAY_ATOL):
            why = f"its trajectory differs from the fit's by up to {float(np.max(np.abs(obs - recorded))):.3g}"
        else:
            continue
        raise ValueError(f"training env #{i} is not the one the detector was fitted on: {why} (pass the fit's "
                         f"training envs, in its order)")
