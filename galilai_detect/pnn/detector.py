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

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from galilai_detect.backends import ExperimentBackend, Trajectories
from galilai_detect.detection import Detection
from galilai_detect.planner import CEMConfig, expand_plan
from galilai_detect.pnn.data import transitions_from_rollouts
from galilai_detect.pnn.ensemble import ProbabilisticEnsemble
from galilai_detect.pnn.kl import kl_score
from galilai_envs.distribution import TaskDistribution

__all__ = ["PNNDetector"]

_FORMAT_VERSION = 1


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

    def __init__(self, search: CEMConfig | dict | None = None, ensemble_size: int = 10,
                 hidden_sizes: Sequence[int] = (200, 200), epochs: int = 40, batch_size: int = 256,
                 lr: float = 1e-3, calibration_seeds: int = 5, calibration_envs: int = 3,
                 threshold: float | None = None, backend: str | None = None, n_threads: int | None = None,
                 progress: bool = True) -> None:
        if calibration_seeds < 1 and threshold is None:
            raise ValueError("calibration_seeds must be at least 1 unless a threshold is given")
        if calibration_envs < 1:
            raise ValueError("calibration_envs must be at least 1")
        self.search = CEMConfig(**search) if isinstance(search, dict) else (search or CEMConfig())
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
        from galilai_detect.galilai import GalilAIDetector

        if isinstance(train_envs, TaskDistribution):
            train_envs = train_envs.grid_envs()
        train_envs = list(train_envs)
        seed = int(np.random.SeedSequence(seed).entropy % 2**32) if seed is None else int(seed)
        rollouts: list[Trajectories] = []  # the search's own rollouts: the training data, not rolled again
        first_round = GalilAIDetector(search=self.search, backend=self.backend, n_threads=self.n_threads,
                                      progress=self.progress)._fit(train_envs, seed, record=rollouts)
        fitted = first_round._require_fitted()
        search = fitted.experiment.search
        assert search.plans is not None
        self._seed = seed
        self._backend_cls = fitted.backend_cls
        self._signature = fitted.backend_cls.signature(fitted.copies[0])
        self.plans = search.plans.reshape(-1, *search.plans.shape[2:])
        self.hold = fitted.experiment.hold
        self.model = self._fit_model(self._to_transitions(rollouts, single_env=False), seed=seed * 1000 + 1)
        if self.threshold is None or self.calibration_scores:
            probes = np.unique(np.linspace(0, len(train_envs) - 1, self.calibration_envs).round().astype(int))
            self._calibrate_copies([fitted.copies[i] for i in probes])
        return self

    def calibrate(self, envs: Sequence[gym.Env], seeds: int | None = None) -> float:
        """Set the threshold to the mean score of in-distribution ``envs`` over held-out seeds."""
        self._require_fitted()
        assert self._backend_cls is not None
        return self._calibrate_copies([self._backend_cls.copy_env(e) for e in envs], seeds)

    def _calibrate_copies(self, copies: list[Any], seeds: int | None = None) -> float:
        n = self.calibration_seeds if seeds is None else int(seeds)
        if n < 1 or not copies:
            raise ValueError("calibration needs at least one env and one seed")
        data = [self._rollout_transitions([c]) for c in copies]
        # Seeds 100.. of this fit: never the evaluation's seed (see detect).
        scores = [self._score(d, seed=self._seed * 1000 + 100 + k) for k in range(n) for d in data]
        self.calibration_scores = scores
        self.threshold = float(np.mean(scores))
        return self.threshold

    def detect(self, test_env: gym.Env, seed: int | None = None) -> Detection:
        """Model the test env from the same experiments; flag it if its KL exceeds the threshold."""
        self._require_fitted()
        assert self.threshold is not None
        data = self._transitions(test_env)
        model_seed = self._seed * 1000 + 2 if seed is None else int(seed) * 1000 + 2
        score = self._score(data, seed=model_seed)
        return Detection(bool(score > self.threshold), score,
                         {"threshold": self.threshold, "n_transitions": int(len(data[0])),
                          "calibration_scores": list(self.calibration_scores)})

    def _require_fitted(self) -> None:
        if self.model is None:
            raise RuntimeError("call fit(train_envs) before detect, calibrate or save: the PNN detector is not fitted")

    # -- persistence: JSON, .npz and a weights_only torch file -----------------------------------
    def get_params(self) -> dict[str, Any]:
        from dataclasses import asdict
        return {"search": asdict(self.search), **self.model_params, **self.train_params,
                "calibration_seeds": self.calibration_seeds, "calibration_envs": self.calibration_envs,
                "threshold": self.threshold, "backend": self.backend, "n_threads": self.n_threads,
                "progress": self.progress}

    def save(self, path: str | Path) -> Path:
        """Write the fitted detector to directory ``path``: ``detector.json``, ``plans.npz``, ``model.pt``."""
        self._require_fitted()
        assert self.model is not None and self.plans is not None and self._backend_cls is not None
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        self.model.save(path / "model.pt")
        np.savez(path / "plans.npz", plans=self.plans)
        meta = {"format": "galilai-pnn-detector", "version": _FORMAT_VERSION, "params": self.get_params(),
                "seed": self._seed, "hold": self.hold, "backend": self._backend_cls.name,
                "signature": list(self._signature or ()), "calibration_scores": self.calibration_scores}
        (path / "detector.json").write_text(json.dumps(meta, indent=2))
        return path

    @classmethod
    def load(cls, path: str | Path) -> "PNNDetector":
        """Read a detector written by :meth:`save` (no pickle: JSON, ``.npz``, ``weights_only`` torch)."""
        from galilai_detect.backends import BACKENDS

        path = Path(path)
        meta = json.loads((path / "detector.json").read_text())
        if meta.get("format") != "galilai-pnn-detector" or meta.get("version") != _FORMAT_VERSION:
            raise ValueError(f"{path} is not a saved PNN detector of format version {_FORMAT_VERSION}")
        params = dict(meta["params"])
        params["search"] = CEMConfig(**params["search"])
        det = cls(**params)
        det.model = ProbabilisticEnsemble.load(path / "model.pt")
        with np.load(path / "plans.npz", allow_pickle=False) as z:
            det.plans = z["plans"]
        det.hold, det._seed = int(meta["hold"]), int(meta["seed"])
        det._backend_cls = BACKENDS[meta["backend"]]
        det._signature = tuple(tuple(x) if isinstance(x, list) else x for x in meta["signature"])
        det.calibration_scores = list(meta["calibration_scores"])
        return det

    def __repr__(self) -> str:
        return f"PNNDetector(M={self.model_params['ensemble_size']}, threshold={self.threshold}, fitted={self.is_fitted})"
