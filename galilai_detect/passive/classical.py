"""Three classical baselines: two on transition features ``[obs, action, next_obs - obs]``, one on
the residual of a linear dynamics model."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from galilai_detect.passive.base import PassiveDetector, restore_arrays, standardiser
from galilai_detect.passive.transitions import Transitions
from galilai_detect.persistence import state_value
from galilai_detect.torch_threads import DEFAULT_TORCH_THREADS, check_torch_threads, torch_threads

__all__ = ["GaussianDetector", "KNNDetector", "LinearGaussianDetector", "ledoit_wolf"]


def ledoit_wolf(x: np.ndarray) -> tuple[np.ndarray, float]:
    """The Ledoit-Wolf shrinkage covariance of centred rows ``x`` (N, p), and its shrinkage.

    ``(1 - s) S + s mu I`` with ``S`` the sample covariance, ``mu = trace(S) / p`` and ``s`` the
    closed-form estimate of the shrinkage that minimises the expected Frobenius error (Ledoit and
    Wolf 2004). It stays well conditioned where ``S`` is singular (fewer rows than features, or a
    feature that is a function of others).
    """
    n, p = x.shape
    s = x.T @ x / n
    mu = np.trace(s) / p
    delta = np.sum((s - mu * np.eye(p)) ** 2) / p
    # sum_k ||x_k x_k^T - S||_F^2 = sum_k ||x_k||^4 - n ||S||_F^2: no (N, p, p) array needed
    beta = max((np.sum(np.sum(x ** 2, axis=1) ** 2) / n - np.sum(s ** 2)) / (n * p), 0.0)
    shrinkage = 1.0 if delta == 0 else min(beta, delta) / delta
    return (1 - shrinkage) * s + shrinkage * mu * np.eye(p), float(shrinkage)


def _whitening(cov: np.ndarray, jitter: float) -> tuple[np.ndarray, np.ndarray]:
    """The Cholesky factor ``L`` of ``cov + jitter I`` and ``L^-1`` (one matrix-vector product per row online)."""
    chol = np.linalg.cholesky(cov + jitter * np.eye(len(cov)))
    return chol, np.linalg.solve(chol, np.eye(len(chol)))


def _mahalanobis(chol: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``||L^-1 z||`` per row ``z`` of ``rows``: the Mahalanobis distance without forming the inverse."""
    return np.sqrt(np.sum(np.linalg.solve(chol, rows.T) ** 2, axis=0))


