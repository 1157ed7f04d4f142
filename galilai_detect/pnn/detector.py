"""``PNNDetector``: the paper's probabilistic-ensemble baseline.

Data: the transitions of the first-round experiments in the training envs (every plan GalilAI's
first CEM search evaluates: :func:`~galilai_detect.galilai.search.learn_experiment`, with the same
seed); for a test env, the same action sequences rolled out there. One
ensemble is fitted on the training transitions, one on the test env's; the score is
``KL(f_test || f_train)`` averaged over the test transitions' inputs.

Cost: a test model per probe and per test env, each trained as the training model is (the
paper's method). ``test_epochs`` and ``warm_start`` are named departures from it that make the
test models cheaper; ``stack`` trains several test models as one stack (a calibration's, and those
of :meth:`PNNDetector.detect_many`: the same models, per member the same updates, what an
accelerator needs to be busy); ``device`` puts every model on a torch device.

Two verdicts. ``"calibrated"`` (default), as GalilAI's: the conformal p-value of the score among
held-out in-distribution probe envs, flagged at most ``alpha``. ``"paper"``: flagged above a
threshold, the mean score of in-distribution envs over calibration seeds that the evaluation
never uses (the paper: 5); without envs given, those are training envs themselves, whose
transitions are part of the training model's data, which biases that threshold low (more false
positives).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tqdm.auto import tqdm

from galilai_detect.active import ActiveDetector, check_detect_seed, grid_axes_from_meta
from galilai_detect.backends import BACKENDS, ExperimentBackend, Trajectories
from galilai_detect.backends.base import signature_mismatch
from galilai_detect.checks import check_int, is_int, is_real
from galilai_detect.conformal import Calibration, check_probe_count
from galilai_detect.detection import Detection, check_stable, unstable_detection
from galilai_detect.galilai.planner import CEMConfig, expand_plan
from galilai_detect.galilai.search import learn_experiment, search_config
from galilai_detect.persistence import DetectorState, check_number, state_array, state_value
from galilai_detect.pnn.data import transitions_from_rollouts
from galilai_detect.pnn.ensemble import ProbabilisticEnsemble, ensemble_from_state, ensemble_state, fit_ensembles
from galilai_detect.pnn.kl import kl_score
from galilai_detect.pnn.training import check_fit_arguments, check_hyperparameters
from galilai_detect.seeding import Stream, derive_seed
from galilai_detect.torch_device import check_device, device_name
from galilai_detect.torch_threads import DEFAULT_TORCH_THREADS, check_torch_threads, torch_threads
from galilai_envs.distribution import TaskDistribution

__all__ = ["PNNDetector"]

_MODEL = "model."  # prefix of the ensemble's tensors among the state's arrays


class PNNDetector(ActiveDetector):
    """Out-of-task-distribution detection by comparing learnt dynamics models (the PNN baseline).

    Args:
        search: CEM parameters of the first-round search that generates the experiments (the
            same as GalilAI's by default, so both detectors see the same actions).
        ensemble_size: members of each ensemble (the paper: M = 10).
        hidden_sizes: hidden-layer widths of every member (not given in the paper).
        epochs: training epochs of each ensemble (the paper: 40).
        batch_size: minibatch size (not given in the paper).
        lr: Adam's learning rate (the paper: 1e-3).
        calibration_seeds: ``verdict="paper"``: held-out seeds averaged for the threshold (the paper: 5).
        calibration_envs: ``verdict="paper"``: how many envs (of the training envs, or of those given
            to :meth:`calibrate`) probe the threshold.
        threshold: ``verdict="paper"``: a fixed threshold instead of calibration.
        backend: as for :class:`~galilai_detect.GalilAIDetector`.
        n_threads: as for :class:`~galilai_detect.GalilAIDetector`.
        progress: as for :class:`~galilai_detect.GalilAIDetector`.
        verdict: ``"calibrated"`` (default): flag the test env when the conformal p-value of its KL
            among in-distribution probe envs (one model each, never the training envs) is at most
            ``alpha``, as GalilAI's calibrated verdict does; ``"paper"``: flag it above the mean KL
            of probes over ``calibration_seeds`` seeds (by default the training envs themselves).
        alpha: the calibrated verdict's false-positive rate, in (0, 1).
        n_probes: probe envs drawn when ``fit`` gets a :class:`~galilai_envs.TaskDistribution`
            (default: the fewest the guarantee allows, 19 for 0.05; more than
            :data:`~galilai_detect.active.MAX_DEFAULT_PROBES` only when given).
        guarantee: ``"marginal"`` (default: each probe costs a model) or ``"conditional"``, as for
            :class:`~galilai_detect.GalilAIDetector` (45 probes for 0.05 with ``delta=0.1``).
        delta: the conditional guarantee's ``delta``.
        torch_threads: torch threads of every model's training and KL score (default 1, fastest
            for networks this small; ``None``: torch's own setting). ``n_threads`` is the experiment
            backend's workers, a separate setting. See :mod:`galilai_detect.torch_threads`.
        device: the torch device every model trains and scores on (``"cpu"``, ``"cuda:0"``, a
            :class:`torch.device`); the same seed gives the CPU's models there, to float32
            roundoff. The experiments' rollouts stay on the CPU. See :mod:`galilai_detect.torch_device`.
        stack: train several test models as one stack of members
            (:func:`~galilai_detect.pnn.fit_ensembles`) instead of one after another: a
            calibration's (one per probe env and seed) and :meth:`detect_many`'s (one per test
            env; the benchmark harness then detects a unit's cells together). Each member gets
            the updates it would alone, so the scores are the same to float roundoff (an
            elementwise kernel may round a row differently where it falls in a larger tensor:
            relative differences of about 1e-7 measured). ``None`` (default): stacked on any
            device but the CPU, where one model at a time is as fast or faster.
        test_epochs: *A departure from the paper's method*: the epochs of every test model (the
            probes' and the test envs'), ``None`` (default): ``epochs``, the paper's. Fewer make
            each detection and calibration proportionally cheaper, and the test models less
            converged.
        warm_start: *A departure from the paper's method*: start every test model from the
            training model (its weights, log-variance bounds and normalisation) instead of fresh
            weights, then train it ``test_epochs`` epochs on the test env's data. Default False.

    With ``verdict="calibrated"`` the probes come from ``fit(dist)`` (drawn off the training grid),
    ``fit(..., probe_envs=envs)`` or :meth:`calibrate`; with a plain list of training envs and no
    probes, :meth:`detect` asks for :meth:`calibrate` first (holding the training envs out one at a
    time would mean one training model per env).
    """

    def __init__(self, search: CEMConfig | Mapping[str, Any] | None = None, ensemble_size: int = 10,
                 hidden_sizes: Sequence[int] = (200, 200), epochs: int = 40, batch_size: int = 256,
                 lr: float = 1e-3, calibration_seeds: int = 5, calibration_envs: int = 3,
                 threshold: float | None = None, backend: str | None = None, n_threads: int | None = None,
                 progress: bool = True, verdict: str = "calibrated", alpha: float = 0.05,
                 n_probes: int | None = None, guarantee: str = "marginal", delta: float = 0.1,
                 torch_threads: int | None = DEFAULT_TORCH_THREADS, device: str | torch.device = "cpu",
                 stack: bool | None = None, test_epochs: int | None = None,
                 warm_start: bool = False) -> None:
        # Every argument checked here, before the search a fit starts with (which takes minutes).
        super().__init__(verdict=verdict, alpha=alpha, n_probes=n_probes, backend=backend, n_threads=n_threads,
                         progress=progress, guarantee=guarantee, delta=delta)
        self._check_probe_budget()
        if threshold is not None and not is_real(threshold):
            raise ValueError(f"threshold must be a finite number or None, got {threshold!r}")
        if not is_int(calibration_seeds) or calibration_seeds < (0 if threshold is not None else 1):
            raise ValueError(f"calibration_seeds must be an int of at least 1 unless a threshold is given, "
                             f"got {calibration_seeds!r}")
        check_int("calibration_envs", calibration_envs)
        hidden = check_hyperparameters(1, 1, ensemble_size, hidden_sizes, "silu", 0.5, -10.0, 0.0)
        check_fit_arguments(epochs, batch_size, lr, None)
        if test_epochs is not None and (not is_int(test_epochs) or test_epochs < 1):
            raise ValueError(f"test_epochs must be a positive int or None (epochs, the paper's), got {test_epochs!r}")
        for name, flag, none_ok in (("stack", stack, True), ("warm_start", warm_start, False)):
            if not (isinstance(flag, bool) or (none_ok and flag is None)):
                raise ValueError(f"{name} must be True or False{' or None' if none_ok else ''}, got {flag!r}")
        self.device = check_device(device)
        self.stack = stack
        self.test_epochs = None if test_epochs is None else int(test_epochs)
        self.warm_start = bool(warm_start)
        self.search = search_config(search) or CEMConfig()
        self.model_params = {"ensemble_size": int(ensemble_size), "hidden_sizes": hidden}
        self.train_params = {"epochs": int(epochs), "batch_size": int(batch_size), "lr": float(lr)}
        self.calibration_seeds = int(calibration_seeds)
        self.calibration_envs = int(calibration_envs)
        self.torch_threads = check_torch_threads(torch_threads)
        self.threshold = None if threshold is None else float(threshold)
        self.plans: np.ndarray | None = None  # (n, n_actions, action_dim): the experiments
        self.hold: int | None = None
        self.model: ProbabilisticEnsemble | None = None
        self.calibration_scores: list[float] = []
        self._backend_cls: type[ExperimentBackend] | None = None
        self._signature: tuple | None = None
        self._seed = 0

    def _is_fitted(self) -> bool:
        return self.model is not None

    # -- data ------------------------------------------------------------------------------------
    def _test_copy(self, env: gym.Env) -> Any:
        assert self._backend_cls is not None
        copy = self._backend_cls.copy_env(env)
        if self._backend_cls.signature(copy) != self._signature:
            raise ValueError(signature_mismatch(self._backend_cls.signature(copy), self._signature, "the env"))
        return copy

    def _rollout(self, copies: list[Any]) -> Trajectories:
        """Every experiment of :attr:`plans` in every copy."""
        assert self._backend_cls is not None and self.plans is not None and self.hold is not None
        with self._backend_cls(copies, self.n_threads) as backend:
            return backend.rollout(expand_plan(self.plans, self.hold))

    def _probe_transitions(self, copies: list[Any], envs: Sequence[gym.Env]) -> list[tuple[np.ndarray, ...]]:
        """Each probe copy's transitions; ``ValueError`` naming a probe that diverged (no training env did)."""
        trajectories = [self._rollout([c]) for c in copies]
        check_stable(np.concatenate([t.valid for t in trajectories], axis=1), envs, "probe env",
                     "the experiments, which no training env diverged under")
        return [self._to_transitions(t) for t in trajectories]

    def _to_transitions(self, traj: Trajectories) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Transition rows of (stable) rollouts of :attr:`plans`, in order."""
        assert self.plans is not None and self.hold is not None
        actions = expand_plan(self.plans, self.hold)
        # (plans, envs, T + 1, dim): the observation before the first action, then one per frame
        obs = np.concatenate([traj.initial[:, :, None], traj.obs], axis=2)
        return transitions_from_rollouts(obs, actions[:, None].astype(np.float32))

    def _new_model(self, data: tuple[np.ndarray, np.ndarray, np.ndarray]) -> ProbabilisticEnsemble:
        return ProbabilisticEnsemble(data[0].shape[1], data[1].shape[1], **self.model_params).to(self.device)

    def _fit_model(self, data: tuple[np.ndarray, np.ndarray, np.ndarray], seed: int) -> ProbabilisticEnsemble:
        """The training model: fresh weights, ``epochs`` epochs (the paper's)."""
        model = self._new_model(data)
        with torch_threads(self.torch_threads):
            model.fit(*data, seed=seed, **self.train_params)
        return model

    @property
    def stacks(self) -> bool:
        """Whether several test models train as one stack (``stack``, or by default whether
        the device is not the CPU)."""
        return self.device.type != "cpu" if self.stack is None else self.stack

    def _scores(self, data: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], seeds: Sequence[int],
                stack: bool = False) -> list[float]:
        """The KL score of a test model fitted on each of ``data`` with its seed (``stack``: all
        trained as one stack; the same models either way)."""
        assert self.model is not None
        train = {**self.train_params, "epochs": self.test_epochs or self.train_params["epochs"]}
        init = self.model if self.warm_start else None
        models = [self._new_model(d) for d in data]
        with torch_threads(self.torch_threads):
            if stack and len(models) > 1:
                fit_ensembles(models, data, seeds=list(seeds), inits=[init] * len(models), **train)
            else:
                for m, d, seed in zip(models, data, seeds, strict=True):
                    m.fit(*d, seed=seed, init=init, **train)
            return [kl_score(m, self.model, d[0], d[1]) for m, d in zip(models, data, strict=True)]

    def _score(self, data: tuple[np.ndarray, np.ndarray, np.ndarray], seed: int) -> float:
        return self._scores([data], [seed])[0]

    # -- public API ------------------------------------------------------------------------------
    def fit(self, train_envs: Sequence[gym.Env] | TaskDistribution, seed: int | None = None,
            probe_envs: Sequence[gym.Env] | None = None) -> "PNNDetector":
        """Run the first-round experiments, fit the training model, calibrate the verdict.

        The experiments are the plans the search evaluated under which every training env ran
        stably (a plan that made one diverge holds no comparable data).

        Args:
            train_envs: the training envs, or a :class:`~galilai_envs.TaskDistribution` (its grid of
                9 values per seen factor; with the calibrated verdict, ``n_probes`` probe envs are
                drawn from it off the grid).
            seed: the seed of the search, the models and the probes.
            probe_envs: in-distribution envs to calibrate on, as :meth:`calibrate` would under
                either verdict (probes of another robot, spaces or control timing are refused
                before any rollout).

        Raises:
            ValueError: as :meth:`~galilai_detect.GalilAIDetector.fit` (too
                few training envs, envs of different kinds, a training env that diverged under
                every experiment, named), or a probe env that diverged (named); the detector is
                left as it was.
        """
        return self._run_fit(train_envs, seed, probe_envs)

    def _fit(self, train_envs: list[gym.Env], probe_envs: Sequence[gym.Env] | None, source: str | None, seed: int,
             **options: Any) -> None:
        if probe_envs is not None and self.verdict == "calibrated":  # the paper's threshold takes any count
            check_probe_count(len(probe_envs), self.alpha)
        backend_cls, copies = self._training_copies(train_envs)
        # Probes of another robot, spaces or timing are refused under either verdict, before any rollout.
        signature = backend_cls.signature(copies[0])
        probe_copies = None if probe_envs is None else self._lazy_copies(backend_cls, probe_envs, signature)
        rollouts: list[Trajectories] = []  # the search's own rollouts: the training data, not rolled again
        # GalilAI's first search with the same seed: both detectors see the same experiments.
        experiment = learn_experiment(backend_cls, copies, train_envs, self.search, seed, n_threads=self.n_threads,
                                      progress=self.progress, on_rollout=rollouts.append)
        obs, valid, initial = (np.concatenate([getattr(t, f) for t in rollouts]) for f in ("obs", "valid", "initial"))
        # The fit made sure the learned plan kept every training env stable: one plan at least is kept.
        keep = valid.all(axis=1)
        self._seed = seed
        self._backend_cls = backend_cls
        self._signature = signature
        self.plans = experiment.evaluated_plans[keep]
        self.hold = experiment.hold
        data = self._to_transitions(Trajectories(obs[keep], valid[keep], initial[keep]))
        self.model = self._fit_model(data, derive_seed(seed, Stream.FIT))
        self._calibration = None
        if probe_envs is not None:
            assert source is not None
            self._calibrate(probe_envs, source, copies=probe_copies)
        elif self.verdict == "paper" and (self.threshold is None or self.calibration_scores):
            probes = np.unique(np.linspace(0, len(train_envs) - 1, self.calibration_envs).round().astype(int))
            self._paper_threshold([copies[i] for i in probes], [train_envs[i] for i in probes])

    @property
    def uses_calibration(self) -> bool:
        """Always: the paper's verdict too reads what :meth:`calibrate` sets (its threshold)."""
        return True

    def calibrate(self, envs: Sequence[gym.Env], seeds: int | None = None) -> "PNNDetector":
        """Calibrate the verdict on in-distribution probe ``envs``; return ``self``.

        Calibrated verdict: one test model per probe (at least ``min_probes(alpha)`` of them, 19
        for 0.05), its KL kept for the p-values. Paper verdict: :attr:`threshold` becomes the mean
        KL of ``calibration_envs`` of them over ``seeds`` (default ``calibration_seeds``) seeds.

        Raises:
            ValueError: too few probes for ``alpha``, or probes of another kind (before any rollout);
                a probe whose simulation diverged under the experiments (named; the calibration in
                force is kept).
        """
        return self._run_calibrate(envs, seeds=seeds)

    def _calibrate(self, envs: list[gym.Env], source: str, seeds: int | None = None, copies: list[Any] | None = None,
                   **options: Any) -> None:
        assert self._backend_cls is not None
        if self.verdict == "calibrated":
            check_probe_count(len(envs), self.alpha)
        assert self._signature is not None
        if copies is None:
            copies = self._lazy_copies(self._backend_cls, envs, self._signature)
        if self.verdict == "paper":
            spread = np.unique(np.linspace(0, len(copies) - 1, min(self.calibration_envs, len(copies))).round())
            self._paper_threshold([copies[int(i)] for i in spread], [envs[int(i)] for i in spread], seeds)
            return
        data = self._probe_transitions(copies, envs)
        seeds = [derive_seed(self._seed, Stream.CALIBRATE, 0, j) for j in range(len(data))]
        if self.stacks:
            scores = self._scores(data, seeds, stack=True)
        else:
            scores = [self._score(d, s) for d, s in zip(tqdm(data, desc="PNN calibrate", leave=False,
                                                             disable=not self.progress), seeds, strict=True)]
        self._calibration = Calibration("kl", self.alpha, tuple(scores), source)
        self.calibration_scores = scores

    def _paper_threshold(self, copies: list[Any], envs: Sequence[gym.Env], seeds: int | None = None) -> None:
        """The paper's threshold: the mean KL of ``copies`` (of ``envs``) over held-out seeds."""
        n = self.calibration_seeds if seeds is None else int(seeds)
        if n < 1 or not copies:
            raise ValueError("calibration needs at least one env and one seed")
        data = self._probe_transitions(copies, envs)
        # The calibration stream: never a detection's seed (see detect).
        pairs = [(d, derive_seed(self._seed, Stream.CALIBRATE, k, j)) for k in range(n) for j, d in enumerate(data)]
        scores = self._scores([d for d, _ in pairs], [s for _, s in pairs], stack=self.stacks)
        self.calibration_scores = scores
        self.threshold = float(np.mean(scores))

    def detect(self, test_env: gym.Env, seed: int | None = None) -> Detection:
        """Model the test env from the same experiments; flag it by the verdict.

        ``info`` holds ``p_value`` (calibrated verdict), ``threshold`` (paper verdict),
        ``n_transitions``, the probes' scores and ``unstable``. A test env that diverges under an
        experiment (none of which made a training env diverge) is flagged with score ``inf`` and
        ``unstable=True``, as :class:`~galilai_detect.GalilAIDetector` flags it.
        """
        return super().detect(test_env, seed)

    def detect_many(self, test_envs: Sequence[gym.Env], seeds: Sequence[int | None] | None = None) -> list[Detection]:
        """``[detect(env, seed) for env, seed in zip(test_envs, seeds)]``: the same detections, with
        the test models of the envs trained as one stack when :attr:`stacks` (on an accelerator,
        what keeps it busy). ``seeds``: one per env (default ``None`` for all).

        Raises:
            ValueError: ``seeds`` not one per env or not seeds, or an env of another kind (before
                any rollout); as :meth:`detect` otherwise.
        """
        envs = list(test_envs)
        given = [None] * len(envs) if seeds is None else list(seeds)
        if len(given) != len(envs):
            raise ValueError(f"need one seed (or None) per test env: {len(envs)} envs, {len(given)} seeds")
        checked = [check_detect_seed(s) for s in given]
        if envs:
            self._ready_to_detect()
        return self._detect_many(envs, checked)

    def _detect(self, test_env: gym.Env, seed: int | None) -> Detection:
        return self._detect_many([test_env], [seed])[0]

    def _detect_many(self, test_envs: list[gym.Env], seeds: list[int | None]) -> list[Detection]:
        copies = [self._test_copy(env) for env in test_envs]  # every env checked before any rollout
        trajectories = [self._rollout([c]) for c in copies]
        info: dict[str, Any] = {"verdict": self.verdict, "calibration_scores": list(self.calibration_scores),
                                **({"alpha": self.alpha} if self.verdict == "calibrated" else {"threshold": self.threshold})}
        calibration = self._calibration
        out: list[Detection | None] = [None] * len(test_envs)
        stable = []
        for i, traj in enumerate(trajectories):
            if traj.valid.all():
                stable.append(i)
            else:
                p = calibration.p_value(float("inf")) if calibration is not None else None
                out[i] = unstable_detection("kl", p, n_transitions=0, **info)
        data = [self._to_transitions(trajectories[i]) for i in stable]
        model_seeds = [derive_seed(self._seed if seeds[i] is None else seeds[i], Stream.DETECT) for i in stable]
        scores = self._scores(data, model_seeds, stack=self.stacks)
        for i, d, score in zip(stable, data, scores, strict=True):
            cell = {**info, "statistic": "kl", "n_transitions": int(len(d[0])), "unstable": False}
            if self.verdict == "calibrated":
                assert calibration is not None
                out[i] = Detection(calibration.is_ootd(score), score, {**cell, "p_value": calibration.p_value(score)})
            else:
                assert self.threshold is not None
                out[i] = Detection(bool(score > self.threshold), score, {**cell, "p_value": None})
        return [d for d in out if d is not None]

    @property
    def batches_detections(self) -> bool:
        """Whether :meth:`detect_many` is cheaper than one :meth:`detect` after another (the
        test models stacked, :attr:`stacks`): the benchmark harness then detects a unit's
        cells with it."""
        return self.stacks

    # -- state and persistence (no pickle: JSON and .npz, as for GalilAI) -------------------------
    def get_params(self) -> dict[str, Any]:
        """The constructor arguments, JSON-ready."""
        return {"search": asdict(self.search), **self.model_params, **self.train_params,
                "calibration_seeds": self.calibration_seeds, "calibration_envs": self.calibration_envs,
                "threshold": self.threshold, "backend": self.backend, "n_threads": self.n_threads,
                "progress": self.progress, "verdict": self.verdict, "alpha": self.alpha, "n_probes": self.n_probes,
                "guarantee": self.guarantee, "delta": self.delta, "torch_threads": self.torch_threads,
                "device": device_name(self.device), "stack": self.stack,
                "test_epochs": self.test_epochs, "warm_start": self.warm_start}

    def get_state(self) -> DetectorState:
        """The fitted detector as plain data: the ensemble's tensors as arrays, no env copies."""
        self._require_fitted()
        assert self.model is not None and self.plans is not None and self._backend_cls is not None
        model, model_meta = ensemble_state(self.model, _MODEL)
        meta = {"seed": self._seed, "hold": self.hold, "signature": list(self._signature or ()),
                "calibration": self._calibration.to_dict() if self._calibration is not None else None,
                "calibration_scores": self.calibration_scores, "calibration_size": len(self.calibration_scores),
                "model": model_meta, **self._grid_axes_meta()}
        return DetectorState("pnn", self.get_params(), meta, {"plans": self.plans, **model}, self._backend_cls.name)

    @classmethod
    def from_state(cls, state: DetectorState) -> "PNNDetector":
        """A fitted detector from :meth:`get_state`'s output.

        Raises:
            ValueError: a state :meth:`get_state` could not have given (unknown backend or
                parameters, plans whose count or width disagrees with the search or the model,
                model tensors of other shapes or not finite, a threshold that is NaN, infinite,
                missing for the paper's verdict or not the mean of its calibration scores).
        """
        det = cls._from_params(state)
        m = state.meta
        hold, seed = state_value(m, "hold", int), state_value(m, "seed", int)
        if seed < 0 or hold < 1:
            raise ValueError(f"seed must be non-negative and hold positive, got {seed} and {hold}")
        model_meta = state_value(m, "model", dict)
        hyper = state_value(model_meta, "hyperparameters", dict, "meta['model']")
        if hyper.get("ensemble_size") != det.model_params["ensemble_size"] or \
                list(hyper.get("hidden_sizes", ())) != det.model_params["hidden_sizes"]:
            raise ValueError(f"the model's hyperparameters {hyper} disagree with the detector's {det.model_params}")
        model = ensemble_from_state(model_meta, state.arrays, _MODEL).to(det.device)
        expected = model.state_dict()
        search = det.search
        plans = state_array(state.arrays, "plans", (search.n_plans * search.n_iterations, search.n_actions,
                                                    model.action_dim))
        unexpected = set(state.arrays) - {"plans"} - {_MODEL + k for k in expected}
        if unexpected:
            raise ValueError(f"unexpected arrays {sorted(unexpected)}")
        scores = [check_number(v, "calibration_scores") for v in state_value(m, "calibration_scores", list)]
        if len(scores) != state_value(m, "calibration_size", int):
            raise ValueError(f"calibration_scores holds {len(scores)} scores, {m['calibration_size']} were stored")
        if det.threshold is not None:
            check_number(det.threshold, "the threshold")
        if det.verdict == "paper":
            if det.threshold is None:
                raise ValueError("the paper verdict needs a threshold, and the state has none")
            if scores and not np.isclose(det.threshold, np.mean(scores), rtol=1e-12, atol=0.0):
                raise ValueError(f"the threshold {det.threshold} is not the mean of its calibration_scores "
                                 f"({np.mean(scores)})")
        calibration = None
        if m.get("calibration") is not None:
            try:
                calibration = Calibration.from_dict(m["calibration"])
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"invalid calibration ({type(exc).__name__}: {exc})") from exc
            if calibration.statistic != "kl" or calibration.alpha != det.alpha or \
                    list(calibration.probe_statistics) != scores:
                raise ValueError("the calibration disagrees with the detector (its statistic, alpha or "
                                 "calibration_scores)")
        signature = state_value(m, "signature", list)
        det.model, det.plans, det.hold, det._seed = model, plans, hold, seed
        det._backend_cls = BACKENDS[state.backend]
        det._signature = tuple(tuple(x) if isinstance(x, list) else x for x in signature)
        det.calibration_scores = scores
        det._calibration = calibration
        det.grid_axes = grid_axes_from_meta(m)
        return det

    def __repr__(self) -> str:
        verdict = f"threshold={self.threshold}" if self.verdict == "paper" else f"calibrated, alpha={self.alpha}"
        return f"PNNDetector(M={self.model_params['ensemble_size']}, {verdict}, fitted={self.is_fitted})"
