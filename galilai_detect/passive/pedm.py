"""PEDM-style detection: a probabilistic ensemble dynamics model scores each observed transition."""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from galilai_detect.passive.base import PassiveDetector
from galilai_detect.passive.transitions import Transitions
from galilai_detect.persistence import state_value
from galilai_detect.pnn.ensemble import ProbabilisticEnsemble, ensemble_from_state, ensemble_state, moment_match
from galilai_detect.pnn.training import check_fit_arguments
from galilai_detect.torch_device import check_device, device_name
from galilai_detect.torch_threads import DEFAULT_TORCH_THREADS, check_torch_threads, torch_threads

__all__ = ["PEDMDetector", "SCORES"]

_LOG_2PI = math.log(2.0 * math.pi)
_MODEL = "model."  # prefix of the ensemble's tensors among a saved state's arrays

#: The per-transition scores :class:`PEDMDetector` offers.
SCORES = ("nll", "error")


class PEDMDetector(PassiveDetector):
    """How unlikely the observed change of state is under an ensemble dynamics model.

    Fitting trains a :class:`~galilai_detect.pnn.ProbabilisticEnsemble` (M members, each a
    Gaussian over ``next_obs - obs`` given ``(obs, action)``) on the training transitions. The
    score of a transition, in the model's standardised delta units, is one of:

    * ``score="nll"`` (default, PEDM's own): ``-log p(delta | obs, action)`` under the uniform
      *mixture* of the members' Gaussians (``-logsumexp_m log N_m(delta) + log M``). It grows with
      the prediction error measured in the predicted standard deviations and weighs that error by
      how sure the model is: where members agree on a small variance a small error is already
      unlikely; where the data were thin the mixture is wide. It also carries the
      ``sum log var`` term, so a state where the model is merely confident scores differently
      from one where it is not, error or none.
    * ``score="error"``: the squared prediction error normalised per dimension,
      ``sum_d (delta_d - mu*_d)^2 / var*_d`` with ``mu*``, ``var*`` the moment-matched mean and
      variance of the members (:func:`~galilai_detect.pnn.moment_match`: the aleatoric variance
      plus the members' disagreement). In distribution it is about a chi-square with
      ``obs_dim`` degrees of freedom wherever the robot is, so only the error moves it; on
      Hopper it separates small mass shifts markedly better than the NLL (the passive
      detectors' docs page has the figures).

    Scoring runs the members as one batched forward over ``chunk_size`` rows at a time, with
    the model's own weights and normalisation buffers, under ``torch.inference_mode``. One row
    (:meth:`score_step`, the online monitor's call) runs through a float32 numpy copy of the
    weights instead: for a single row torch's per-call overhead costs more than the arithmetic.
    Rows whose float32 score overflows (finite inputs far beyond the training data, such as 1e20)
    are scored again in float64; a row beyond even float64's range scores ``inf``, never NaN.

    Args:
        ensemble_size: Members M.
        hidden_sizes: Hidden widths of every member.
        epochs: Training passes over the data (:meth:`ProbabilisticEnsemble.fit`).
        batch_size: Minibatch size of the training.
        lr: Adam's learning rate of the training.
        chunk_size: Rows per forward when scoring.
        score: ``"nll"`` or ``"error"`` (above).
        seed: Seed of the ensemble's weights, bootstrap resamples and minibatch orders.
        torch_threads: Torch threads of the fit and of batched scores (default 1, fastest for
            networks this small; ``None``: torch's own setting). See
            :mod:`galilai_detect.torch_threads`.
        device: The torch device the ensemble trains and scores on (``"cpu"``, ``"cuda:0"``, a
            :class:`torch.device`); the same seed gives the CPU's model there, to float32
            roundoff. :meth:`score_step` (one row) always runs on a numpy copy on the CPU, and
            rows scored again in float64 on a CPU copy. See :mod:`galilai_detect.torch_device`.
    """

    def __init__(self, *, ensemble_size: int = 5, hidden_sizes: Sequence[int] = (200, 200), epochs: int = 40,
                 batch_size: int = 256, lr: float = 1e-3, chunk_size: int = 8192, score: str = "nll",
                 seed: int | None = 0, torch_threads: int | None = DEFAULT_TORCH_THREADS,
                 device: str | torch.device = "cpu") -> None:
        super().__init__(seed=seed)
        if score not in SCORES:
            raise ValueError(f"score must be one of {SCORES}, got {score!r}")
        # The ensemble's own checks, at construction, so that a bad argument fails before a fit.
        ProbabilisticEnsemble(1, 1, ensemble_size=ensemble_size, hidden_sizes=hidden_sizes)
        check_fit_arguments(epochs, batch_size, lr, seed)
        if not isinstance(chunk_size, int) or isinstance(chunk_size, bool) or chunk_size < 1:
            raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
        self.ensemble_size, self.hidden_sizes = int(ensemble_size), tuple(int(h) for h in hidden_sizes)
        self.epochs, self.batch_size, self.lr, self.chunk_size = epochs, batch_size, lr, chunk_size
        self.score_kind = score
        self.torch_threads = check_torch_threads(torch_threads)
        self.device = check_device(device)
        self.model: ProbabilisticEnsemble | None = None

    def _fit(self, transitions: Transitions) -> None:
        model = ProbabilisticEnsemble(transitions.obs_dim, transitions.action_dim, ensemble_size=self.ensemble_size,
                                      hidden_sizes=self.hidden_sizes).to(self.device)
        with torch_threads(self.torch_threads):
            model.fit(transitions.obs.astype(np.float32), transitions.actions.astype(np.float32),
                      transitions.next_obs.astype(np.float32), epochs=self.epochs, batch_size=self.batch_size,
                      lr=self.lr, seed=self.seed)
        model.eval()
        self._rows = _NumpyEnsemble(model)
        self.model = model  # only once it trained: a failed fit keeps the previous model

    def _score(self, transitions: Transitions) -> np.ndarray:
        with torch_threads(self.torch_threads):
            return self._score_batch(transitions)

    def _score_batch(self, transitions: Transitions) -> np.ndarray:
        assert self.model is not None
        x = np.concatenate([transitions.obs, transitions.actions], axis=1)
        with np.errstate(over="ignore"):  # beyond float32: inf, and such rows are scored again below
            delta = transitions.next_obs - transitions.obs
            out = self._forward(self.model, torch.from_numpy(x.astype(np.float32)),
                                torch.from_numpy(delta.astype(np.float32)))
        far = ~np.isfinite(out)
        if far.any():  # inputs so far out that float32 overflowed: the same model in float64
            out[far] = self._forward(self._float64_model(), torch.from_numpy(x[far]), torch.from_numpy(delta[far]))
            # Finite inputs beyond even float64's range: infinitely unlikely, never NaN.
            out[np.isnan(out)] = np.inf
        return out

    def _float64_model(self) -> ProbabilisticEnsemble:
        assert self.model is not None
        if getattr(self, "_model64", (None, None))[0] is not self.model:
            # on the CPU: not every device has float64 (Apple's MPS has not)
            self._model64 = (self.model, copy.deepcopy(self.model).cpu().double())
        return self._model64[1]

    def _forward(self, m: ProbabilisticEnsemble, x: torch.Tensor, delta: torch.Tensor) -> np.ndarray:
        """The scores of rows ``x = [obs, action]``, ``delta = next_obs - obs`` under ``m``, in ``x``'s dtype."""
        out = np.empty(len(x))
        log_m = math.log(m.ensemble_size)
        x, delta = x.to(m.input_mean.device), delta.to(m.input_mean.device)
        with torch.inference_mode():
            for start in range(0, len(x), self.chunk_size):
                xs = (x[start:start + self.chunk_size] - m.input_mean) / m.input_std
                y = (delta[start:start + self.chunk_size] - m.delta_mean) / m.delta_std
                mean, logvar = m(xs)  # (M, B, D), standardised delta units
                if self.score_kind == "error":
                    mu, var = moment_match(mean, torch.exp(logvar))
                    s = ((y - mu).square() / var).sum(-1)
                else:
                    member_ll = -0.5 * ((y - mean).square() * torch.exp(-logvar) + logvar + _LOG_2PI).sum(-1)
                    s = log_m - torch.logsumexp(member_ll, dim=0)
                out[start:start + len(xs)] = s.cpu().double().numpy()
        return out

    def _score_step(self, obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray) -> float:
        score = self._rows.score(np.concatenate([obs, action]), next_obs - obs, self.score_kind)
        if math.isfinite(score):
            return score
        # float32 overflowed: the batch path, which scores such a row in float64
        return float(self._score(Transitions(obs[None], action[None], next_obs[None]))[0])

    def _fitted_state(self) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        assert self.model is not None
        arrays, meta = ensemble_state(self.model, _MODEL)
        return arrays, {"model": meta}

    def _restore(self, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any], obs_dim: int,
                 action_dim: int) -> None:
        model_meta = state_value(meta, "model", dict)
        hyper = state_value(model_meta, "hyperparameters", dict, "meta['model']")
        mine = {"state_dim": obs_dim, "action_dim": action_dim, "ensemble_size": self.ensemble_size,
                "hidden_sizes": list(self.hidden_sizes)}
        theirs = {k: list(v) if k == "hidden_sizes" else v for k, v in hyper.items() if k in mine}
        if theirs != mine:
            raise ValueError(f"the model's hyperparameters {hyper} disagree with the detector's {mine}")
        unexpected = sorted(k for k in arrays if not k.startswith(_MODEL))
        if unexpected:
            raise ValueError(f"unexpected arrays {unexpected}")
        model = ensemble_from_state(model_meta, arrays, _MODEL).to(self.device)
        model.eval()
        self._rows = _NumpyEnsemble(model)
        self.model = model

    def get_params(self) -> dict[str, Any]:
        return {**super().get_params(), "ensemble_size": self.ensemble_size, "hidden_sizes": list(self.hidden_sizes),
                "epochs": self.epochs, "batch_size": self.batch_size, "lr": self.lr, "chunk_size": self.chunk_size,
                "score": self.score_kind, "torch_threads": self.torch_threads, "device": device_name(self.device)}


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

    def score(self, x: np.ndarray, delta: np.ndarray, kind: str) -> float:
        """The ``kind`` score (:data:`SCORES`) of one row: ``x = [obs, action]``, ``delta = next_obs - obs``."""
        h = x.astype(np.float32)[None, None, :]  # (1, 1, in), broadcast over the M members
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = np.matmul(h, w)
            h += b
            if i < last:  # silu: h / (1 + exp(-h)); exp overflows to inf for h < -88, and h / inf = -0 is right
                with np.errstate(over="ignore"):
                    h /= np.exp(-h) + 1.0
        d = self.state_dim
        mean, raw = h[:, 0, :d], h[:, 0, d:]
        # the model's soft bounds on the log-variance (two softplus steps)
        logvar = self.min_logvar + np.logaddexp(0.0, (self.max_logvar - self.min_logvar)
                                                - np.logaddexp(0.0, self.max_logvar - raw))
        y = (delta.astype(np.float32) - self.delta_mean) / self.delta_std
        if kind == "error":  # moment matching as pnn.moment_match computes it
            mu = mean.mean(axis=0)
            var = np.exp(logvar).mean(axis=0) + ((mean - mu) ** 2).mean(axis=0)
            return float(np.sum((y - mu) ** 2 / var, dtype=np.float64))
        err = y - mean
        member_nll = 0.5 * (np.sum(err * err * np.exp(-logvar) + logvar, axis=1, dtype=np.float64)
                            + d * _LOG_2PI)
        return float(self.log_m - np.logaddexp.reduce(-member_nll))