class GaussianDetector(PassiveDetector):
    """Mahalanobis distance of a transition's standardised features to the training Gaussian.

    One Gaussian over ``[obs, action, next_obs - obs]`` (each column standardised with the training
    statistics). Its covariance couples the change of state with the state and action, so the
    distance also measures how far the change is from a linear model's prediction of it. The
    covariance is shrunk towards a multiple of the identity (``shrinkage="ledoit-wolf"``, the
    default, or a fixed number in [0, 1]) so that it can be inverted however collinear the
    features are. Deterministic: ``seed`` is accepted for the shared protocol and unused.

    Args:
        shrinkage: ``"ledoit-wolf"`` or a number in [0, 1].
        seed: Unused (the fit has no randomness).
    """

    def __init__(self, *, shrinkage: float | str = "ledoit-wolf", seed: int | None = 0) -> None:
        super().__init__(seed=seed)
        if shrinkage != "ledoit-wolf" and not (isinstance(shrinkage, (int, float)) and not isinstance(shrinkage, bool)
                                               and 0.0 <= shrinkage <= 1.0):
            raise ValueError(f"shrinkage must be 'ledoit-wolf' or a number in [0, 1], got {shrinkage!r}")
        self.shrinkage = shrinkage
        self.shrinkage_: float | None = None

    def _fit(self, transitions: Transitions) -> None:
        f = transitions.features()
        mean, std = standardiser(f)
        z = (f - mean) / std
        z = z - z.mean(axis=0)
        if self.shrinkage == "ledoit-wolf":
            cov, s = ledoit_wolf(z)
        else:
            p = z.shape[1]
            s = float(self.shrinkage)
            sample = z.T @ z / len(z)
            cov = (1 - s) * sample + s * np.trace(sample) / p * np.eye(p)
        # A fully degenerate case (every row equal) has a zero covariance: the jitter keeps L finite.
        chol, whiten = _whitening(cov, 1e-9)
        self.mean_, self.std_, self.cholesky_, self.whiten_, self.shrinkage_ = mean, std, chol, whiten, s

    def _score(self, transitions: Transitions) -> np.ndarray:
        return _mahalanobis(self.cholesky_, (transitions.features() - self.mean_) / self.std_)

    def _fitted_state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        return ({"mean": self.mean_, "std": self.std_, "cholesky": self.cholesky_, "whiten": self.whiten_},
                {"shrinkage_": self.shrinkage_})

    def _restore(self, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any], obs_dim: int,
                 action_dim: int) -> None:
        f = 2 * obs_dim + action_dim
        a = restore_arrays(arrays, {"mean": (f,), "std": (f,), "cholesky": (f, f), "whiten": (f, f)})
        _check_scale(a["std"], "std")
        shrinkage = state_value(meta, "shrinkage_", float)
        self.mean_, self.std_, self.cholesky_, self.whiten_ = a["mean"], a["std"], a["cholesky"], a["whiten"]
        self.shrinkage_ = float(shrinkage)

    def _score_step(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> float:
        z = (np.concatenate([obs, action, next_obs - obs]) - self.mean_) / self.std_
        return float(np.sqrt(np.sum((self.whiten_ @ z) ** 2)))

    def get_params(self) -> dict[str, Any]:
        return {**super().get_params(), "shrinkage": self.shrinkage}


class KNNDetector(PassiveDetector):
    """Mean Euclidean distance to the ``k`` nearest training transitions, in standardised features.

    Features are ``[obs, action, next_obs - obs]`` with each column standardised by the training
    statistics. Scoring is batched: squared distances of a chunk of query rows to every stored row
    in one matrix product (``|q|^2 + |x|^2 - 2 q.x``, in torch), then a top-k, so memory stays at
    ``chunk_size x n_stored``; one row (:meth:`score_step`) takes the same steps without a batch. At most
    ``max_train`` training rows are stored, a seeded random subset of larger training sets (the
    cost of a score is proportional to that number).

    Args:
        k: Neighbours averaged (>= 1).
        max_train: Most training rows kept (>= k).
        chunk_size: Query rows per distance matrix.
        seed: Seed of the subset drawn when there are more than ``max_train`` rows.
        torch_threads: Torch threads of batched scores (default 1; ``None``: torch's own
            setting). See :mod:`galilai_detect.torch_threads`.
    """

    def __init__(self, *, k: int = 5, max_train: int = 20_000, chunk_size: int = 1024,
                 seed: int | None = 0, torch_threads: int | None = DEFAULT_TORCH_THREADS) -> None:
        super().__init__(seed=seed)
        for name, value in (("k", k), ("max_train", max_train), ("chunk_size", chunk_size)):
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if max_train < k:
            raise ValueError(f"max_train ({max_train}) must be at least k ({k})")
        self.k, self.max_train, self.chunk_size = int(k), int(max_train), int(chunk_size)
        self.torch_threads = check_torch_threads(torch_threads)

    @property
    def min_transitions(self) -> int:  # type: ignore[override]
        return max(self.k, 2)

    def _fit(self, transitions: Transitions) -> None:
        f = transitions.features()
        if len(f) > self.max_train:
            rows = np.random.default_rng(self.seed).choice(len(f), self.max_train, replace=False)
            f = f[np.sort(rows)]
        import torch  # here, not at the top: the Gaussian detector alone needs no torch

        mean, std = standardiser(f)
        x = torch.from_numpy((f - mean) / std)
        self.mean_, self.std_, self.train_, self.train_sq_ = mean, std, x, x.square().sum(dim=1)

    def _fitted_state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        return {"mean": self.mean_, "std": self.std_, "train": self.train_.numpy()}, {}

    def _restore(self, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any], obs_dim: int,
                 action_dim: int) -> None:
        import torch

        f = 2 * obs_dim + action_dim
        a = restore_arrays(arrays, {"mean": (f,), "std": (f,), "train": (None, f)})
        _check_scale(a["std"], "std")
        n = len(a["train"])
        if not max(self.k, 2) <= n <= self.max_train:
            raise ValueError(f"train holds {n} rows; k={self.k} and max_train={self.max_train} allow "
                             f"{max(self.k, 2)} to {self.max_train}")
        x = torch.from_numpy(np.array(a["train"], dtype=np.float64))
        self.mean_, self.std_, self.train_, self.train_sq_ = a["mean"], a["std"], x, x.square().sum(dim=1)

    def _score(self, transitions: Transitions) -> np.ndarray:
        # torch rather than numpy: one matrix product and a top-k per chunk, on torch's own threads
        # (float64, so that the |q|^2 + |x|^2 - 2 q.x form keeps small distances exact enough)
        import torch

        q = torch.from_numpy((transitions.features() - self.mean_) / self.std_)
        out = np.empty(len(q))
        with torch_threads(self.torch_threads), torch.inference_mode():
            for start in range(0, len(q), self.chunk_size):
                c = q[start:start + self.chunk_size]
                d2 = torch.addmm(c.square().sum(dim=1, keepdim=True) + self.train_sq_, c, self.train_.T, alpha=-2.0)
                near = torch.topk(d2, self.k, dim=1, largest=False).values
                out[start:start + len(c)] = near.clamp_min(0.0).sqrt().mean(dim=1).numpy()
        return out

    def _score_step(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> float:
        # One matrix-vector product and a top-k, in torch on its own threads: numpy's BLAS may run a
        # product this size on several threads, which costs milliseconds on a busy machine.
        import torch

        q = torch.from_numpy((np.concatenate([obs, action, next_obs - obs]) - self.mean_) / self.std_)
        with torch.inference_mode():
            d2 = torch.addmv(self.train_sq_, self.train_, q, alpha=-2.0)  # + |q|^2 after the selection
            near = torch.topk(d2, self.k, largest=False).values + q.dot(q)
            return float(near.clamp_min(0.0).sqrt().mean())

    def get_params(self) -> dict[str, Any]:
        return {**super().get_params(), "k": self.k, "max_train": self.max_train, "chunk_size": self.chunk_size,
                "torch_threads": self.torch_threads}


class LinearGaussianDetector(PassiveDetector):
    """Mahalanobis distance of a transition's change of state from a linear dynamics model's prediction.

    The classical system-identification baseline: ``next_obs - obs ~ W [obs, action, 1]`` fitted
    by (ridge) least squares on standardised columns, and a Gaussian over its residuals (their
    sample covariance). Where :class:`GaussianDetector` scores how unusual the whole transition
    is, so that rare but in-distribution states (a robot landing from its initial height) score
    highest, this one scores only how far the change of state is from what the state and action
    predict: a heavier body or a stronger gravity moves that prediction wherever the robot is.
    Deterministic: ``seed`` is accepted for the shared protocol and unused.

    Args:
        ridge: Added to the diagonal of the (standardised) normal equations, >= 0; a small value
            keeps them solvable when some inputs are collinear, a large one biases the model.
        seed: Unused (the fit has no randomness).
    """

    def __init__(self, *, ridge: float = 1e-6, seed: int | None = 0) -> None:
        super().__init__(seed=seed)
        if not isinstance(ridge, (int, float)) or isinstance(ridge, bool) or not (0.0 <= ridge < float("inf")):
            raise ValueError(f"ridge must be a finite number >= 0, got {ridge!r}")
        self.ridge = float(ridge)

    @staticmethod
    def _design(u: np.ndarray, mean: np.ndarray, std: np.ndarray) -> np.ndarray:
        """Standardised ``[obs, action]`` rows (or one row) with a constant column for the intercept."""
        z = (u - mean) / std
        return np.concatenate([z, np.ones((*z.shape[:-1], 1))], axis=-1)

    def _fit(self, transitions: Transitions) -> None:
        u = np.concatenate([transitions.obs, transitions.actions], axis=1)
        d = transitions.next_obs - transitions.obs
        (input_mean, input_std), (delta_mean, delta_std) = standardiser(u), standardiser(d)
        x = self._design(u, input_mean, input_std)
        y = (d - delta_mean) / delta_std
        weights = np.linalg.solve(x.T @ x / len(x) + self.ridge * np.eye(x.shape[1]), x.T @ y / len(x))
        r = y - x @ weights
        cov = r.T @ r / len(r)
        # A residual that is exactly zero (a state variable the model predicts perfectly) leaves cov
        # singular: a jitter of 1e-9 of its scale keeps the Cholesky factor finite.
        chol, whiten = _whitening(cov, 1e-9 * max(float(np.trace(cov)) / len(cov), 1e-12))
        self.input_mean_, self.input_std_, self.delta_mean_, self.delta_std_ = input_mean, input_std, delta_mean, delta_std
        self.weights_, self.cholesky_, self.whiten_ = weights, chol, whiten

    def _residuals(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray) -> np.ndarray:
        x = self._design(np.concatenate([obs, actions], axis=-1), self.input_mean_, self.input_std_)
        return (next_obs - obs - self.delta_mean_) / self.delta_std_ - x @ self.weights_

    def _score(self, transitions: Transitions) -> np.ndarray:
        return _mahalanobis(self.cholesky_, self._residuals(transitions.obs, transitions.actions, transitions.next_obs))

    _ARRAYS = ("input_mean", "input_std", "delta_mean", "delta_std", "weights", "cholesky", "whiten")

    def _fitted_state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        return {k: getattr(self, k + "_") for k in self._ARRAYS}, {}

    def _restore(self, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any], obs_dim: int,
                 action_dim: int) -> None:
        u, d = obs_dim + action_dim, obs_dim
        a = restore_arrays(arrays, {"input_mean": (u,), "input_std": (u,), "delta_mean": (d,), "delta_std": (d,),
                                    "weights": (u + 1, d), "cholesky": (d, d), "whiten": (d, d)})
        _check_scale(a["input_std"], "input_std")
        _check_scale(a["delta_std"], "delta_std")
        for k in self._ARRAYS:
            setattr(self, k + "_", a[k])

    def _score_step(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> float:
        return float(np.sqrt(np.sum((self.whiten_ @ self._residuals(obs, action, next_obs)) ** 2)))

    def get_params(self) -> dict[str, Any]:
        return {**super().get_params(), "ridge": self.ridge}


def _check_scale(std: np.ndarray, name: str) -> None:
    """``ValueError`` unless every standard deviation is positive (the fit never stores another)."""
    if not (std > 0).all():
        raise ValueError(f"{name} must be positive, got {std.min()}")
