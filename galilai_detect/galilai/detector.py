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
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from galilai_detect.backends import ExperimentBackend, Trajectories, backend_for, check_backend_name
from galilai_detect.backends.base import copy_like, signature_mismatch
from galilai_detect.checks import check_bool, check_int, check_optional_int, is_real
from galilai_detect.conformal import Calibration, check_alpha, check_probe_count, min_probes
from galilai_detect.detection import Detection, check_stable, describe_env, unstable_detection
from galilai_detect.galilai.belief import BELIEF_RULES, belief_set
from galilai_detect.galilai.curiosity import Clustering, best_bipartitions, bipartition_rewards
from galilai_detect.galilai.distances import DistanceFn, resolve_distance
from galilai_detect.galilai.planner import CEMConfig, CEMResult, cem_search, expand_plan
from galilai_detect.galilai.statistics import FIRST_STAGE, NEEDS_VIEWS, Examination, available, resolve_statistic
from galilai_detect.galilai.verdict import is_alone, isolation_masks
from galilai_detect.persistence import DetectorState, Persistent, check_number, state_array, state_value
from galilai_detect.seeding import Stream, derive_seed, make_rng, resolve_seed
from galilai_envs.distribution import TaskDistribution

__all__ = ["GalilAIDetector", "Experiment", "FittedGalilAI", "Views"]

#: Frames an action is held unless the env says otherwise (the paper's MuJoCo protocol).
DEFAULT_HOLD = 10
#: ``verdict=`` values: the paper's rule, or a conformal test at a false-positive rate ``alpha``.
VERDICTS = ("calibrated", "paper")
#: Experiments the ``multi_experiment`` statistic compares under: the search's first plans (a
#: 20-plan search's first two iterations).
VIEWS = 40
#: How closely a replay of the learned experiment must reproduce the fit's trajectories
#: (:meth:`GalilAIDetector.check_copies`); the same simulator gives them bit for bit.
REPLAY_RTOL = 1e-6
REPLAY_ATOL = 1e-6
#: The calibrated verdict's default test statistic (see :mod:`galilai_detect.galilai.statistics`).
DEFAULT_STATISTIC = "multi_experiment"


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


@dataclass(frozen=True)
class FittedGalilAI:
    """What :meth:`GalilAIDetector.fit` learns.

    Attributes:
        backend: the experiment backend class the training envs run on.
        copies: the backend's black-box copies of the training envs, in the order given to ``fit``.
        experiment: the learned experiment and the training envs' trajectories under it.
        seed: the fit's seed (detections without a seed of their own derive theirs from it).
        views: more experiments, the first :data:`VIEWS` plans the search evaluated, and the
            training envs' trajectories under each (what the ``multi_experiment`` statistic compares).
    """

    backend: type[ExperimentBackend]
    copies: tuple[Any, ...]
    experiment: Experiment
    seed: int
    views: "Views | None" = None

    def signature(self) -> tuple:
        """What a test env's copy must share with the training envs' (spaces, sizes)."""
        return self.backend.signature(self.copies[0])


@dataclass(frozen=True)
class Views:
    """Several experiments and the training envs' outcomes under each.

    Attributes:
        plans: ``(views, n_actions, action_dim)``; the first :data:`VIEWS` plans of the fit's
            search, those under which some training env went unstable left out.
        trajectories: ``(views, n_train, frames, obs_dim)`` the training envs under each.
    """

    plans: np.ndarray
    trajectories: np.ndarray


#: Called with every batch of rollouts the first search evaluates, in order (see ``fit``).
RolloutCallback = Callable[[Trajectories], None]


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


