"""The base of the active detectors (GalilAI and the PNN): what they share, written once.

An active detector acts in black-box copies of the training envs, and its calibrated verdict is a
split-conformal test (:mod:`galilai_detect.conformal`) among in-distribution probe envs. The
public methods live here and check their arguments once; a subclass implements the private hooks:

| public | hook | what the subclass does |
|---|---|---|
| `fit(train_envs, seed, probe_envs)` | `_fit(train_envs, probe_envs, source, seed)` | learn, then calibrate |
| `calibrate(envs)` | `_calibrate(envs, source, **options)` | set the verdict from probe envs |
| `detect(test_env, seed)` | `_detect(test_env, seed)` | examine the test env and give the verdict |
| `is_fitted` | `_is_fitted` | whether `fit` has run |

Shared here: the checks of ``verdict``, ``alpha``, ``n_probes``, ``backend``, ``n_threads`` and
``progress`` (and the bounds on what they may cost: :data:`MAX_DEFAULT_PROBES`,
:func:`max_threads`), the step from a :class:`~galilai_envs.TaskDistribution` to its training grid
and probes, the error of a calibrated verdict without probes, and the one rule for a failure: a
``fit`` or ``calibrate`` that raises leaves the detector exactly as it was.
"""

from __future__ import annotations

import os
from abc import ABC, abstractmethod
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import replace
from typing import Any, TypeVar

import gymnasium as gym
import numpy as np

from galilai_detect.backends import BACKENDS, ExperimentBackend, backend_for, check_backend_name
from galilai_detect.backends.base import LazyCopies, copy_like
from galilai_detect.checks import check_bool, check_optional_int
from galilai_detect.conformal import Calibration, RateEstimate, check_alpha, check_delta, fewest_probes, min_probes
from galilai_detect.detection import Detection
from galilai_detect.fit_cache import fit_cache
from galilai_detect.persistence import DetectorState, Persistent, check_number
from galilai_detect.galilai.placement import PLACEMENTS, even_axes, outcome_axes
from galilai_detect.galilai.planner import CEMConfig
from galilai_detect.galilai.search import experiment_hold, training_copies
from galilai_detect.seeding import Stream, derive_seed, make_rng, resolve_seed
from galilai_envs.distribution import LazyEnvs, TaskDistribution

__all__ = ["ActiveDetector", "VERDICTS", "GUARANTEES", "MAX_DEFAULT_PROBES", "THREADS_PER_CORE", "MIN_MAX_THREADS", "max_threads",
           "check_threads", "check_detect_seed", "grid_axes_from_meta"]

#: ``verdict=`` values: a conformal test at a false-positive rate ``alpha``, or the paper's rule.
VERDICTS = ("calibrated", "paper")
#: ``guarantee=`` values: the calibrated verdict's rate on average over probe draws, or for this fit
#: with probability ``1 - delta``.
GUARANTEES = ("marginal", "conditional")
#: The most probe envs a default probe count may plan: each probe is one detection (a fit of a
#: small alpha would otherwise make billions of envs). Above it, pass ``n_probes`` explicitly.
MAX_DEFAULT_PROBES = 10_000
#: ``n_threads`` is at most :func:`max_threads`: this many per core, and never less than
#: :data:`MIN_MAX_THREADS` (so a save made on a larger machine still loads on a smaller one).
THREADS_PER_CORE = 8
MIN_MAX_THREADS = 64

D = TypeVar("D", bound="ActiveDetector")


def max_threads() -> int:
    """The most workers ``n_threads`` may ask for on this machine (each costs a simulator's memory)."""
    return max(MIN_MAX_THREADS, THREADS_PER_CORE * (os.cpu_count() or 1))


def check_threads(n_threads: Any) -> int | None:
    """``n_threads`` as a positive int or ``None``; ``ValueError`` above :func:`max_threads`."""
    n_threads = check_optional_int("n_threads", n_threads)
    if n_threads is not None and n_threads > max_threads():
        raise ValueError(f"n_threads={n_threads} is more than {max_threads()} (the most this machine allows: "
                         f"{THREADS_PER_CORE} per core, at least {MIN_MAX_THREADS}); each worker holds a copy of "
                         "the simulator: pass fewer, or None for one per core")
    return n_threads


