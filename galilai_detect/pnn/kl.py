"""KL divergence between diagonal Gaussians, and the PNN baseline's score.

The paper's equation (KL_div) is the closed-form KL divergence between two Gaussians,
``KL(f_test || f_train)`` with the test environment's model first:

    KL(p || q) = 1/2 [ log(|S_q| / |S_p|) - k + (mu_p - mu_q)^T S_q^-1 (mu_p - mu_q) + tr(S_q^-1 S_p) ]

(the printed equation writes ``mu(f^p') - mu(f^p')`` in the first factor of the quadratic term, a
typo for ``mu(f^p') - mu(f^p)``). With diagonal covariances it is a sum over dimensions.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

if TYPE_CHECKING:
    from .ensemble import ProbabilisticEnsemble

__all__ = ["ensemble_kl", "gaussian_kl", "kl_score"]


def gaussian_kl(mu_p: Tensor, var_p: Tensor, mu_q: Tensor, var_q: Tensor) -> Tensor:
    """``KL(p || q)`` of diagonal Gaussians p = N(mu_p, diag(var_p)), q = N(mu_q, diag(var_q)).

    The last dimension indexes the Gaussian's dimensions and is summed over; leading dimensions
    (one row per input) broadcast. Computed in the inputs' (promoted) dtype.

    Raises:
        ValueError: if the shapes do not broadcast, or a variance is not positive and finite.
    """
    tensors = [torch.as_tensor(t) for t in (mu_p, var_p, mu_q, var_q)]
    try:
        shape = torch.broadcast_shapes(*(t.shape for t in tensors))
    except RuntimeError as exc:
        raise ValueError(f"means and variances must broadcast: {exc}") from None
    if len(shape) == 0:
        raise ValueError("gaussian_kl needs at least one dimension (the Gaussian's)")
    mu_p, var_p, mu_q, var_q = tensors
    for name, var in (("var_p", var_p), ("var_q", var_q)):
        if not (torch.isfinite(var).all() and (var > 0).all()):
            raise ValueError(f"{name} must be positive and finite")
    for name, mu in (("mu_p", mu_p), ("mu_q", mu_q)):
        if not torch.isfinite(mu).all():
            raise ValueError(f"{name} contains NaN or infinite values")
    ratio = var_p / var_q
    terms = ratio - 1.0 - torch.log(ratio) + (mu_p - mu_q).square() / var_q
    return 0.5 * terms.sum(dim=-1)


def ensemble_kl(test_model: "ProbabilisticEnsemble", train_model: "ProbabilisticEnsemble",
                states: Any, actions: Any) -> Tensor:
    """Per input row, ``KL(f_test(s, a) || f_train(s, a))`` of the two moment-matched ensembles.

    Both models predict the next-state change at the same inputs (the KL of the next states is
    the same: both are shifted by ``s``); the divergence is computed in float64. Shape (N,).
    """
    test_dims = (test_model.state_dim, test_model.action_dim)
    train_dims = (train_model.state_dim, train_model.action_dim)
    if test_dims != train_dims:
        raise ValueError(f"the models disagree on (state_dim, action_dim): test {test_dims}, "
                         f"train {train_dims}")
    mu_p, var_p = test_model.predict(states, actions, delta=True)
    mu_q, var_q = train_model.predict(states, actions, delta=True)
    # The train model may live on another device; compare on the test model's (on the CPU when
    # that device has no float64, as Apple's MPS).
    device = torch.device("cpu") if mu_p.device.type == "mps" else mu_p.device
    mu_p, var_p, mu_q, var_q = (t.to(device) for t in (mu_p, var_p, mu_q, var_q))
    return gaussian_kl(mu_p.double(), var_p.double(), mu_q.double(), var_q.double())


def kl_score(test_model: "ProbabilisticEnsemble", train_model: "ProbabilisticEnsemble",
             states: Any, actions: Any) -> float:
    """The PNN baseline's score: ``KL(f_test || f_train)`` averaged over the given inputs.

    Higher means the test environment's learnt dynamics disagree more with the training
    environments'; the paper flags p' as OOTD when this exceeds a threshold (the mean score over
    held-out in-distribution seeds).
    """
    kl = ensemble_kl(test_model, train_model, states, actions)
    if kl.numel() == 0:
        raise ValueError("kl_score needs at least one (state, action) input")
    return float(kl.mean())
