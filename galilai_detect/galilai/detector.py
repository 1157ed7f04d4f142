"""``GalilAIDetector``: causal curiosity to learn an experiment, belief verification to detect.

``fit`` searches (CEM) for the experiment whose outcomes cluster the training envs best and keeps
their trajectories under it (the belief function ``z(p)``). ``detect`` runs that experiment in the
test env, forms the belief set of training envs near it, searches again on the belief set plus
the test env, and flags the test env as out of the task distribution when it ends up alone in
its cluster. The detector only ever acts in black-box copies of the simulators and compares
observations; it never reads causal factor values.

This module orchestrates the stages; each lives where its name says: the search
(:mod:`~galilai_detect.galilai.search`), the views (:mod:`~galilai_detect.galilai.views`), the
examination of an env (:mod:`~galilai_detect.galilai.examination`), the calibration
(:mod:`~galilai_detect.galilai.calibration`), the verdict (:mod:`~galilai_detect.galilai.verdict`),
the fitted state, its persistence and its replay (:mod:`~galilai_detect.galilai.state`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, replace
from typing import Any

import gymnasium as gym

from galilai_detect.active import MAX_DEFAULT_PROBES, ActiveDetector, check_detect_seed, grid_axes_from_meta
from galilai_detect.backends import push_backend_for
from galilai_detect.backends.base import signature_mismatch
from galilai_detect.checks import check_int, is_real
from galilai_detect.conformal import check_probe_count, probes_for_top_rank
from galilai_detect.detection import Detection, unstable_detection
from galilai_detect.galilai.belief import BELIEF_RULES
from galilai_detect.galilai.calibration import calibrate_leave_one_out, calibrate_on_probes
from galilai_detect.galilai.distances import DistanceFn, resolve_distance
from galilai_detect.galilai.examination import Examiner
from galilai_detect.galilai.planner import CEMConfig
from galilai_detect.galilai.search import Experiment, RolloutCallback, learn_experiment, search_config
from galilai_detect.galilai.state import FittedGalilAI, calibration_from_state, check_replay, fitted_from_state, galilai_state
from galilai_detect.galilai.statistics import Examination, available, statistic_entry
from galilai_detect.galilai.verdict import galilai_detection
from galilai_detect.galilai.views import FIRST_PLANS, fit_views
from galilai_detect.persistence import DetectorState
from galilai_envs.distribution import TaskDistribution

__all__ = ["GalilAIDetector"]

#: The calibrated verdict's default test statistic (see :mod:`galilai_detect.galilai.statistics`).
DEFAULT_STATISTIC = "local_views_iqm"
#: Training envs per seen factor a views statistic's fit of a distribution takes by default.
VIEWS_GRID = 25


class GalilAIDetector(ActiveDetector):
    """Out-of-task-distribution detection by causal active experimentation (GalilAI).

    Args:
        search: CEM parameters of the fit's search, and of the second search unless
            ``detect_search`` is given; a :class:`CEMConfig` or a dict of its fields. Default: the
            paper's 20 x 20 when the verdict reads the learned experiment (``verdict="paper"``, a
            statistic of the learned experiment or the second search); for a statistic of the
            views alone (the default), only the 2 iterations that evaluate the views (the same
            plans the paper's search starts with: its 18 further iterations would not change a verdict).
        detect_search: CEM parameters of the paper's second search (default: ``search`` when given,
            else the paper's 20 x 20).
        distance: trajectory distance, ``"standardized"`` (default), ``"euclidean"`` or a callable
            ``(plans, envs, frames, obs_dim) -> (plans, envs, envs)``.
        belief: belief-set rule, ``"knn"`` (default), ``"cluster"`` or ``"epsilon"``.
        k: belief-set size for ``"knn"`` (at most the number of training envs).
        epsilon: radius for ``"epsilon"``.
        backend: force an experiment backend by name. Default: under the calibrated verdict, the
            env's closed-loop pushes where it has them (TriFinger: ``"mujoco-push"`` or
            ``"pybullet-push"``, :func:`~galilai_detect.backends.push_backend_for`), else the
            fastest backend that runs the env; under ``verdict="paper"``, always the fastest (the
            paper's open-loop torques). ``backend="mujoco"`` (or ``"process"`` on pybullet) keeps
            TriFinger's open-loop torques under the calibrated verdict.
        n_threads: workers of the experiment backend: threads of the MuJoCo backend, processes of
            the process pool (default: every core), at most :func:`~galilai_detect.active.max_threads`.
            Results do not depend on it.
        progress: show progress bars.
        verdict: ``"calibrated"`` (default): flag the test env when the conformal p-value of its
            ``statistic`` among in-distribution probe envs says so, which holds the
            false-positive rate at ``alpha``; ``"paper"``: the paper's rule, flag it when the
            second search leaves it alone in its cluster (no calibration, no stated rate).
        alpha: the calibrated verdict's false-positive rate, in (0, 1).
        statistic: the calibrated verdict's test statistic, a name from
            :data:`~galilai_detect.galilai.statistics.STATISTICS` (``"active"``: the calibrated
            active verification, a search at every detection and probe).
        n_probes: probe envs drawn when ``fit`` gets a :class:`~galilai_envs.TaskDistribution`
            (default :attr:`probe_count`: for a statistic of the views alone, whose probes cost
            one rollout of the views each, enough that the threshold is the 5th-highest probe or
            lower, 158 for alpha 0.05 under the conditional guarantee and 99 under the marginal
            one; for a searched statistic the fewest the guarantee allows, 45 and 19). An
            ``alpha`` whose default is more than
            :data:`~galilai_detect.active.MAX_DEFAULT_PROBES` needs ``n_probes`` given.
        guarantee: ``"conditional"`` (default): with probability at least ``1 - delta`` over the
            probes a fit draws, that fit's own false-positive rate is at most ``alpha``;
            ``"marginal"``: at most ``alpha`` on average over fits (the threshold one probe lower, and
            19 probes enough for 0.05).
        delta: the conditional guarantee's ``delta``, in (0, 1).
        grid_size: training envs per seen factor when ``fit`` gets a distribution. Default: 25 for
            a statistic of the views alone (its fit costs two search iterations, and a denser grid
            is what evens its power over the seen range: Walker2d's lightest fifth needs 25, see
            the docs' measurements); the paper's 9 otherwise.
        placement: where: ``"even"`` (the paper's evenly spaced values), ``"outcome_iqm"`` (closer
            where what most random experiments see moves fast: :mod:`~galilai_detect.galilai.placement`)
            or ``"outcome"`` (the same by one distance over all of them, the previous default).
            Default: ``"outcome_iqm"`` for a statistic of the views alone, ``"even"`` otherwise.
        n_check: held-out in-distribution envs ``fit`` draws from a distribution to report the
            fit's own false-positive rate, ``calibration.held_out`` (default: 100 for a statistic
            of the views alone, whose envs cost one rollout each; 0 for a searched statistic).

    Where the calibration's probes come from (see :meth:`fit` and :meth:`calibrate`):

    | source | how | what it guarantees | what it costs |
    |---|---|---|---|
    | a `TaskDistribution` | `fit(dist)` draws `probe_count` envs off the training grid | FPR <= alpha for test envs drawn from the distribution (conditional: for this fit, with probability 1 - delta) | one detection per probe, once per fit |
    | your envs | `calibrate(envs)` or `fit(..., probe_envs=envs)` | FPR <= alpha for test envs exchangeable with them | one detection per probe |
    | the training envs | `fit(list)` with at least `fewest_probes` envs: each held out in turn | approximately (a training env sits on the grid) | one detection per training env |

    With fewer training envs than that and no probes, ``fit`` learns the experiment and
    :meth:`detect` asks for :meth:`calibrate` first.

    Example::

        dist = TaskDistribution("GalilAI/Hopper-v0", {"mass": (0.2, 2.0)})
        detector = GalilAIDetector(alpha=0.05).fit(dist, seed=0)   # 25 training envs, 158 probes
        print(detector.calibration.held_out)                      # this fit's rate on 100 held-out envs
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
        guarantee: str = "conditional",
        delta: float = 0.1,
        grid_size: int | None = None,
        placement: str | None = None,
        n_check: int | None = None,
    ) -> None:
        self._fitted: FittedGalilAI | None = None
        if not isinstance(statistic, str):
            raise ValueError(f"statistic must be a name, got {statistic!r}")
        self._statistic = statistic_entry(statistic)
        self.statistic = statistic
        views_only = verdict == "calibrated" and self._statistic.views
        grid_size = grid_size if grid_size is not None else (VIEWS_GRID if views_only else 9)
        placement = placement if placement is not None else ("outcome_iqm" if views_only else "even")
        super().__init__(verdict=verdict, alpha=alpha, n_probes=n_probes, backend=backend, n_threads=n_threads,
                         progress=progress, guarantee=guarantee, delta=delta, grid_size=grid_size,
                         placement=placement, n_check=n_check)
        self._check_probe_budget()
        if not isinstance(belief, str) or belief not in BELIEF_RULES:
            raise ValueError(f"unknown belief rule {belief!r}; known: {list(BELIEF_RULES)}")
        if epsilon is not None and not (is_real(epsilon) and epsilon > 0):
            raise ValueError(f"epsilon must be a positive finite number, got {epsilon!r}")
        if belief == "epsilon" and epsilon is None:
            raise ValueError("belief='epsilon' needs a positive epsilon")
        given = search_config(search)
        # The views statistics read only the fit's first FIRST_PLANS plans: a default fit for them
        # runs only the iterations that evaluate those (the same plans a 20-iteration search starts with).
        self.search = given or (self._views_search() if self._reads_views_only else CEMConfig())
        self.detect_search = search_config(detect_search, "detect_search") or given or CEMConfig()
        self.distance = distance
        self._distance_fn = resolve_distance(distance)
        self.belief = belief
        self.k = check_int("k", k)
        self.epsilon = epsilon

    # -- public API ------------------------------------------------------------------------------
    @property
    def fitted(self) -> FittedGalilAI:
        """What :meth:`fit` learned; ``RuntimeError`` before it."""
        self._require_fitted()
        assert self._fitted is not None
        return self._fitted

    @property
    def experiment(self) -> Experiment:
        """The experiment learned by :meth:`fit` (the belief function)."""
        return self.fitted.experiment

    @property
    def probe_count(self) -> int:
        """Probes ``fit`` draws from a :class:`~galilai_envs.TaskDistribution`.

        A conformal verdict holds its false-positive rate on average over the probes drawn; how
        far one fit's rate strays from ``alpha`` shrinks as the probes grow. With cheap probes the
        default takes ``5 / alpha - 1`` (the threshold is then the 5th-highest probe statistic).
        """
        return super().probe_count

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
            probe_envs: in-distribution envs to calibrate on, under either verdict, as
                :meth:`calibrate` would (with ``verdict="paper"`` the verdict stays the paper's and
                detections report the p-value).

        Raises:
            ValueError: fewer than two training envs, envs of different kinds, or probes too
                few for ``alpha`` or of another kind (another robot, spaces or control timing;
                under either verdict; all before any rollout); a training env
                whose simulation diverged under every experiment the search tried (a plan that
                makes some env diverge is only scored worst), or a probe env that diverged
                under the learned experiments. The message names the env; the detector is
                left as it was.
        """
        return self._run_fit(train_envs, seed, probe_envs, on_rollout=on_rollout)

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
        return self._run_calibrate(envs)

    def examine(self, test_env: gym.Env, seed: int | None = None, second_search: bool = True,
                verify: bool = False) -> Examination | None:
        """Everything a detection computes before its verdict (``None``: the experiment made the
        test env's simulation diverge, which it did in no training env).

        ``seed`` overrides the second search's seed (default: derived from the fit seed, so the
        same fitted detector examines the same env the same way every time). ``second_search=False``
        stops after the learned experiment (enough for the first-stage statistics); ``verify=True``
        also runs the active verification (what the ``"active"`` statistic reads).
        """
        seed = check_detect_seed(seed, "examine")
        fitted = self.fitted
        cls = fitted.backend
        if not cls.supports(test_env):
            raise ValueError(f"the test env ({type(test_env.unwrapped).__name__}) cannot run on the "
                             f"{cls.name!r} backend the detector was fitted with")
        test_copy = cls.copy_env(test_env)
        if cls.signature(test_copy) != fitted.signature():
            raise ValueError(signature_mismatch(cls.signature(test_copy), fitted.signature()))
        return self._examiner.examine(fitted, test_copy, fitted.seed if seed is None else seed,
                                      second_search=second_search, verify=verify)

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
        return super().detect(test_env, seed)

    @property
    def _reads_views_only(self) -> bool:
        """Whether the verdict reads the fit's views and never its learned experiment."""
        return self.verdict == "calibrated" and self._statistic.views

    @staticmethod
    def _views_search() -> CEMConfig:
        paper = CEMConfig()
        return replace(paper, n_iterations=-(-FIRST_PLANS // paper.n_plans))

    # -- the hooks of ActiveDetector ---------------------------------------------------------------
    def _is_fitted(self) -> bool:
        return self._fitted is not None

    def _default_probe_count(self) -> int:
        """For a statistic of the learned experiments alone, whose probes cost one rollout each,
        enough that the 5th-highest probe sets the threshold; for a second-search one the fewest
        ``alpha`` allows."""
        if self._statistic.second_search or self._statistic.verify or self.fewest_probes > MAX_DEFAULT_PROBES:
            return self.fewest_probes  # (the last: refused by the probe budget's check anyway)
        return probes_for_top_rank(self.alpha, self.calibration_delta, 5)

    def _default_check_count(self) -> int:
        """For a statistic whose probes cost one rollout of the views each, 100 held-out envs; none
        for a searched one (each would cost a detection's search)."""
        return 0 if self._statistic.second_search or self._statistic.verify else 100

    def _default_backend(self, env: gym.Env) -> str | None:
        """The calibrated verdict experiments with pushes where the env offers them (TriFinger:
        :func:`~galilai_detect.backends.push_backend_for`), which detect its block mass, damping
        and perception shifts where open-loop torques miss many (the docs' TriFinger results); the
        paper's verdict keeps the paper's open-loop torques."""
        return push_backend_for(env) if self.verdict == "calibrated" else None

    @property
    def _examiner(self) -> Examiner:
        return Examiner(self._distance_fn, self.belief, self.k, self.epsilon, self.detect_search, self.n_threads,
                        self.progress)

    def _fit(self, train_envs: list[gym.Env], probe_envs: Sequence[gym.Env] | None, source: str | None, seed: int,
             on_rollout: RolloutCallback | None = None) -> None:
        backend_cls, copies = self._training_copies(train_envs)
        probes = None
        if probe_envs is not None:  # under either verdict, as calibrate(probe_envs) would (checked before any rollout)
            probes = self._probe_copies(backend_cls, copies[0], probe_envs)
        elif self.verdict != "calibrated":
            source = None  # without probes, the paper's verdict is not calibrated at fit
        elif len(copies) >= self.fewest_probes:
            source = "leave-one-out"
        experiment = learn_experiment(backend_cls, copies, train_envs, self.search, seed, distance=self._distance_fn,
                                      n_threads=self.n_threads, progress=self.progress, on_rollout=on_rollout)
        required = self.statistic if self._reads_views_only else None
        views = fit_views(backend_cls, copies, experiment, train_envs, self.n_threads, required)
        # The calibration examines probes with the new fit (a failure restores the old: see ActiveDetector).
        self._fitted, self._calibration = FittedGalilAI(backend_cls, tuple(copies), experiment, seed, views), None
        if source == "leave-one-out":
            self._calibration = calibrate_leave_one_out(self._examiner, self._fitted, self._statistic, self.alpha,
                                                        train_envs)
        elif probes is not None and probe_envs is not None and source is not None:
            self._calibration = calibrate_on_probes(self._examiner, self._fitted, self._statistic, self.alpha, probes,
                                                    source, probe_envs)

    def _probe_copies(self, backend_cls: Any, reference: Any, envs: Sequence[gym.Env]) -> Sequence[Any]:
        """The probes' copies, made one at a time as the calibration reads them (:class:`LazyCopies`).
        A list of envs is checked whole first, so a bad one is refused before any rollout; probes
        drawn from the distribution (a :class:`LazyEnvs`) are checked as they are made."""
        check_probe_count(len(envs), self.alpha)
        return self._lazy_copies(backend_cls, envs, backend_cls.signature(reference))

    def _calibrate(self, envs: list[gym.Env], source: str, **options: Any) -> None:
        fitted = self.fitted
        copies = self._probe_copies(fitted.backend, fitted.copies[0], envs)
        self._calibration = calibrate_on_probes(self._examiner, fitted, self._statistic, self.alpha, copies, source,
                                                envs)

    def _detect(self, test_env: gym.Env, seed: int | None) -> Detection:
        calibration = self._calibration
        # The calibration's own statistic: the probes were scored with it.
        entry = statistic_entry(calibration.statistic if self.verdict == "calibrated" and calibration is not None
                                  else "isolation")
        ex = self.examine(test_env, seed, second_search=self.verdict == "paper" or entry.second_search,
                          verify=entry.verify)
        if ex is None:
            p = calibration.p_value(float("inf")) if calibration is not None else None
            return unstable_detection(entry.name, p, verdict=self.verdict)
        return galilai_detection(ex, available(ex), entry.name, self.verdict, calibration, self.experiment,
                                 self.detect_search.n_iterations)

    # -- state and persistence (no pickle: JSON, .npz and the backend's own model files) ---------
    def get_state(self) -> DetectorState:
        """The fitted detector as plain data (see :mod:`galilai_detect.persistence`)."""
        fitted = self.fitted
        if not isinstance(self.distance, str):
            raise ValueError("a detector with a custom distance callable has no plain state; use a named distance")
        state = galilai_state(fitted, self._calibration, self.get_params())
        state.meta.update(self._grid_axes_meta())
        return state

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
        detector = cls._from_params(state)
        if "guarantee" not in state.params:  # saved before the conditional guarantee: marginal, as it was fitted
            detector.guarantee = "marginal"
        detector._fitted = fitted_from_state(state, detector.search, detector.n_threads)
        detector._calibration = calibration_from_state(state, detector.alpha)
        detector.grid_axes = grid_axes_from_meta(state.meta, len(state.copies))
        return detector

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
        check_replay(self.fitted, self.n_threads)

    def get_params(self) -> dict[str, Any]:
        """The constructor arguments, JSON-ready (a callable distance is given by its name)."""
        return {
            "search": asdict(self.search), "detect_search": asdict(self.detect_search),
            "distance": self.distance if isinstance(self.distance, str) else getattr(self.distance, "__name__", "custom"),
            "belief": self.belief, "k": self.k, "epsilon": self.epsilon, "backend": self.backend,
            "n_threads": self.n_threads, "progress": self.progress, "verdict": self.verdict, "alpha": self.alpha,
            "statistic": self.statistic, "n_probes": self.n_probes, "guarantee": self.guarantee, "delta": self.delta,
            "grid_size": self.grid_size, "placement": self.placement,
            "n_check": self.n_check,
        }

    def __repr__(self) -> str:
        state = "fitted" if self.is_fitted else "unfitted"
        verdict = self.verdict if self.verdict == "paper" else f"calibrated, alpha={self.alpha}, {self.statistic}"
        return f"GalilAIDetector(belief={self.belief!r}, k={self.k}, verdict={verdict}, {state})"
