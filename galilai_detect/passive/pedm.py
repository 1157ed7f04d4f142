"""PEDM-style detection: a probabilistic ensemble dynamics model scores each observed transition."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from galilai_detect.passive.base import PassiveDetector
from galilai_detect.passive.transitions import Transitions
from galilai_detect.pnn.ensemble import ProbabilisticEnsemble
from galilai_detect.pnn.training import check_fit_arguments

__all__ = ["PEDMDetector"]

_LOG_2PI = math.log(2.0 * math.pi)


class PEDMDetector(PassiveDetector):
    """Negative log-likelihood of the observed change of state under an ensemble dynamics model.

    Fitting trains a :class:`~galilai_detect.pnn.ProbabilisticEnsemble` (M members, each a
    Gaussian over ``next_obs - obs`` given ``(obs, action)``) on the training transitions. The
    score of a transition is ``-log p(delta | obs, action)`` under the ensemble's *mixture*, the
    uniform mixture of its members' Gaussians (``-logsumexp_m log N_m(delta) + log M``), in the
    model's standardised delta units (a constant shift away from raw units, so ranks and
    thresholds are unaffected).

    Why the mixture NLL: it grows with the prediction error measured in the predicted standard
    deviations (a shift that changes the dynamics moves the observed change away from where
    every member expects it), and it weighs that error by how sure the model is: where the
    members agree and predict a small variance, a small error is already unlikely; where the
    training data were thin (members disagree) the mixture is wide and the same error is not
    alarming. A moment-matched single Gaussian would blur the members into one wide Gaussian;
    a plain squared error ignores the variance altogether.

    Scoring runs the members as one batched forward over ``chunk_size`` rows at a time, with
    the model's own weights and normalisation buffers, under ``torch.inference_mode``. One row
    (:meth:`score_step`, the online monitor's call) runs through a float32 numpy copy of the
    weights instead: for a single row torch's per-call overhead costs more than the arithmetic.

    Args:
        ensemble_size: Members M.
        hidden_sizes: Hidden widths of every member.
        epochs: Training passes over the data (:meth:`ProbabilisticEnsemble.fit`).
        batch_size: Minibatch size of the training.
        lr: Adam's learning rate of the training.
        chunk_size: Rows per forward when scoring.
        seed: Seed of the ensemble's weights, bootstrap resamples and minibatch orders.
    """

    def __init__(self, *, ensemble_size: int = 5, hidden_sizes: Sequence[int] = (200, 200), epochs: int = 40,
                 batch_size: int = 256, lr: float = 1e-3, chunk_size: int = 8192, seed: int | None = 0) -> None:
        super().__init__(seed=seed)
        # The ensemble's own checks, at construction, so that a bad argument fails before a fit.
        ProbabilisticEnsemble(1, 1, ensemble_size=ensemble_size, hidden_sizes=hidden_sizes)
        check_fit_arguments(epochs, batch_size, lr, seed)
        if not isinstance(chunk_size, int) or isinstance(chunk_size, bool) or chunk_size < 1:
            raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
        self.ensemble_size, self.hidden_sizes = int(ensemble_size), tuple(int(h) for h in hidden_sizes)
        self.epochs, self.batch_size, self.lr, self.chunk_size = epochs, batch_size, lr, chunk_size
        self.model: ProbabilisticEnsemble | None = None

    def _fit(self, transitions: Transitions) -> None:
        model = ProbabilisticEnsemble(transitions.obs_dim, transitions.action_dim, ensemble_size=self.ensemble_size,
                                      hidden_sizes=self.hidden_sizes)
        model.fit(transitions.obs.astype(np.float32), transitions.actions.astype(np.float32),
                  transitions.next_obs.astype(np.float32), epochs=self.epochs, batch_size=self.batch_size,
                  lr=self.lr, seed=self.seed)
        model.eval()
        self._rows = _NumpyEnsemble(model)
        self.model = model  # only once it trained: a failed fit keeps the previous model

    def _score(self, transitions: Transitions) -> np.ndarray:
        assert self.model is not None
        m = self.model
        x = torch.from_numpy(np.concatenate([transitions.obs, transitions.actions], axis=1).astype(np.float32))
        delta = torch.from_numpy((transitions.next_obs - transitions.obs).astype(np.float32))
        out = np.empty(len(x))
        log_m = math.log(m.ensemble_size)
        with torch.inference_mode():
            for start in range(0, len(x), self.chunk_size):
                xs = (x[start:start + self.chunk_size] - m.input_mean) / m.input_std
                y = (delta[start:start + self.chunk_size] - m.delta_mean) / m.delta_std
                mean, logvar = m(xs)  # (M, B, D), standardised delta units
                member_ll = -0.5 * ((y - mean).square() * torch.exp(-logvar) + logvar + _LOG_2PI).sum(-1)
                nll = log_m - torch.logsumexp(member_ll, dim=0)
                out[start:start + len(xs)] = nll.double().numpy()
        return out

    def _score_step(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> float:
        return self._rows.nll(np.concatenate([obs, action]), next_obs - obs)

    def get_params(self) -> dict[str, Any]:
        return {**super().get_params(), "ensemble_size": self.ensemble_size, "hidden_sizes": list(self.hidden_sizes),
                "epochs": self.epochs, "batch_size": self.batch_size, "lr": self.lr, "chunk_size": self.chunk_size}


class _NumpyEnsemble:
    """A float32 numpy copy of a fitted ensemble's forward pass and mixture NLL, for one row.

    Fewest numpy calls: each costs a microsecond or two, as much as a small layer's arithmetic.
    The input standardisation is folded into the first layer (``W' = W / std``, ``b' = b - (mean /
    std) W``), which changes only float32 rounding.
    """

    def __init__(self, model: ProbabilisticEnsemble) -> None:
        if model.activation != "silu":
            raise ValueError(f"the one-row path implements the silu activation only, got {model.activation!r}")

        def arr(t: torch.Tensor) -> np.ndarray:
            return t.detach().cpu().numpy().astype(np.float32).copy()

        weights, biases = [arr(w) for w in model.weights], [arr(b) for b in model.biases]  # (M, in, out), (M, 1, out)
        mean, std = arr(model.input_mean), arr(model.input_std)
        biases[0] = biases[0] - (mean / std)[None, None, :] @ weights[0]
        weights[0] = weights[0] / std[None, :, None]
        self.weights, self.biases = weights, biases
        self.min_logvar, self.max_logvar = arr(model.min_logvar)[:, 0], arr(model.max_logvar)[:, 0]
        self.delta_mean, self.delta_std = arr(model.delta_mean), arr(model.delta_std)
        self.state_dim, self.log_m = model.state_dim, math.log(model.ensemble_size)

    def nll(self, x: np.ndarray, delta: np.ndarray) -> float:
        h = x.astype(np.float32)[None, None, :]  # (1, 1, in), broadcast over the M members
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            h = np.matmul(h, w)
            h += b
            if i < last:  # silu: h / (1 + exp(-h))
                h /= np.exp(-h) + 1.0
        d = self.state_dim
        mean, raw = h[:, 0, :d], h[:, 0, d:]
        # the model's soft bounds on the log-variance (two softplus steps)
        logvar = self.min_logvar + np.logaddexp(0.0, (self.max_logvar - self.min_logvar)
                                                - np.logaddexp(0.0, self.max_logvar - raw))
        y = (delta.astype(np.float32) - self.delta_mean) / self.delta_std
        err = y - mean
        member_nll = 0.5 * (np.sum(err * err * np.exp(-logvar) + logvar, axis=1, dtype=np.float64)
                            + d * _LOG_2PI)
        return float(self.log_m - np.logaddexp.reduce(-member_nll))
