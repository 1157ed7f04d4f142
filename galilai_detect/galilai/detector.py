"""``GalilAIDetector``: causal curiosity to learn an experiment, belief verification to detect.

``fit`` searches (CEM) for the experiment whose outcomes cluster the training envs best and keeps
their trajectories under it (the belief function ``z(p)``). ``detect`` runs that experiment in the
test env, forms the belief set of training envs near it, searches again on the belief set plus
the test env, and flags the test env as out of the task distribution when it ends up alone in
its cluster. The detector only ever acts in black-box copies of the simulators and compares
observations; it never reads causal factor values.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from galilai_detect.backends import ExperimentBackend, Trajectories, backend_for
from galilai_detect.detection import Detection
from galilai_detect.galilai.belief import BELIEF_RULES, belief_set
from galilai_detect.galilai.curiosity import Clustering, best_bipartitions, bipartition_rewards
from galilai_detect.galilai.distances import DistanceFn, resolve_distance
from galilai_detect.galilai.planner import CEMConfig, CEMResult, cem_search, expand_plan
from galilai_detect.galilai.verdict import is_alone, isolation_mask
from galilai_detect.persistence import DetectorState, load_detector, save_detector
from galilai_detect.seeding import Stream, make_rng, resolve_seed
from galilai_envs.distribution import TaskDistribution

__all__ = ["GalilAIDetector", "Experiment", "FittedGalilAI"]

#: Frames an action is held unless the env says otherwise (the paper's MuJoCo protocol).
DEFAULT_HOLD = 10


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
        isolation: per evaluated plan, the reward of isolating the last env (detection only).
    """

    plan: np.ndarray
    hold: int
    reward: float
    labels: np.ndarray
    trajectories: np.ndarray
    search: CEMResult
    isolation: np.ndarray | None = None

    @property
    def actions(self) -> np.ndarray:
        """Per-frame actions ``(n_actions * hold, action_dim)``."""
        return expand_plan(self.plan, self.hold)


@dataclass(frozen=True)
class FittedGalilAI:
    """What :meth:`GalilAIDetector.fit` learns.

    Attributes:
        backend: the experiment backend class the training envs run on.
        copies: the backend's black-box copies of the training envs, in the order given to ``fit``.
        experiment: the learned experiment and the training envs' trajectories under it.
        seed: the fit's seed (detections without a seed of their own derive theirs from it).
    """

    backend: type[ExperimentBackend]
    copies: tuple[Any, ...]
    experiment: Experiment
    seed: int

    def signature(self) -> tuple:
        """What a test env's copy must share with the training envs' (spaces, sizes)."""
        return self.backend.signature(self.copies[0])


#: Called with every batch of rollouts the first search evaluates, in order (see ``fit``).
RolloutCallback = Callable[[Trajectories], None]


def _config(value: CEMConfig | Mapping[str, Any] | None) -> CEMConfig | None:
    return CEMConfig(**value) if isinstance(value, Mapping) else value