def grid_axes_from_meta(meta: Any, n_train: int | None = None) -> dict[str, list[float]] | None:
    """The training values per seen factor stored in a state's ``meta`` (``None``: the fit was on a
    list of envs, or the save predates them); ``ValueError`` unless they are a mapping of factor
    names to at least two finite values each, whose grid has ``n_train`` envs where that is given."""
    axes = meta.get("grid_axes") if isinstance(meta, dict) else None
    if axes is None:
        return None
    if not isinstance(axes, dict) or not axes:
        raise ValueError(f"grid_axes must map seen factors to their training values, got {axes!r}")
    checked = {}
    for name, values in axes.items():
        if not isinstance(values, list) or len(values) < 2:
            raise ValueError(f"grid_axes[{name!r}] must be a list of at least two values, got {values!r}")
        checked[name] = [check_number(v, f"grid_axes[{name!r}]") for v in values]
    size = int(np.prod([len(v) for v in checked.values()]))
    if n_train is not None and size != n_train:
        raise ValueError(f"grid_axes make a grid of {size} training envs, the state has {n_train}")
    return checked


def check_detect_seed(seed: Any, call: str = "detect") -> int | None:
    """``call``'s ``seed`` (``detect``'s, or another examination's): ``None`` or a non-negative int;
    ``ValueError`` naming it otherwise (even where the verdict's statistic would not use it)."""
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0):
        raise ValueError(f"{call}'s seed must be None or a non-negative int, got {seed!r}")
    return None if seed is None else int(seed)


