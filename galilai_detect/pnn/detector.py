"""``PNNDetector``: the paper's probabilistic-ensemble baseline.

Data: the transitions of the first-round experiments in the training envs (every plan GalilAI's
first CEM search evaluates); for a test env, the same action sequences rolled out there. One
ensemble is fitted on the training transitions, one on the test env's; the score is
``KL(f_test || f_train)`` averaged over the test transitions' inputs, and the env is flagged when
the score exceeds a threshold: the mean score of in-distribution envs over calibration seeds that
the evaluation never uses (the paper: 5).

Calibration without user input uses the training envs themselves as the in-distribution probes
(``calibration_envs`` of them, spread over the list). Their transitions are part of the training
model's data, which biases that threshold low (more false positives); pass held-out
in-distribution envs to :meth:`PNNDetector.calibrate` for an unbiased one.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from galilai_detect.backends import BACKENDS, ExperimentBackend, Trajectories
from galilai_detect.detection import Detection
from galilai_detect.galilai.detector import GalilAIDetector
from galilai_detect.galilai.planner import CEMConfig, expand_plan
from galilai_detect.persistence import DetectorState, load_detector, save_detector
from galilai_detect.pnn.data import transitions_from_rollouts
from galilai_detect.pnn.ensemble import ProbabilisticEnsemble
from galilai_detect.pnn.kl import kl_score
from galilai_detect.seeding import Stream, derive_seed, resolve_seed
from galilai_envs.distribution import TaskDistribution

__all__ = ["PNNDetector"]

_MODEL = "model."  # prefix of the ensemble's tensors among the state's arrays


class PNNDetector:
    """Out-of-task-distribution detection by comparing learnt dynamics models (the PNN baseline).

    Args:
        search: CEM parameters of the first-round search that generates the experiments (the
            same as GalilAI's by default, so both detectors see the same actions).
        ensemble_size: members of each ensemble (the paper: M = 10).
        hidden_sizes: hidden-layer widths of every member (not given in the paper).
        epochs: training epochs of each ensemble (the paper: 40).
        batch_size: minibatch size (not given in the paper).
        lr: Adam's learning rate (the paper: 1e-3).
        calibration_seeds: held-out seeds averaged for the threshold (the paper: 5).
        calibration_envs: how many training envs probe the threshold when no envs are given.
        threshold: a fixed threshold instead of calibration.
        backend: as for :class:`~galilai_detect.GalilAIDetector`.
        n_threads: as for :class:`~galilai_detect.GalilAIDetector`.
        progress: as for :class:`~galilai_detect.GalilAIDetector`.
    """

    def __init__(self, search: CEMConfig | Mapping[str, Any] | None = None, ensemble_size: int = 10,
                 hidden_sizes: Sequence[int] = (200, 200), epochs: int = 40, batch_size: int = 256,
                 lr: float = 1e-3, calibration_seeds: int = 5, calibration_envs: int = 3,
                 threshold: float | None = None, backend: str | None = None, n_threads: int | None = None,
                 progress: bool = True) -> None:
        if calibration_seeds < 1 and threshold is None:
            raise ValueError("calibration_seeds must be at least 1 unless a threshold is given")
        if calibration_envs < 1:
            raise ValueError("calibration_envs must be at least 1")
        self.search = CEMConfig(**search) if isinstance(search, Mapping) else (search or CEMConfig())
        self.model_params = {"ensemble_size": int(ensemble_size), "hidden_sizes": [int(h) for h in hidden_sizes]}
        self.train_params = {"epochs": int(epochs), "batch_size": int(batch_size), "lr": float(lr)}
        self.calibration_seeds = int(calibration_seeds)
        self.calibration_envs = int(calibration_envs)
        self.threshold = threshold
        self.backend = backend
        self.n_threads = n_threads
        self.progress = progress
        self.plans: np.ndarray | None = None  # (n, n_actions, action_dim): the experiments
        self.hold: int | None = None
        self.model: ProbabilisticEnsemble | None = None
        self.calibration_scores: list[float] = []
        self._backend_cls: type[ExperimentBackend] | None = None
        self._signature: tuple | None = None
        self._seed = 0

    @property
    def is_fitted(self) -> bool:
        return self.model is not None

    # -- data ------------------------------------------------------------------------------------
    def _transitions(self, env: gym.Env | Any, copy: Any = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        assert self._backend_cls is not None and self.plans is not None and self.hold is not None
        copy = self._backend_cls.copy_env(env) if copy is None else copy
        if self._backend_cls.signature(copy) != self._signature:
            raise ValueError(f"the env's spaces differ from the training envs': {self._backend_cls.signature(copy)} "
                             f"vs {self._signature}")
        return self._rollout_transitions([copy])

    def _rollout_transitions(self, copies: list[Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        assert self._backend_cls is not None and self.plans is not None and self.hold is not None
        with self._backend_cls(copies, self.n_threads) as backend:
            traj = backend.rollout(expand_plan(self.plans, self.hold))
        return self._to_transitions([traj], single_env=len(copies) == 1)

    def _to_transitions(self, trajectories: list[Trajectories], single_env: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Transition rows of rollouts of :attr:`plans` (in order), dropping plans that blew up."""
        assert self.plans is not None and self.hold is not None
        actions = expand_plan(self.plans, self.hold)
        valid = np.concatenate([t.valid for t in trajectories])
        if not valid.any():
            raise ValueError("every experiment went numerically unstable (NaN/inf observations): no data to model")
        # (plans, envs, T + 1, dim): the observation before the first action, then one per frame
        obs = np.concatenate([np.concatenate([t.initial[:, :, None], t.obs], axis=2) for t in trajectories])
        keep = valid.all(axis=1)  # drop plans whose rollouts blew up anywhere
        if not keep.all() and single_env:
            raise ValueError(f"the env produced NaN/inf observations in {int((~keep).sum())} of {len(keep)} "
                             "experiments: its dynamics cannot be modelled")
        return transitions_from_rollouts(obs[keep], actions[keep][:, None].astype(np.float32))

    def _fit_model(self, data: tuple[np.ndarray, np.ndarray, np.ndarray], seed: int) -> ProbabilisticEnsemble:
        s, a, s_next = data
        model = ProbabilisticEnsemble(s.shape[1], a.shape[1], **self.model_params)
        model.fit(s, a, s_next, seed=seed, **self.train_params)
        return model

    def _score(self, data: tuple[np.ndarray, np.ndarray, np.ndarray], seed: int) -> float:
        assert self.model is not None
        test_model = self._fit_model(data, seed)
        return kl_score(test_model, self.model, data[0], data[1])

    # -- public API ------------------------------------------------------------------------------
    def fit(self, train_envs: Sequence[gym.Env] | TaskDistribution, seed: int | None = None) -> "PNNDetector":
        """Run the first-round experiments, fit the training model, calibrate the threshold."""
        if isinstance(train_envs, TaskDistribution):
            train_envs = train_envs.grid_envs()
        train_envs = list(train_envs)
        seed = resolve_seed(seed)
        rollouts: list[Trajectories] = []  # the search's own rollouts: the training data, not rolled again
        # GalilAI's first search with the same seed: both detectors see the same experiments.
        fitted = GalilAIDetector(search=self.search, backend=self.backend, n_threads=self.n_threads,
                                 progress=self.progress).fit(train_envs, seed, on_rollout=rollouts.append).fitted
        search = fitted.experiment.search
        assert search.plans is not None
        self._seed = seed
        self._backend_cls = fitted.backend
        self._signature = fitted.signature()
        self.plans = search.plans.reshape(-1, *search.plans.shape[2:])
        self.hold = fitted.experiment.hold
        self.model = self._fit_model(self._to_transitions(rollouts, single_env=False), derive_seed(seed, Stream.FIT))
        if self.threshold is None or self.calibration_scores:
            probes = np.unique(np.linspace(0, len(train_envs) - 1, self.calibration_envs).round().astype(int))
            self._calibrate_copies([fitted.copies[i] for i in probes])
        return self

    def calibrate(self, envs: Sequence[gym.Env], seeds: int | None = None) -> "PNNDetector":
        """Set :attr:`threshold` to the mean score of in-distribution ``envs`` over held-out seeds."""
        self._require_fitted()
        assert self._backend_cls is not None
        self._calibrate_copies([self._backend_cls.copy_env(e) for e in envs], seeds)
        return self

    def _calibrate_copies(self, copies: list[Any], seeds: int | None = None) -> None:
        n = self.calibration_seeds if seeds is None else int(seeds)
        if n < 1 or not copies:
            raise ValueError("calibration needs at least one env and one seed")
        data = [self._rollout_transitions([c]) for c in copies]
        # The calibration stream: never a detection's seed (see detect).
        scores = [self._score(d, derive_seed(self._seed, Stream.CALIBRATE, k, j))
                  for k in range(n) for j, d in enumerate(data)]
        self.calibration_scores = scores
        self.threshold = float(np.mean(scores))

    def detect(self, test_env: gym.Env, seed: int | None = None) -> Detection:
        """Model the test env from the same experiments; flag it if its KL exceeds the threshold."""
        self._require_fitted()
        assert self.threshold is not None
        data = self._transitions(test_env)
        score = self._score(data, derive_seed(self._seed if seed is None else seed, Stream.DETECT))
        return Detection(bool(score > self.threshold), score,
                         {"threshold": self.threshold, "n_transitions": int(len(data[0])),
                          "calibration_scores": list(self.calibration_scores)})

    def _require_fitted(self) -> None:
        if self.model is None:
            raise RuntimeError("call fit(train_envs) before detect, calibrate or save: the PNN detector is not fitted")

    # -- state and persistence (no pickle: JSON and .npz, as for GalilAI) -------------------------
    def get_params(self) -> dict[str, Any]:
        """The constructor arguments, JSON-ready."""
        return {"search": asdict(self.search), **self.model_params, **self.train_params,
                "calibration_seeds": self.calibration_seeds, "calibration_envs": self.calibration_envs,
                "threshold": self.threshold, "backend": self.backend, "n_threads": self.n_threads,
                "progress": self.progress}

    def get_state(self) -> DetectorState:
        """The fitted detector as plain data: the ensemble's tensors as arrays, no env copies."""
        self._require_fitted()
        assert self.model is not None and self.plans is not None and self._backend_cls is not None
        model = {_MODEL + k: v.detach().cpu().numpy() for k, v in self.model.state_dict().items()}
        meta = {"seed": self._seed, "hold": self.hold, "signature": list(self._signature or ()),
                "calibration_scores": self.calibration_scores,
                "model": {"hyperparameters": self.model.hyperparameters(), "fit_info": self.model.fit_info}}
        return DetectorState("pnn", self.get_params(), meta, {"plans": self.plans, **model}, self._backend_cls.name)

    @classmethod
    def from_state(cls, state: DetectorState) -> "PNNDetector":
        """A fitted detector from :meth:`get_state`'s output."""
        m = state.meta
        det = cls(**state.params)
        det.model = ProbabilisticEnsemble(**m["model"]["hyperparameters"])
        det.model.load_state_dict({k[len(_MODEL):]: torch.from_numpy(np.array(v)) for k, v in state.arrays.items()
                                   if k.startswith(_MODEL)})
        det.model.fit_info = dict(m["model"]["fit_info"])
        det.plans = state.arrays["plans"]
        det.hold, det._seed = int(m["hold"]), int(m["seed"])
        det._backend_cls = BACKENDS[state.backend]
        det._signature = tuple(tuple(x) if isinstance(x, list) else x for x in m["signature"])
        det.calibration_scores = list(m["calibration_scores"])
        return det

    def save(self, path: str | Path) -> Path:
        """Write the fitted detector to directory ``path`` (see :mod:`galilai_detect.persistence`)."""
        return save_detector(self, path)

    @classmethod
    def load(cls, path: str | Path) -> "PNNDetector":
        """Read a detector written by :meth:`save` (no pickle: JSON and ``.npz``)."""
        detector = load_detector(path)
        if not isinstance(detector, cls):
            raise ValueError(f"{path} holds a {type(detector).__name__}, not a {cls.__name__}")
        return detector

    def __repr__(self) -> str:
        return f"PNNDetector(M={self.model_params['ensemble_size']}, threshold={self.threshold}, fitted={self.is_fitted})"