class GalilAIDetector(Persistent):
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
        n_threads: workers of the experiment backend: threads of the MuJoCo backend, processes of
            the process pool (default: every core). Results do not depend on it.
        progress: show progress bars.
        verdict: ``"calibrated"`` (default): flag the test env when the conformal p-value of its
            ``statistic`` among in-distribution probe envs is at most ``alpha``, which holds the
            false-positive rate at ``alpha``; ``"paper"``: the paper's rule, flag it when the
            second search leaves it alone in its cluster (no calibration, no stated rate).
        alpha: the calibrated verdict's false-positive rate, in (0, 1).
        statistic: the calibrated verdict's test statistic, a name from
            :data:`~galilai_detect.galilai.statistics.STATISTICS`.
        n_probes: probe envs drawn when ``fit`` gets a :class:`~galilai_envs.TaskDistribution`
            (default :attr:`probe_count`: for a statistic of the learned experiments alone, whose
            probes cost one rollout each, enough that the 5th-highest probe sets the threshold,
            99 for alpha 0.05; for a second-search statistic the fewest ``alpha`` allows, 19).

    Where the calibration's probes come from (see :meth:`fit` and :meth:`calibrate`):

    | source | how | what it guarantees | what it costs |
    |---|---|---|---|
    | a `TaskDistribution` | `fit(dist)` draws `probe_count` envs off the training grid | FPR <= alpha for test envs drawn from the distribution | one detection per probe, once per fit |
    | your envs | `calibrate(envs)` or `fit(..., probe_envs=envs)` | FPR <= alpha for test envs exchangeable with them | one detection per probe |
    | the training envs | `fit(list)` with at least `min_probes(alpha)` envs: each held out in turn | approximately (a training env sits on the grid) | one detection per training env |

    With fewer training envs than that and no probes, ``fit`` learns the experiment and
    :meth:`detect` asks for :meth:`calibrate` first.

    Example::

        dist = TaskDistribution("GalilAI/Hopper-v0", {"mass": (0.2, 2.0)})
        detector = GalilAIDetector(alpha=0.05).fit(dist, seed=0)   # 9 training envs, 99 probes
        detection = detector.detect(test_env)
        detection.is_ootd, detection.score, detection.info["p_value"]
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
        verdict: str = "calibrated",
        alpha: float = 0.05,
        statistic: str = DEFAULT_STATISTIC,
        n_probes: int | None = None,
    ) -> None:
        if not isinstance(verdict, str) or verdict not in VERDICTS:
            raise ValueError(f"unknown verdict {verdict!r}; known: {list(VERDICTS)}")
        alpha = check_alpha(alpha)
        if not isinstance(statistic, str):
            raise ValueError(f"statistic must be a name, got {statistic!r}")
        resolve_statistic(statistic)
        n_probes = check_optional_int("n_probes", n_probes)
        if n_probes is not None and n_probes < min_probes(alpha):
            raise ValueError(f"alpha={alpha} needs at least {min_probes(alpha)} probes, n_probes={n_probes}")
        if not isinstance(belief, str) or belief not in BELIEF_RULES:
            raise ValueError(f"unknown belief rule {belief!r}; known: {list(BELIEF_RULES)}")
        if epsilon is not None and not (is_real(epsilon) and epsilon > 0):
            raise ValueError(f"epsilon must be a positive finite number, got {epsilon!r}")
        if belief == "epsilon" and epsilon is None:
            raise ValueError("belief='epsilon' needs a positive epsilon")
        self.search = search_config(search) or CEMConfig()
        self.detect_search = search_config(detect_search, "detect_search") or self.search
        self.distance = distance
        self._distance_fn = resolve_distance(distance)
        self.belief = belief
        self.k = check_int("k", k)
        self.epsilon = epsilon
        check_backend_name(backend)
        self.backend = backend
        self.n_threads = check_optional_int("n_threads", n_threads)
        self.progress = check_bool("progress", progress)
        self.verdict = verdict
        self.alpha = alpha
        self.statistic = statistic
        self.n_probes = n_probes
        self._fitted: FittedGalilAI | None = None
        self._calibration: Calibration | None = None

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

    @property
    def _needs_second_search(self) -> bool:
        return self.statistic not in FIRST_STAGE

    @property
    def probe_count(self) -> int:
        """Probes ``fit`` draws from a :class:`~galilai_envs.TaskDistribution`.

        A conformal verdict holds its false-positive rate on average over the probes drawn; how
        far one fit's rate strays from ``alpha`` shrinks as the probes grow. With cheap probes the
        default takes ``5 / alpha - 1`` (the threshold is then the 5th-highest probe statistic).
        """
        if self.n_probes is not None:
            return self.n_probes
        return min_probes(self.alpha) if self._needs_second_search else 5 * (min_probes(self.alpha) + 1) - 1

    @property
    def calibration(self) -> Calibration | None:
        """The probe statistics of the calibrated verdict (``None`` until calibrated)."""
        return self._calibration

    def fit(self, train_envs: Sequence[gym.Env] | TaskDistribution, seed: int | None = None,
            on_rollout: RolloutCallback | None = None,
            probe_envs: Sequence[gym.Env] | None = None) -> "GalilAIDetector":
        """Learn the experiment that best clusters ``train_envs``, then calibrate the verdict.

        Args:
            train_envs: the training envs, or a :class:`~galilai_envs.TaskDistribution` (the
                detector is then fitted on its grid of 9 values per seen factor, the paper's 9
                training envs, and calibrated on ``n_probes`` fresh envs drawn off that grid).
            seed: the seed of the search and of the probes (``None``: fresh entropy, recorded in
                :attr:`fitted`).
            on_rollout: called with the :class:`~galilai_detect.backends.Trajectories` of every
                batch of plans the search evaluates, in order; the plans are
                ``fitted.experiment.search.plans``. The PNN baseline trains on them.
            probe_envs: in-distribution envs to calibrate on (see :meth:`calibrate`).

        Raises:
            ValueError: fewer than two training envs, envs of different kinds, or probes too
                few for ``alpha`` or of another kind (all before any rollout); a training env
                whose simulation diverged under every experiment the search tried (a plan that
                makes some env diverge is only scored worst), or a probe env that diverged
                under the learned experiments. The message names the env; the detector is
                left as it was.
        """
        seed = resolve_seed(seed)
        dist = train_envs if isinstance(train_envs, TaskDistribution) else None
        train_envs = list(dist.grid_envs() if dist is not None else train_envs)
        if len(train_envs) < 2:
            raise ValueError(f"fit needs at least two training envs, got {len(train_envs)}")
        backend_cls = backend_for(train_envs[0], self.backend)
        for i, env in enumerate(train_envs[1:], start=1):
            if not backend_cls.supports(env):
                raise ValueError(f"training env #{i} ({type(env.unwrapped).__name__}) differs in kind from #0")
        copies = [backend_cls.copy_env(env) for env in train_envs]
        probes, probe_list, source = None, None, None
        if self.verdict == "calibrated":
            if probe_envs is not None:
                probe_list, source = list(probe_envs), "user"
            elif dist is not None:
                probe_list = dist.probe_envs(self.probe_count, seed=derive_seed(seed, Stream.CALIBRATE))
                source = "distribution"
            elif len(copies) >= min_probes(self.alpha):
                source = "leave-one-out"
            if probe_list is not None:
                probes = self._probe_copies(backend_cls, copies[0], probe_list)
        hold = self.search.hold or int(getattr(train_envs[0].unwrapped, "experiment_hold", DEFAULT_HOLD))
        rng = make_rng(seed, Stream.FIT)
        experiment = self._search(backend_cls, copies, hold, self.search, rng, "GalilAI fit", on_rollout=on_rollout)
        self._check_learned(experiment, train_envs)
        views = self._views(backend_cls, copies, experiment, train_envs)
        previous = self._fitted, self._calibration
        self._fitted, self._calibration = FittedGalilAI(backend_cls, tuple(copies), experiment, seed, views), None
        try:  # the calibration examines probes with the new fit; a probe that fails restores the old one
            if source == "leave-one-out":
                self._calibration = self._calibrate([None] * len(copies), source, held_out=range(len(copies)),
                                                    envs=train_envs)
            elif probes is not None and source is not None:
                self._calibration = self._calibrate(probes, source, envs=probe_list)
        except BaseException:
            self._fitted, self._calibration = previous
            raise
        return self

    @staticmethod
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

    def _views(self, backend_cls: type[ExperimentBackend], copies: list[Any], experiment: Experiment,
               train_envs: Sequence[gym.Env]) -> Views | None:
        """The first :data:`VIEWS` plans the search evaluated, rolled out once more in the training envs.

        Those are drawn (nearly) uniformly over the action range, before the search narrows on
        plans that separate the training envs: diverse experiments, and measured as better views
        than the best plan of each iteration (``benchmarks/views_study.py``, ``bench_verdict.py``).
        Plans under which some training env diverged are left out; ``None`` when that is all of
        them, a ``ValueError`` naming the env that diverged most if the verdict's statistic needs views.
        """
        search = experiment.search
        assert search.plans is not None
        plans = search.plans.reshape(-1, *search.plans.shape[2:])[:VIEWS]
        with backend_cls(copies, self.n_threads) as backend:
            traj = backend.rollout(expand_plan(plans, experiment.hold))
        stable = traj.valid.all(axis=1)
        if not stable.any():
            if self.verdict == "calibrated" and self.statistic in NEEDS_VIEWS:
                check_stable(traj.valid, train_envs, "training env",
                             f"the search's first {len(plans)} plans, which the {self.statistic!r} statistic "
                             "compares under and none of which kept every training env stable")
            return None
        return Views(plans[stable], traj.obs[stable])

    def calibrate(self, envs: Sequence[gym.Env]) -> "GalilAIDetector":
        """Calibrate the fitted detector's verdict on in-distribution probe ``envs``; return ``self``.

        Each probe is examined like a test env (with its own seed from the fit's calibration
        stream) and its statistic kept; a test env is then flagged when its p-value among them
        is at most ``alpha``. The false-positive rate is held at ``alpha`` for test envs that are
        exchangeable with the probes: draw them as your test envs would be drawn.

        Raises:
            ValueError: fewer probes than ``alpha`` needs (``min_probes(alpha)``: 19 for 0.05),
                or probes the fitted backend cannot run (before any rollout); a probe whose
                simulation diverged under the learned experiments (named; the calibration in
                force is kept).
        """
        fitted = self.fitted
        envs = list(envs)
        self._calibration = self._calibrate(self._probe_copies(fitted.backend, fitted.copies[0], envs), "user",
                                            envs=envs)
        return self

    def _probe_copies(self, backend_cls: type[ExperimentBackend], reference: Any, envs: Sequence[gym.Env]) -> list[Any]:
        envs = list(envs)
        check_probe_count(len(envs), self.alpha)
        return copy_like(backend_cls, envs, backend_cls.signature(reference))

    def _calibrate(self, copies: list[Any], source: str, held_out: Sequence[int] | None = None,
                   envs: Sequence[gym.Env] | None = None) -> Calibration:
        """The statistic on every probe copy (or on every held-out training env); ``envs``: the
        envs the copies were made of, named if one diverges (an in-distribution probe must not)."""
        fn = resolve_statistic(self.statistic)
        fitted = self.fitted
        values = []
        held = list(held_out) if held_out is not None else [None] * len(copies)
        for j, (copy, i) in enumerate(tqdm(list(zip(copies, held, strict=True)), desc="GalilAI calibrate", leave=False,
                                           disable=not self.progress)):
            probe = fitted.copies[i] if i is not None else copy
            ex = self._examine_copy(probe, derive_seed(fitted.seed, Stream.CALIBRATE, j + 1), exclude=i,
                                    second_search=self._needs_second_search)
            if ex is None:
                what = "probe env" if i is None else "training env"
                name = describe_env(envs[j], j, what) if envs is not None else f"{what} #{j}"
                raise ValueError(f"{name} diverged numerically under the learned experiments, which no training "
                                 "env did: an in-distribution probe must run stably; fix or leave out that env")
            values.append(fn(ex))
        return Calibration(self.statistic, self.alpha, tuple(values), source)

    def examine(self, test_env: gym.Env, seed: int | None = None, second_search: bool = True) -> Examination | None:
        """Everything a detection computes before its verdict (``None``: the experiment made the
        test env's simulation diverge, which it did in no training env).

        ``seed`` overrides the second search's seed (default: derived from the fit seed, so the
        same fitted detector examines the same env the same way every time). ``second_search=False``
        stops after the learned experiment (enough for the first-stage statistics).
        """
        fitted = self.fitted
        cls = fitted.backend
        if not cls.supports(test_env):
            raise ValueError(f"the test env ({type(test_env.unwrapped).__name__}) cannot run on the "
                             f"{cls.name!r} backend the detector was fitted with")
        test_copy = cls.copy_env(test_env)
        if cls.signature(test_copy) != fitted.signature():
            raise ValueError(signature_mismatch(cls.signature(test_copy), fitted.signature()))
        return self._examine_copy(test_copy, fitted.seed if seed is None else seed, second_search=second_search)

    def _examine_copy(self, test_copy: Any, seed: int, exclude: int | None = None,
                      second_search: bool = True) -> Examination | None:
        """:meth:`examine` of a backend copy, the second search seeded from ``seed``'s detection
        stream; ``exclude``: leave that training env out (leave-one-out calibration)."""
        fitted = self.fitted
        cls, exp = fitted.backend, fitted.experiment
        keep = np.array([i for i in range(len(fitted.copies)) if i != exclude])
        views = fitted.views
        plans = exp.plan[None] if views is None else np.concatenate([exp.plan[None], views.plans])
        with cls([test_copy], self.n_threads) as backend:  # the experiment and the views in one batch
            outcome = backend.rollout(expand_plan(plans, exp.hold))
        if not outcome.valid[0].all():
            return None
        train = exp.trajectories[keep]
        distances = self._distance_fn(np.concatenate([train, outcome.obs[0]])[None])[0]
        to_test = distances[-1, :-1]
        # k is an upper bound: with k or fewer training envs the belief set holds them all
        belief = belief_set(to_test, exp.labels[keep], self.belief, min(self.k, len(to_test)), self.epsilon)
        view_train = view_test = None
        if views is not None:
            view_train = views.trajectories[:, keep]
            view_test = np.where(outcome.valid[1:, 0, None, None], outcome.obs[1:, 0], np.nan)  # NaN: diverged
        first = {"train_trajectories": train, "test_trajectory": outcome.obs[0, 0], "distances": distances,
                 "view_train": view_train, "view_test": view_test}
        if not second_search:
            n = len(belief) + 1
            return Examination(belief=keep[belief], isolation=np.empty((0, n)), labels=np.empty((0, n), dtype=np.int8),
                               rewards=np.empty(0), plans=np.empty((0, *exp.plan.shape)), **first)
        copies = [fitted.copies[i] for i in keep[belief]] + [test_copy]
        second = self._search(cls, copies, exp.hold, self.detect_search, make_rng(seed, Stream.DETECT),
                              "GalilAI detect", isolate=True)
        assert second.isolation is not None and second.plan_labels is not None
        assert second.search.rewards is not None and second.search.plans is not None
        return Examination(belief=keep[belief], isolation=second.isolation, labels=second.plan_labels,
                           rewards=second.search.rewards.ravel(),
                           plans=second.search.plans.reshape(-1, *second.search.plans.shape[2:]), **first)

    def detect(self, test_env: gym.Env, seed: int | None = None) -> Detection:
        """Apply the experiment to ``test_env``, verify the belief set, return the verdict.

        ``seed`` overrides the second search's seed (default: derived from the fit seed, so the
        same fitted detector gives the same verdict on the same env every time).

        The :class:`~galilai_detect.Detection`'s ``score`` is the verdict's statistic (the
        calibrated ``statistic``, or the isolation reward for ``verdict="paper"``); its ``info``
        holds ``p_value`` (when calibrated), ``statistic``, ``paper_verdict``, every candidate
        statistic under ``statistics``, the belief set and the second search's experiment.

        Raises:
            RuntimeError: before :meth:`fit`, or with ``verdict="calibrated"`` before any
                calibration (see the class docstring for the probe sources).
        """
        calibration = self._calibration
        if self.verdict == "calibrated" and calibration is None:
            self.fitted  # noqa: B018  (the error for an unfitted detector comes first)
            raise RuntimeError(f"the calibrated verdict needs in-distribution probes: call calibrate(envs) with at "
                               f"least {min_probes(self.alpha)} envs, fit a TaskDistribution, or use verdict='paper'")
        # The calibration's own statistic: the probes were scored with it.
        name = calibration.statistic if self.verdict == "calibrated" and calibration is not None else "isolation"
        ex = self.examine(test_env, seed, second_search=self.verdict == "paper" or name not in FIRST_STAGE)
        if ex is None:
            p = calibration.p_value(float("inf")) if calibration is not None else None
            return unstable_detection(name, p, verdict=self.verdict)
        statistics = available(ex)
        score = statistics[name]
        search_info: dict[str, Any] = {"paper_verdict": None}
        if ex.searched:  # the second search ran: the paper's verdict and its experiment
            best = ex.best
            labels = ex.labels[best]
            search_info = {
                "paper_verdict": is_alone(labels, len(labels) - 1),
                "labels": labels.tolist(),
                "reward": float(ex.rewards[best]),
                "rewards_per_iteration": ex.rewards.reshape(self.detect_search.n_iterations, -1).max(axis=1).tolist(),
                "experiment": ex.plans[best].tolist(),
                "hold": self.experiment.hold,
            }
        paper = bool(search_info["paper_verdict"])
        p = calibration.p_value(statistics[calibration.statistic]) if calibration is not None else None
        is_ootd = paper if self.verdict == "paper" else p is not None and p <= self.alpha
        to_test = ex.distances[-1, :-1]
        info = {
            "verdict": self.verdict,
            "p_value": p,
            "alpha": self.alpha if calibration is not None else None,
            "statistic": name,
            "statistics": statistics,
            "belief_set": ex.belief.tolist(),
            "belief_distances": to_test[ex.belief].tolist(),
            "distances_to_train": to_test.tolist(),
            "fit_rewards_per_iteration": self.experiment.search.best_rewards,
            **search_info,
            "unstable": False,
        }
        return Detection(bool(is_ootd), float(score), info)

    # -- the search ------------------------------------------------------------------------------
    def _search(self, backend_cls: type[ExperimentBackend], copies: list[Any], hold: int, config: CEMConfig,
                rng: np.random.Generator, desc: str, isolate: bool = False,
                on_rollout: RolloutCallback | None = None) -> Experiment:
        n = len(copies)
        isolation: list[np.ndarray] = []
        plan_labels: list[np.ndarray] = []
        stable: list[np.ndarray] = []
        iso_masks = isolation_masks(n)
        with backend_cls(copies, self.n_threads) as backend:
            low, high = backend.action_bounds

            def cluster(plans: np.ndarray) -> tuple[Clustering, np.ndarray, np.ndarray]:
                traj = backend.rollout(expand_plan(plans, hold))
                dist = self._distance_fn(traj.obs)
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

            result = cem_search(evaluate, low, high, config, rng, progress=desc if self.progress else False)
            clustering, _, traj = cluster(result.best_plan[None])
        return Experiment(result.best_plan, hold, float(clustering.reward[0]), clustering.labels[0].copy(),
                          traj.obs[0].copy(), result, np.concatenate(isolation) if isolate else None,
                          np.concatenate(plan_labels) if isolate else None, np.concatenate(stable))

    # -- state and persistence (no pickle: JSON, .npz and the backend's own model files) ---------
    def get_state(self) -> DetectorState:
        """The fitted detector as plain data (see :mod:`galilai_detect.persistence`)."""
        fitted = self.fitted
        if not isinstance(self.distance, str):
            raise ValueError("a detector with a custom distance callable has no plain state; use a named distance")
        exp = fitted.experiment
        meta = {"seed": fitted.seed, "hold": exp.hold, "reward": exp.reward, "labels": exp.labels.tolist(),
                "calibration": self._calibration.to_dict() if self._calibration is not None else None,
                "calibration_size": len(self._calibration.probe_statistics) if self._calibration is not None else None,
                "search": {"best_reward": exp.search.best_reward, "best_rewards": exp.search.best_rewards,
                           "mean_rewards": exp.search.mean_rewards}}
        arrays = {"plan": exp.plan, "trajectories": exp.trajectories}
        if fitted.views is not None:
            arrays.update(view_plans=fitted.views.plans, view_trajectories=fitted.views.trajectories)
        return DetectorState("galilai", self.get_params(), meta, arrays, fitted.backend.name, fitted.copies)

    @classmethod
    def from_state(cls, state: DetectorState) -> "GalilAIDetector":
        """A fitted detector from :meth:`get_state`'s output (the copies must be of ``state.backend``).

        Raises:
            ValueError: a state :meth:`get_state` could not have given (unknown backend or
                parameters, arrays whose shapes disagree with the number of copies or the search,
                non-finite trajectories or plans, labels other than 0 and 1, a calibration with
                NaN or a count other than the one stored); nothing is rolled out (see
                :meth:`check_copies` for that).
        """
        from galilai_detect.backends import BACKENDS

        if state.backend not in BACKENDS:
            raise ValueError(f"unknown backend {state.backend!r}; known: {sorted(BACKENDS)}")
        n = len(state.copies)
        if n < 2:
            raise ValueError(f"a GalilAI state needs the copies of its training envs (at least two), got {n}")
        try:
            detector = cls(**state.params)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"invalid parameters: {exc}") from exc
        backend_cls = BACKENDS[state.backend]
        with backend_cls(list(state.copies), detector.n_threads) as backend:  # the copies agree in kind
            low, high = backend.action_bounds
        m = state.meta
        seed, hold = state_value(m, "seed", int), state_value(m, "hold", int)
        if seed < 0 or hold < 1:
            raise ValueError(f"seed must be non-negative and hold positive, got {seed} and {hold}")
        if detector.search.hold is not None and hold != detector.search.hold:
            raise ValueError(f"hold is {hold}, the search's parameters say {detector.search.hold}")
        reward = check_number(state_value(m, "reward", float), "the experiment's reward")
        labels = state_value(m, "labels", list)
        n_traj = len(state.arrays["trajectories"]) if "trajectories" in state.arrays else n
        if len(labels) != n or n_traj != n:
            raise ValueError(f"the copies are of {n} training envs, the labels of {len(labels)} and the "
                             f"trajectories of {n_traj}")
        if any(isinstance(v, bool) or v not in (0, 1) for v in labels):
            raise ValueError(f"labels must be 0 or 1 (the cluster of each training env), got {labels!r}")
        s = state_value(m, "search", dict)
        iterations = detector.search.n_iterations
        curves = {k: state_value(s, k, list, "meta['search']") for k in ("best_rewards", "mean_rewards")}
        for k, values in curves.items():
            if len(values) != iterations:
                raise ValueError(f"search {k} has {len(values)} values, the search ran {iterations} iterations")
            for v in values:
                check_number(v, f"search {k}", finite=False)
        best_reward = check_number(state_value(s, "best_reward", float, "meta['search']"), "search best_reward",
                                   finite=False)
        plan = state_array(state.arrays, "plan", (detector.search.n_actions, len(low)))
        if not ((plan >= low) & (plan <= high)).all():
            raise ValueError("plan leaves the action bounds of the training envs")
        frames = detector.search.n_actions * hold
        trajectories = state_array(state.arrays, "trajectories", (n, frames, None))
        views = None
        if ("view_plans" in state.arrays) != ("view_trajectories" in state.arrays):
            raise ValueError("view_plans and view_trajectories come together")
        if "view_plans" in state.arrays:
            view_plans = state_array(state.arrays, "view_plans", (None, *plan.shape))
            if not ((view_plans >= low) & (view_plans <= high)).all():
                raise ValueError("view_plans leave the action bounds of the training envs")
            views = Views(view_plans, state_array(state.arrays, "view_trajectories",
                                                  (len(view_plans), *trajectories.shape)))
        unexpected = set(state.arrays) - {"plan", "trajectories", "view_plans", "view_trajectories"}
        if unexpected:
            raise ValueError(f"unexpected arrays {sorted(unexpected)}")
        exp = Experiment(plan, hold, reward, np.asarray(labels, dtype=np.int8), trajectories,
                         CEMResult(plan, best_reward, [float(v) for v in curves["best_rewards"]],
                                   [float(v) for v in curves["mean_rewards"]]))
        detector._fitted = FittedGalilAI(backend_cls, tuple(state.copies), exp, seed, views)
        calibration = m.get("calibration")
        if calibration is not None:
            size = state_value(m, "calibration_size", int)
            detector._calibration = cls._calibration_from_state(detector, calibration, size, n)
        return detector

    @staticmethod
    def _calibration_from_state(detector: "GalilAIDetector", data: Any, size: int, n_train: int) -> Calibration:
        """The stored calibration, checked against the detector and the count stored beside it."""
        try:
            calibration = Calibration.from_dict(data)
            resolve_statistic(calibration.statistic)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"invalid calibration ({type(exc).__name__}: {exc})") from exc
        count = len(calibration.probe_statistics)
        if count != size:
            raise ValueError(f"the calibration holds {count} probe statistics, {size} were stored")
        if calibration.source == "leave-one-out" and count != n_train:
            raise ValueError(f"a leave-one-out calibration holds one statistic per training env ({n_train}), got {count}")
        if calibration.alpha != detector.alpha:
            raise ValueError(f"the calibration's alpha ({calibration.alpha}) is not the detector's ({detector.alpha})")
        return calibration

    def check_copies(self) -> None:
        """Replay the learned experiment on the fitted copies of the training envs and compare the
        trajectories with those the fit recorded (to ``rtol=REPLAY_RTOL``, ``atol=REPLAY_ATOL``).

        :func:`~galilai_detect.persistence.load_detector` calls it, so a detector loaded with
        training envs other than its fit's (or in another order), or with stored copies of another
        model, is refused instead of changing its verdicts. It costs one rollout of the experiment
        per training env.

        Raises:
            ValueError: naming the first training env whose trajectory differs.
        """
        fitted = self.fitted
        exp = fitted.experiment
        with fitted.backend(list(fitted.copies), self.n_threads) as backend:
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

    def get_params(self) -> dict[str, Any]:
        """The constructor arguments, JSON-ready (a callable distance is given by its name)."""
        return {
            "search": asdict(self.search), "detect_search": asdict(self.detect_search),
            "distance": self.distance if isinstance(self.distance, str) else getattr(self.distance, "__name__", "custom"),
            "belief": self.belief, "k": self.k, "epsilon": self.epsilon, "backend": self.backend,
            "n_threads": self.n_threads, "progress": self.progress, "verdict": self.verdict, "alpha": self.alpha,
            "statistic": self.statistic, "n_probes": self.n_probes,
        }

    def __repr__(self) -> str:
        state = "fitted" if self.is_fitted else "unfitted"
        verdict = self.verdict if self.verdict == "paper" else f"calibrated, alpha={self.alpha}, {self.statistic}"
        return f"GalilAIDetector(belief={self.belief!r}, k={self.k}, verdict={verdict}, {state})"