class GalilAIDetector:
    """Out-of-task-distribution detection by causal active experimentation (GalilAI).

    Args:
        search: CEM parameters of both searches (default: the paper's protocol); a
            :class:`CEMConfig` or a dict of its fields.
        detect_search: CEM parameters of the second search, if different.
        distance: trajectory distance, ``"standardized"`` (default), ``"euclidean"`` or a callable
            ``(plans, envs, frames, obs_dim) -> (plans, envs, envs)``.
        belief: belief-set rule, ``"knn"`` (default), ``"cluster"`` or ``"epsilon"``.
        k: belief-set size for ``"knn"`` (at most the number of training envs).
        epsilon: radius for ``"epsilon"``.
        backend: force an experiment backend by name (default: the fastest that runs the env).
        n_threads: threads for the MuJoCo backend (default: every core). Results do not depend on it.
        progress: show progress bars.

    Example::

        detector = GalilAIDetector().fit(train_envs, seed=0)
        detection = detector.detect(test_env)
        detection.is_ootd, detection.score
    """

    def __init__(
        self,
        search: CEMConfig | Mapping[str, Any] | None = None,
        detect_search: CEMConfig | Mapping[str, Any] | None = None,
        distance: str | DistanceFn = "standardized",
        belief: str = "knn",
        k: int = 3,
        epsilon: float | None = None,
        backend: str | None = None,
        n_threads: int | None = None,
        progress: bool = True,
    ) -> None:
        if belief not in BELIEF_RULES:
            raise ValueError(f"unknown belief rule {belief!r}; known: {list(BELIEF_RULES)}")
        if belief == "epsilon" and (epsilon is None or not epsilon > 0):
            raise ValueError("belief='epsilon' needs a positive epsilon")
        if k < 1:
            raise ValueError("k must be at least 1")
        self.search = _config(search) or CEMConfig()
        self.detect_search = _config(detect_search) or self.search
        self.distance = distance
        self._distance_fn = resolve_distance(distance)
        self.belief = belief
        self.k = k
        self.epsilon = epsilon
        self.backend = backend
        self.n_threads = n_threads
        self.progress = progress
        self._fitted: FittedGalilAI | None = None

    # -- public API ------------------------------------------------------------------------------
    @property
    def is_fitted(self) -> bool:
        return self._fitted is not None

    @property
    def fitted(self) -> FittedGalilAI:
        """What :meth:`fit` learned; ``RuntimeError`` before it."""
        if self._fitted is None:
            raise RuntimeError("call fit(train_envs) first: the detector is not fitted")
        return self._fitted

    @property
    def experiment(self) -> Experiment:
        """The experiment learned by :meth:`fit` (the belief function)."""
        return self.fitted.experiment

    def fit(self, train_envs: Sequence[gym.Env] | TaskDistribution, seed: int | None = None,
            on_rollout: RolloutCallback | None = None) -> "GalilAIDetector":
        """Learn the experiment that best clusters ``train_envs`` and their outcomes under it.

        Args:
            train_envs: the training envs, or a :class:`~galilai_envs.TaskDistribution` (the
                detector is then fitted on its grid of 9 values per seen factor, the paper's 9
                training envs).
            seed: the seed of the search (``None``: fresh entropy, recorded in :attr:`fitted`).
            on_rollout: called with the :class:`~galilai_detect.backends.Trajectories` of every
                batch of plans the search evaluates, in order; the plans are
                ``fitted.experiment.search.plans``. The PNN baseline trains on them.
        """
        if isinstance(train_envs, TaskDistribution):
            train_envs = train_envs.grid_envs()
        train_envs = list(train_envs)
        if len(train_envs) < 2:
            raise ValueError(f"fit needs at least two training envs, got {len(train_envs)}")
        backend_cls = backend_for(train_envs[0], self.backend)
        for i, env in enumerate(train_envs[1:], start=1):
            if not backend_cls.supports(env):
                raise ValueError(f"training env #{i} ({type(env.unwrapped).__name__}) differs in kind from #0")
        copies = [backend_cls.copy_env(env) for env in train_envs]
        seed = resolve_seed(seed)
        hold = self.search.hold or int(getattr(train_envs[0].unwrapped, "experiment_hold", DEFAULT_HOLD))
        rng = make_rng(seed, Stream.FIT)
        experiment = self._search(backend_cls, copies, hold, self.search, rng, "GalilAI fit", on_rollout=on_rollout)
        self._fitted = FittedGalilAI(backend_cls, tuple(copies), experiment, seed)
        return self

    def detect(self, test_env: gym.Env, seed: int | None = None) -> Detection:
        """Apply the experiment to ``test_env``, verify the belief set, return the verdict.

        ``seed`` overrides the second search's seed (default: derived from the fit seed, so the
        same fitted detector gives the same verdict on the same env every time).
        """
        fitted = self.fitted
        cls, exp = fitted.backend, fitted.experiment
        if not cls.supports(test_env):
            raise ValueError(f"the test env ({type(test_env.unwrapped).__name__}) cannot run on the "
                             f"{cls.name!r} backend the detector was fitted with")
        test_copy = cls.copy_env(test_env)
        if cls.signature(test_copy) != fitted.signature():
            raise ValueError("the test env's spaces differ from the training envs': "
                             f"{cls.signature(test_copy)} vs {fitted.signature()}")
        with cls([test_copy], self.n_threads) as backend:
            outcome = backend.rollout(exp.actions[None])
        if not outcome.valid.all():
            return Detection(True, float("inf"), {"unstable": True, "reason": "the experiment made the "
                             "test env's simulation diverge, which it did in no training env"})
        together = np.concatenate([exp.trajectories, outcome.obs[0]])[None]
        to_test = self._distance_fn(together)[0, -1, :-1]
        # k is an upper bound: with k or fewer training envs the belief set holds them all
        belief = belief_set(to_test, exp.labels, self.belief, min(self.k, len(to_test)), self.epsilon)
        rng = make_rng(fitted.seed if seed is None else seed, Stream.DETECT)
        copies = [fitted.copies[i] for i in belief] + [test_copy]
        second = self._search(cls, copies, exp.hold, self.detect_search, rng, "GalilAI detect", isolate=True)
        is_ootd = is_alone(second.labels, len(copies) - 1)
        assert second.isolation is not None
        score = float(np.max(second.isolation))
        info = {
            "belief_set": belief.tolist(),
            "belief_distances": to_test[belief].tolist(),
            "distances_to_train": to_test.tolist(),
            "labels": second.labels.tolist(),
            "reward": second.reward,
            "rewards_per_iteration": second.search.best_rewards,
            "fit_rewards_per_iteration": exp.search.best_rewards,
            "experiment": second.plan.tolist(),
            "hold": second.hold,
            "unstable": False,
        }
        return Detection(is_ootd, score, info)

    # -- the search ------------------------------------------------------------------------------
    def _search(self, backend_cls: type[ExperimentBackend], copies: list[Any], hold: int, config: CEMConfig,
                rng: np.random.Generator, desc: str, isolate: bool = False,
                on_rollout: RolloutCallback | None = None) -> Experiment:
        n = len(copies)
        isolation: list[np.ndarray] = []
        iso_mask = isolation_mask(n, n - 1)
        with backend_cls(copies, self.n_threads) as backend:
            low, high = backend.action_bounds

            def cluster(plans: np.ndarray) -> tuple[Clustering, np.ndarray, np.ndarray]:
                traj = backend.rollout(expand_plan(plans, hold))
                dist = self._distance_fn(traj.obs)
                return best_bipartitions(dist, traj.valid), dist, traj

            def evaluate(plans: np.ndarray) -> np.ndarray:
                clustering, dist, traj = cluster(plans)
                if on_rollout is not None:
                    on_rollout(traj)
                if isolate:
                    iso = bipartition_rewards(dist, iso_mask)[:, 0]
                    isolation.append(np.where(traj.valid.all(axis=1), iso, -np.inf))
                return clustering.reward

            result = cem_search(evaluate, low, high, config, rng, progress=desc if self.progress else False)
            clustering, _, traj = cluster(result.best_plan[None])
        return Experiment(result.best_plan, hold, float(clustering.reward[0]), clustering.labels[0].copy(),
                          traj.obs[0].copy(), result, np.concatenate(isolation) if isolate else None)

    # -- state and persistence (no pickle: JSON, .npz and the backend's own model files) ---------
    def get_state(self) -> DetectorState:
        """The fitted detector as plain data (see :mod:`galilai_detect.persistence`)."""
        fitted = self.fitted
        if not isinstance(self.distance, str):
            raise ValueError("a detector with a custom distance callable has no plain state; use a named distance")
        exp = fitted.experiment
        meta = {"seed": fitted.seed, "hold": exp.hold, "reward": exp.reward, "labels": exp.labels.tolist(),
                "search": {"best_reward": exp.search.best_reward, "best_rewards": exp.search.best_rewards,
                           "mean_rewards": exp.search.mean_rewards}}
        return DetectorState("galilai", self.get_params(), meta, {"plan": exp.plan, "trajectories": exp.trajectories},
                             fitted.backend.name, fitted.copies)

    @classmethod
    def from_state(cls, state: DetectorState) -> "GalilAIDetector":
        """A fitted detector from :meth:`get_state`'s output (the copies must be of ``state.backend``)."""
        from galilai_detect.backends import BACKENDS

        if not state.copies:
            raise ValueError("a GalilAI state needs the copies of its training envs")
        detector = cls(**state.params)
        m, plan = state.meta, state.arrays["plan"]
        s = m["search"]
        exp = Experiment(plan, int(m["hold"]), float(m["reward"]), np.asarray(m["labels"], dtype=np.int8),
                         state.arrays["trajectories"], CEMResult(plan, s["best_reward"], s["best_rewards"], s["mean_rewards"]))
        detector._fitted = FittedGalilAI(BACKENDS[state.backend], tuple(state.copies), exp, int(m["seed"]))
        return detector

    def save(self, path: str | Path) -> Path:
        """Save the fitted detector to directory ``path``; see :mod:`galilai_detect.persistence`."""
        return save_detector(self, path)

    @classmethod
    def load(cls, path: str | Path, train_envs: Sequence[gym.Env] | None = None) -> "GalilAIDetector":
        """Load a detector saved by :meth:`save` (``train_envs`` if its backend cannot store copies)."""
        detector = load_detector(path, train_envs)
        if not isinstance(detector, cls):
            raise ValueError(f"{path} holds a {type(detector).__name__}, not a {cls.__name__}")
        return detector

    def get_params(self) -> dict[str, Any]:
        """The constructor arguments, JSON-ready (a callable distance is given by its name)."""
        return {
            "search": asdict(self.search), "detect_search": asdict(self.detect_search),
            "distance": self.distance if isinstance(self.distance, str) else getattr(self.distance, "__name__", "custom"),
            "belief": self.belief, "k": self.k, "epsilon": self.epsilon, "backend": self.backend,
            "n_threads": self.n_threads, "progress": self.progress,
        }

    def __repr__(self) -> str:
        state = "fitted" if self.is_fitted else "unfitted"
        return f"GalilAIDetector(belief={self.belief!r}, k={self.k}, distance={self.distance!r}, {state})"