class ActiveDetector(Persistent, ABC):
    """What GalilAI and the PNN share: public methods here, private hooks in the subclasses.

    Args:
        verdict: one of :data:`VERDICTS`.
        alpha: the calibrated verdict's false-positive rate, in (0, 1).
        n_probes: probe envs ``fit`` draws from a :class:`~galilai_envs.TaskDistribution`
            (default :attr:`probe_count`); at least ``min_probes(alpha)`` (with ``delta``,
            ``min_probes_conditional(alpha, delta)``).
        backend: force an experiment backend by name (default: the fastest that runs the env).
        n_threads: workers of the experiment backend (default: every core), at most :func:`max_threads`.
        progress: show progress bars.
        guarantee: what the calibrated verdict's rate holds for, one of :data:`GUARANTEES`:
            ``"marginal"``, at most ``alpha`` on average over probe draws; ``"conditional"``, with
            probability at least ``1 - delta`` over the probes drawn, this fit's own rate is at
            most ``alpha`` (the threshold is a higher probe: see :class:`~galilai_detect.conformal.Calibration`).
        delta: the conditional guarantee's ``delta``, in (0, 1).
        grid_size: training envs per seen factor when ``fit`` gets a distribution; the paper's is 9.
        placement: where ``fit`` puts them, one of :data:`~galilai_detect.galilai.placement.PLACEMENTS`:
            ``"even"``, evenly spaced values (:meth:`~galilai_envs.TaskDistribution.grid_envs`,
            the paper's); ``"outcome_iqm"``, spaced evenly in what a few random experiments see,
            by the interquartile mean over them of their distances
            (:func:`~galilai_detect.galilai.placement.outcome_axes`, seeded from the fit's seed);
            ``"outcome"``, the same by one distance over all of them (the previous default).
        n_check: held-out in-distribution envs ``fit`` draws from a distribution, after the
            probes, to report this fit's own false-positive rate with an exact interval
            (``calibration.held_out``); 0: none (default: :attr:`check_count`).

    Raises:
        ValueError: any argument out of its range, and (calibrated verdict) an ``alpha`` whose
            default probe count exceeds :data:`MAX_DEFAULT_PROBES` unless ``n_probes`` is given;
            all before anything is allocated.
    """

    def __init__(self, *, verdict: str, alpha: float, n_probes: int | None, backend: str | None,
                 n_threads: int | None, progress: bool, guarantee: str = "marginal", delta: float = 0.1,
                 grid_size: int = 9, placement: str = "even", n_check: int | None = 0) -> None:
        if not isinstance(verdict, str) or verdict not in VERDICTS:
            raise ValueError(f"unknown verdict {verdict!r}; known: {list(VERDICTS)}")
        self.verdict = verdict
        self.alpha = check_alpha(alpha)
        if not isinstance(guarantee, str) or guarantee not in GUARANTEES:
            raise ValueError(f"unknown guarantee {guarantee!r}; known: {list(GUARANTEES)}")
        self.guarantee = guarantee
        self.delta = check_delta(delta)
        self.n_probes = check_optional_int("n_probes", n_probes)
        if self.n_probes is not None and self.n_probes < self.fewest_probes:
            raise ValueError(f"alpha={self.alpha}{self._guarantee_words} needs at least {self.fewest_probes} probes, "
                             f"n_probes={self.n_probes}")
        self.grid_size = check_optional_int("grid_size", grid_size)
        if self.grid_size is None or self.grid_size < 2:
            raise ValueError(f"grid_size must be an int of at least 2 (training envs per seen factor), got {grid_size!r}")
        if not isinstance(placement, str) or placement not in PLACEMENTS:
            raise ValueError(f"unknown placement {placement!r}; known: {list(PLACEMENTS)}")
        self.placement = placement
        self.n_check = check_optional_int("n_check", n_check, minimum=0)
        self.grid_axes: dict[str, list[float]] | None = None  # the last fit(dist)'s training values per factor
        check_backend_name(backend)
        self.backend = backend
        self.n_threads = check_threads(n_threads)
        self.progress = check_bool("progress", progress)
        self._calibration: Calibration | None = None

    def _check_probe_budget(self) -> None:
        """``ValueError`` when a calibrated verdict's default probe count is more than
        :data:`MAX_DEFAULT_PROBES`; subclasses call it once the settings it depends on are set."""
        if self.verdict != "calibrated" or self.n_probes is not None:
            return
        count = self._default_probe_count()
        if count > MAX_DEFAULT_PROBES:
            raise ValueError(f"alpha={self.alpha} means {count:,} probe envs when fitting a TaskDistribution (one "
                             f"detection each), more than {MAX_DEFAULT_PROBES:,}: pass n_probes explicitly (at least "
                             f"{min_probes(self.alpha):,}) if you mean it, or use a larger alpha")

    # -- public API ------------------------------------------------------------------------------
    @property
    def is_fitted(self) -> bool:
        return self._is_fitted()

    @property
    def calibration(self) -> Calibration | None:
        """The probe statistics of the calibrated verdict (``None`` until calibrated)."""
        return self._calibration

    @property
    def uses_calibration(self) -> bool:
        """Whether the verdict reads what :meth:`calibrate` sets: the calibrated verdict does; the
        paper's verdict by default not (a calibration then only adds p-values to ``info``), so a
        caller with probes to spare, such as the benchmark, may skip :meth:`calibrate`. A
        subclass whose paper verdict does read it says so."""
        return self.verdict == "calibrated"

    @property
    def calibration_delta(self) -> float | None:
        """The ``delta`` the calibrations hold to (``None``: the marginal guarantee, or the paper's
        verdict, whose calibration only reports p-values)."""
        return self.delta if self.guarantee == "conditional" and self.verdict == "calibrated" else None

    @property
    def fewest_probes(self) -> int:
        """The fewest probes the verdict's guarantee allows: ``min_probes(alpha)``, or for the
        conditional one :func:`~galilai_detect.conformal.min_probes_conditional`."""
        return fewest_probes(self.alpha, self.calibration_delta)

    @property
    def _guarantee_words(self) -> str:
        return "" if self.calibration_delta is None else f" with the conditional guarantee (delta={self.delta})"

    @property
    def check_count(self) -> int:
        """Held-out envs ``fit`` draws from a distribution to estimate the fit's own rate: ``n_check``,
        or the detector's default (none unless the detector says otherwise)."""
        return self.n_check if self.n_check is not None else self._default_check_count()

    def check(self, envs: Sequence[gym.Env]) -> RateEstimate:
        """The share of ``envs`` (in-distribution envs the detector never saw) it flags: its own
        false-positive rate, with an exact interval (``str()`` of the result prints both).

        ``RuntimeError`` as :meth:`detect`; ``ValueError`` for no envs.
        """
        envs = envs if isinstance(envs, Sequence) else list(envs)  # a LazyEnvs stays lazy: one env at a time
        if not envs:
            raise ValueError("check needs at least one in-distribution env")
        return RateEstimate(sum(self.detect(env).is_ootd for env in envs), len(envs))

    @property
    def probe_count(self) -> int:
        """Probes ``fit`` draws from a :class:`~galilai_envs.TaskDistribution`: ``n_probes``, or the
        detector's default (the fewest ``alpha`` allows unless the detector says otherwise)."""
        return self.n_probes if self.n_probes is not None else self._default_probe_count()

    def fit(self: D, train_envs: Sequence[gym.Env] | TaskDistribution, seed: int | None = None,
            probe_envs: Sequence[gym.Env] | None = None) -> D:
        """Learn from ``train_envs`` (a list, or a :class:`~galilai_envs.TaskDistribution`: its
        grid, and with the calibrated verdict probes drawn off it), then calibrate; return ``self``.

        A fit that raises leaves the detector as it was (fitted as before, or unfitted). With the
        environment variable ``GALILAI_FIT_CACHE`` set to a folder, a fit of a distribution with a
        given seed is saved there and the same fit asked for again is loaded (:mod:`galilai_detect.fit_cache`).
        """
        return self._run_fit(train_envs, seed, probe_envs)

    def calibrate(self: D, envs: Sequence[gym.Env]) -> D:
        """Calibrate the fitted detector's verdict on in-distribution probe ``envs``; return ``self``.

        A calibration that raises (too few probes, a probe that diverged) keeps the one in force.
        """
        return self._run_calibrate(envs)

    def detect(self, test_env: gym.Env, seed: int | None = None) -> Detection:
        """The verdict on ``test_env`` (``RuntimeError`` before :meth:`fit`, or with the calibrated
        verdict before any calibration; ``ValueError`` for a ``seed`` other than ``None`` or a
        non-negative int, whether or not the verdict's statistic uses it)."""
        seed = check_detect_seed(seed)
        self._ready_to_detect()
        return self._detect(test_env, seed)

    def _ready_to_detect(self) -> None:
        """``RuntimeError`` before :meth:`fit`, or with the calibrated verdict before any calibration."""
        self._require_fitted()
        if self.verdict == "calibrated" and self._calibration is None:
            raise RuntimeError(f"the calibrated verdict needs in-distribution probes: call calibrate(envs) with at "
                               f"least {min_probes(self.alpha)} envs, fit a TaskDistribution, or use verdict='paper'")

    # -- what the public methods share ------------------------------------------------------------
    def _run_fit(self: D, train_envs: Sequence[gym.Env] | TaskDistribution, seed: int | None,
                 probe_envs: Sequence[gym.Env] | None, **options: Any) -> D:
        # a fit watched by a callback (on_rollout) must roll out: not cached
        cache = None if any(v is not None for v in options.values()) else fit_cache(self, train_envs, seed, probe_envs)
        seed = resolve_seed(seed)
        with self._unchanged_on_failure():
            if cache is not None and cache.load_into(self):
                return self
            envs, probes, source = self._grid_and_probes(train_envs, probe_envs, seed)
            self._fit(envs, probes, source, seed, **options)
            self._condition_calibration()
            if isinstance(train_envs, TaskDistribution) and self._calibration is not None and self.check_count:
                held_out = self.check(train_envs.probe_envs(self.check_count, seed=derive_seed(seed, Stream.CHECK),
                                                            axes=self.grid_axes, lazy=True))
                self._calibration = replace(self._calibration, held_out=held_out)
            if cache is not None:
                cache.store(self)
        return self

    def _run_calibrate(self: D, envs: Sequence[gym.Env], **options: Any) -> D:
        self._require_fitted()
        with self._unchanged_on_failure():
            self._calibrate(list(envs), "user", **options)
            self._condition_calibration()
        return self

    def _condition_calibration(self) -> None:
        """The new calibration with the detector's guarantee (the hooks build it marginal)."""
        delta = self.calibration_delta
        if self._calibration is not None and self._calibration.delta != delta:
            n = len(self._calibration.probe_statistics)
            if delta is not None and n < self.fewest_probes:
                raise ValueError(f"alpha={self.alpha}{self._guarantee_words} needs at least {self.fewest_probes} "
                                 f"probes (a rate that holds for this fit with probability {1 - delta}), got {n}: give "
                                 "more, or guarantee='marginal' (a rate that holds on average over probe draws)")
            self._calibration = replace(self._calibration, delta=delta)

    def _grid_and_probes(self, train_envs: Sequence[gym.Env] | TaskDistribution,
                         probe_envs: Sequence[gym.Env] | None,
                         seed: int) -> tuple[list[gym.Env], Sequence[gym.Env] | None, str | None]:
        """The training envs (a distribution's grid), the probes and where they come from: the
        user's, or (calibrated verdict) :attr:`probe_count` drawn from the distribution off its grid
        (a :class:`~galilai_envs.distribution.LazyEnvs`: each made when the calibration reaches it)."""
        dist = train_envs if isinstance(train_envs, TaskDistribution) else None
        self.grid_axes = self._place(dist, seed) if dist is not None else None
        envs = list(dist.envs_at(dist.grid_from_axes(self.grid_axes)) if dist is not None else train_envs)
        if probe_envs is not None:
            return envs, list(probe_envs), "user"
        if dist is not None and self.verdict == "calibrated":
            return envs, dist.probe_envs(self.probe_count, seed=derive_seed(seed, Stream.CALIBRATE),
                                         axes=self.grid_axes, lazy=True), "distribution"
        return envs, None, None

    def _place(self, dist: TaskDistribution, seed: int) -> dict[str, list[float]]:
        """The training values per seen factor of a fit of ``dist`` (see ``placement``)."""
        if self.placement == "even":
            return even_axes(dist, self.grid_size)
        search = getattr(self, "search", None) or CEMConfig()  # both detectors' experiments are the search's
        env = dist.make()
        try:
            hold, backend_cls = experiment_hold(search, env), self._backend_for(env)
        finally:
            env.close()
        return outcome_axes(dist, self.grid_size, backend_cls, make_rng(seed, Stream.PLACE), search.n_actions, hold,
                            self.n_threads, robust=self.placement == "outcome_iqm")

    @staticmethod
    def _lazy_copies(backend_cls: type[ExperimentBackend], envs: Sequence[gym.Env], signature: tuple) -> LazyCopies:
        """The probes' copies, made one at a time as a calibration reads them (:class:`LazyCopies`).
        A list of envs is checked whole first, so a bad one is refused before any rollout; probes
        drawn from a distribution (a :class:`~galilai_envs.distribution.LazyEnvs`) are checked as
        they are made."""
        if not isinstance(envs, LazyEnvs):
            for i, env in enumerate(envs):
                copy_like(backend_cls, [env], signature, start=i)  # checked, then dropped
        return LazyCopies(backend_cls, envs, signature)

    def _backend_for(self, env: gym.Env) -> type[ExperimentBackend]:
        """The backend this detector's experiments run on for ``env`` (:meth:`_backend_name`)."""
        return backend_for(env, self._backend_name(env))

    def _backend_name(self, env: gym.Env) -> str | None:
        """``backend`` if named, else the detector's own default for ``env``
        (:meth:`_default_backend`); ``None``: the fastest that runs it."""
        return self.backend if self.backend is not None else self._default_backend(env)

    def _training_copies(self, train_envs: Sequence[gym.Env]) -> tuple[type[ExperimentBackend], list[Any]]:
        """:func:`~galilai_detect.galilai.search.training_copies` on the backend :meth:`_backend_name`
        picks for the first training env (too few envs: refused there, before any rollout)."""
        return training_copies(train_envs, self._backend_name(train_envs[0]) if train_envs else self.backend)

    def _default_backend(self, env: gym.Env) -> str | None:
        """The backend ``backend=None`` means for ``env`` (``None``: the fastest that runs it)."""
        return None

    @contextmanager
    def _unchanged_on_failure(self) -> Iterator[None]:
        """Restore every attribute of the detector if the block raises (the fit or calibration in
        force stays; hooks assign new objects, never change the old ones in place)."""
        saved = dict(vars(self))
        try:
            yield
        except BaseException:
            vars(self).clear()
            vars(self).update(saved)
            raise

    def _require_fitted(self) -> None:
        if not self._is_fitted():
            raise RuntimeError(f"call fit(train_envs) first: the {type(self).__name__} is not fitted")

    def _grid_axes_meta(self) -> dict[str, Any]:
        """The state's entry of the last ``fit(dist)``'s training values (``get_state`` adds it to its
        meta, ``from_state`` reads it back with :func:`grid_axes_from_meta`)."""
        return {"grid_axes": self.grid_axes}

    @classmethod
    def _from_params(cls: type[D], state: DetectorState) -> D:
        """An unfitted detector of ``state``'s parameters (``ValueError`` for an unknown backend or
        parameters the constructor refuses): the first step of every ``from_state``."""
        if state.backend not in BACKENDS:
            raise ValueError(f"unknown backend {state.backend!r}; known: {sorted(BACKENDS)}")
        try:
            return cls(**state.params)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"invalid parameters: {exc}") from exc

    # -- hooks -------------------------------------------------------------------------------------
    def _default_probe_count(self) -> int:
        """Probes drawn from a distribution when ``n_probes`` is not given."""
        return self.fewest_probes

    def _default_check_count(self) -> int:
        """Held-out envs drawn from a distribution when ``n_check`` is not given."""
        return 0

    @abstractmethod
    def _is_fitted(self) -> bool: ...

    @abstractmethod
    def _fit(self, train_envs: list[gym.Env], probe_envs: Sequence[gym.Env] | None, source: str | None, seed: int,
             **options: Any) -> None: ...

    @abstractmethod
    def _calibrate(self, envs: list[gym.Env], source: str, **options: Any) -> None: ...

    @abstractmethod
    def _detect(self, test_env: gym.Env, seed: int | None) -> Detection: ...
