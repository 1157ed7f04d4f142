"""The search over a set of envs: the experiment whose outcomes cluster them best.

:func:`learn_experiment` is the fit's first search (causal curiosity): CEM over piecewise-constant
action sequences, each scored by the curiosity reward of the best bipartition of the envs'
trajectories. The PNN baseline runs the same function with the same seed, so both detectors see
the same experiments. :func:`run_search` is the search itself, which a detection also runs on the
belief set plus the test env (keeping every plan's isolation rewards).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from galilai_detect.backends import ExperimentBackend, Trajectories, backend_for
from galilai_detect.detection import check_stable, describe_env
from galilai_detect.galilai.curiosity import Clustering, best_bipartitions, bipartition_rewards, isolation_masks
from galilai_detect.galilai.distances import DistanceFn, resolve_distance
from galilai_detect.galilai.planner import CEMConfig, CEMResult, cem_search, expand_plan
from galilai_detect.seeding import Stream, make_rng

__all__ = ["Experiment", "RolloutCallback", "DEFAULT_HOLD", "search_config", "training_copies", "experiment_hold",
           "learn_experiment", "run_search"]

#: Frames an action is held unless the env says otherwise (the paper's MuJoCo protocol).
DEFAULT_HOLD = 10

#: Called with every batch of rollouts the first search evaluates, in order.
RolloutCallback = Callable[[Trajectories], None]


@dataclass
class Experiment:
    """The outcome of one search over a set of envs.

    Attributes:
        plan: ``(n_actions, action_dim)`` best piecewise-constant action sequence.
        hold: frames each action is held.
        reward: its curiosity reward.
        labels: ``(envs,)`` its best bipartition.
        trajectories: ``(envs, frames, obs_dim)`` observations under it.
        search: the CEM record.
        isolation: ``(plans, envs)`` for every evaluated plan, the reward of isolating each env
            (detection only).
        plan_labels: ``(plans, envs)`` every evaluated plan's best bipartition (detection only).
        stable: ``(plans, envs)`` whether each env ran stably under each evaluated plan (not saved).
    """

    plan: np.ndarray
    hold: int
    reward: float
    labels: np.ndarray
    trajectories: np.ndarray
    search: CEMResult
    isolation: np.ndarray | None = None
    plan_labels: np.ndarray | None = None
    stable: np.ndarray | None = None

    @property
    def actions(self) -> np.ndarray:
        """Per-frame actions ``(n_actions * hold, action_dim)``."""
        return expand_plan(self.plan, self.hold)

    @property
    def evaluated_plans(self) -> np.ndarray:
        """``(plans, n_actions, action_dim)`` every plan the search evaluated, in evaluation order."""
        plans = self.search.plans
        assert plans is not None, "a search's record holds its plans"
        return plans.reshape(-1, *plans.shape[2:])


def search_config(value: CEMConfig | Mapping[str, Any] | None, name: str = "search") -> CEMConfig | None:
    """``value`` as a :class:`CEMConfig` (``None`` kept); ``ValueError`` naming the fields otherwise."""
    if value is None or isinstance(value, CEMConfig):
        return value
    if not isinstance(value, Mapping):
        raise ValueError(f"{name} must be a CEMConfig or a dict of its fields, got {type(value).__name__}")
    unknown = sorted(map(str, set(value) - set(CEMConfig.__dataclass_fields__)))
    if unknown:
        raise ValueError(f"{name} has unknown field(s) {unknown}; CEMConfig's fields: "
                         f"{list(CEMConfig.__dataclass_fields__)}")
    return CEMConfig(**value)


def training_copies(train_envs: Sequence[gym.Env],
                    backend: str | None = None) -> tuple[type[ExperimentBackend], list[Any]]:
    """The backend that runs ``train_envs`` (``backend`` forces one) and its copies of them.

    Raises:
        ValueError: fewer than two envs, or envs of different kinds (before any rollout).
    """
    if len(train_envs) < 2:
        raise ValueError(f"fit needs at least two training envs, got {len(train_envs)}")
    backend_cls = backend_for(train_envs[0], backend)
    for i, env in enumerate(train_envs[1:], start=1):
        if not backend_cls.supports(env):
            raise ValueError(f"training env #{i} ({type(env.unwrapped).__name__}) differs in kind from #0")
    return backend_cls, [backend_cls.copy_env(env) for env in train_envs]


def experiment_hold(config: CEMConfig, env: gym.Env) -> int:
    """Frames each action of a plan is held: the search's ``hold``, else the env's own, else :data:`DEFAULT_HOLD`."""
    return config.hold or int(getattr(env.unwrapped, "experiment_hold", DEFAULT_HOLD))


def learn_experiment(backend_cls: type[ExperimentBackend], copies: list[Any], train_envs: Sequence[gym.Env],
                     config: CEMConfig, seed: int, *, distance: str | DistanceFn = "standardized",
                     n_threads: int | None = None, progress: bool = True,
                     on_rollout: RolloutCallback | None = None) -> Experiment:
    """The fit's first search over the training envs' ``copies`` (of :func:`training_copies`).

    Seeded from ``seed``'s fit stream; ``on_rollout`` gets the
    :class:`~galilai_detect.backends.Trajectories` of every batch of plans evaluated, in order
    (the plans are ``experiment.evaluated_plans``): the PNN baseline trains on them.

    Raises:
        ValueError: naming a training env that diverged under every experiment the search tried
            (a plan that makes some env diverge is only scored worst).
    """
    hold = experiment_hold(config, train_envs[0])
    experiment = run_search(backend_cls, copies, hold, config, make_rng(seed, Stream.FIT), resolve_distance(distance),
                            n_threads=n_threads, desc="GalilAI fit" if progress else None, on_rollout=on_rollout)
    _check_learned(experiment, train_envs)
    return experiment


def _check_learned(experiment: Experiment, train_envs: Sequence[gym.Env]) -> None:
    """``ValueError`` naming a training env unless the learned experiment ran stably in all.

    A plan under which some training env diverges scores ``-inf``, so the search moves away
    from it; the search has failed only when every plan it tried made some env diverge.
    """
    if np.isfinite(experiment.reward):
        return
    assert experiment.stable is not None
    check_stable(experiment.stable, train_envs, "training env",
                 "the search's experiments, none of which kept every training env stable")
    # Every rollout stable but the distances between them infinite: trajectories too large.
    size = np.abs(experiment.trajectories).max(axis=(1, 2))
    i = int(np.argmax(size))
    raise ValueError(f"{describe_env(train_envs[i], i)} produced observations too large to compare (up to "
                     f"{size[i]:.3g}) under every experiment the search tried: its simulation is unstable")


def run_search(backend_cls: type[ExperimentBackend], copies: list[Any], hold: int, config: CEMConfig,
               rng: np.random.Generator, distance_fn: DistanceFn, *, n_threads: int | None = None,
               desc: str | None = None, isolate: bool = False,
               on_rollout: RolloutCallback | None = None) -> Experiment:
    """CEM over the envs of ``copies``: the plan whose outcomes cluster them best.

    ``desc``: a progress bar's label (``None``: no bar); ``isolate``: also keep, for every plan,
    the reward of isolating each env and the best bipartition (what a detection's statistics read).
    """
    n = len(copies)
    isolation: list[np.ndarray] = []
    plan_labels: list[np.ndarray] = []
    stable: list[np.ndarray] = []
    iso_masks = isolation_masks(n)
    with backend_cls(copies, n_threads) as backend:
        low, high = backend.action_bounds

        def cluster(plans: np.ndarray) -> tuple[Clustering, np.ndarray, Trajectories]:
            traj = backend.rollout(expand_plan(plans, hold))
            dist = distance_fn(traj.obs)
            return best_bipartitions(dist, traj.valid), dist, traj

        def evaluate(plans: np.ndarray) -> np.ndarray:
            clustering, dist, traj = cluster(plans)
            stable.append(traj.valid)
            if on_rollout is not None:
                on_rollout(traj)
            if isolate:
                iso = bipartition_rewards(dist, iso_masks)
                isolation.append(np.where(traj.valid.all(axis=1)[:, None], iso, -np.inf))
                plan_labels.append(clustering.labels)
            return clustering.reward

        result = cem_search(evaluate, low, high, config, rng, progress=desc if desc is not None else False)
        clustering, _, traj = cluster(result.best_plan[None])
    return Experiment(result.best_plan, hold, float(clustering.reward[0]), clustering.labels[0].copy(),
                      traj.obs[0].copy(), result, np.concatenate(isolation) if isolate else None,
                      np.concatenate(plan_labels) if isolate else None, np.concatenate(stable))
