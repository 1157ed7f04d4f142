"""The pieces of training a probabilistic ensemble, apart from the network itself.

Argument checks, input normalisation, weight initialisation, minibatch orders, the Gaussian loss,
the soft log-variance bounds and the optimiser. Any trainer built from them (the batched
:class:`~galilai_detect.pnn.ProbabilisticEnsemble`, or the member-by-member reference the tests
compare it with) draws their initial weights, bootstrap resamples and minibatch orders from the same
functions in the same order, so with one seed they start from the same weights and see the same
minibatches: any difference in their results comes from the forward pass alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

LOG_2PI = math.log(2.0 * math.pi)

#: Activation names accepted by ``activation=``: the functional form (used by the batched
#: ensemble) and the module class (used by the reference's ``nn.Sequential`` members).
ACTIVATIONS: dict[str, tuple[Callable[[Tensor], Tensor], type[torch.nn.Module]]] = {
    "silu": (F.silu, torch.nn.SiLU),
    "relu": (F.relu, torch.nn.ReLU),
    "tanh": (torch.tanh, torch.nn.Tanh),
    "elu": (F.elu, torch.nn.ELU),
    "gelu": (F.gelu, torch.nn.GELU),
}

# Standard deviations below this are treated as 1 when normalising (a constant input or target
# dimension, e.g. an action that never changes, must not divide by ~0).
_MIN_STD = 1e-8


def check_hyperparameters(
    state_dim: int,
    action_dim: int,
    ensemble_size: int,
    hidden_sizes: Sequence[int],
    activation: str,
    init_max_logvar: float,
    init_min_logvar: float,
    logvar_bound_penalty: float,
) -> list[int]:
    """Validate the architecture's hyperparameters; return ``hidden_sizes`` as a list."""
    for name, value in (("state_dim", state_dim), ("action_dim", action_dim),
                        ("ensemble_size", ensemble_size)):
        if not _is_int(value) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    if isinstance(hidden_sizes, (str, bytes)) or not isinstance(hidden_sizes, Sequence):
        raise ValueError(f"hidden_sizes must be a sequence of positive ints, got {hidden_sizes!r}")
    hidden = list(hidden_sizes)
    if not all(_is_int(h) and h >= 1 for h in hidden):
        raise ValueError(f"hidden_sizes must be a sequence of positive ints, got {hidden_sizes!r}")
    if activation not in ACTIVATIONS:
        raise ValueError(f"unknown activation {activation!r}; valid: {sorted(ACTIVATIONS)}")
    for name, value in (("init_max_logvar", init_max_logvar), ("init_min_logvar", init_min_logvar),
                        ("logvar_bound_penalty", logvar_bound_penalty)):
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
            raise ValueError(f"{name} must be a finite number, got {value!r}")
    if not init_min_logvar < init_max_logvar:
        raise ValueError(f"init_min_logvar ({init_min_logvar}) must be below "
                         f"init_max_logvar ({init_max_logvar})")
    if logvar_bound_penalty < 0:
        raise ValueError(f"logvar_bound_penalty must be >= 0, got {logvar_bound_penalty}")
    return [int(h) for h in hidden]


def check_fit_arguments(epochs: Any, batch_size: Any, lr: Any, seed: Any) -> None:
    if not _is_int(epochs) or epochs < 1:
        raise ValueError(f"epochs must be a positive int, got {epochs!r}")
    if not _is_int(batch_size) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    if not isinstance(lr, (int, float)) or isinstance(lr, bool) or not (math.isfinite(lr) and lr > 0):
        raise ValueError(f"lr must be a positive finite number, got {lr!r}")
    if seed is not None and (not _is_int(seed) or not 0 <= seed < 2**64):
        raise ValueError(f"seed must be None or a non-negative int below 2**64 (torch's generators), got {seed!r}")


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def as_matrix(x: Any, name: str, dim: int, device: torch.device) -> Tensor:
    """``x`` as a float32 tensor of shape (N, dim) on ``device``; ValueError if it is not one."""
    if isinstance(x, np.ndarray) and not x.flags.writeable:
        x = x.copy()  # torch cannot wrap a read-only array (a broadcast view) without a warning
    try:
        t = torch.as_tensor(x)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(f"{name} must be a numeric array of shape (N, {dim}): {exc}") from None
    if t.dtype == torch.bool or t.is_complex() or not (t.is_floating_point() or _integral(t)):
        raise ValueError(f"{name} must be a real numeric array, got dtype {t.dtype}")
    if t.ndim != 2 or t.shape[1] != dim:
        raise ValueError(f"{name} must have shape (N, {dim}), got {tuple(t.shape)}")
    t = t.to(device=device, dtype=torch.float32)
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return t


def _integral(t: Tensor) -> bool:
    return t.dtype in (torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64)


def check_inputs(states: Any, actions: Any, state_dim: int, action_dim: int,
                 device: torch.device) -> tuple[Tensor, Tensor]:
    s = as_matrix(states, "states", state_dim, device)
    a = as_matrix(actions, "actions", action_dim, device)
    if len(s) != len(a):
        raise ValueError(f"states and actions must have the same length, got {len(s)} and {len(a)}")
    return s, a


def check_transitions(states: Any, actions: Any, next_states: Any, state_dim: int, action_dim: int,
                      device: torch.device, min_samples: int = 2) -> tuple[Tensor, Tensor, Tensor]:
    s, a = check_inputs(states, actions, state_dim, action_dim, device)
    s2 = as_matrix(next_states, "next_states", state_dim, device)
    if len(s2) != len(s):
        raise ValueError(f"next_states must have the same length as states, got {len(s2)} and "
                         f"{len(s)}")
    if len(s) < min_samples:
        raise ValueError(f"need at least {min_samples} transitions to fit (mean and std of the "
                         f"inputs and targets), got {len(s)}")
    return s, a, s2


def mean_std(x: Tensor) -> tuple[Tensor, Tensor]:
    """Column means and population standard deviations; near-constant columns get std 1."""
    mean = x.mean(dim=0)
    std = x.std(dim=0, correction=0)
    std = torch.where(std < _MIN_STD, torch.ones_like(std), std)
    return mean, std


def init_layers(generator: torch.Generator, ensemble_size: int,
                sizes: Sequence[int]) -> list[tuple[Tensor, Tensor]]:
    """Initial (weight (M, in, out), bias (M, 1, out)) per layer.

    The distribution is ``torch.nn.Linear``'s default, U(-1/sqrt(in), 1/sqrt(in)) for weights and
    biases, drawn for all members at once, layer by layer, weight before bias.
    """
    layers = []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
        bound = 1.0 / math.sqrt(fan_in)
        w = torch.rand(ensemble_size, fan_in, fan_out, generator=generator) * (2 * bound) - bound
        b = torch.rand(ensemble_size, 1, fan_out, generator=generator) * (2 * bound) - bound
        layers.append((w, b))
    return layers


def epoch_orders(generator: torch.Generator, n: int, ensemble_size: int, epochs: int,
                 bootstrap: bool) -> Iterator[Tensor]:
    """Per epoch, the order in which each member visits its training rows.

    With ``bootstrap`` every member gets its own resample of the n rows (drawn once, with
    replacement) and its own shuffle of that resample in every epoch: a tensor of shape (M, n).
    Without, all members see the same shuffle of the same rows: shape (1, n). Either way an epoch
    is one full pass over each member's data.
    """
    if bootstrap:
        resample = torch.randint(0, n, (ensemble_size, n), generator=generator)
    for _ in range(epochs):
        if bootstrap:
            perms = torch.stack([torch.randperm(n, generator=generator)
                                 for _ in range(ensemble_size)])
            yield torch.gather(resample, 1, perms)
        else:
            yield torch.randperm(n, generator=generator).unsqueeze(0)


def soft_bound_logvar(raw: Tensor, min_logvar: Tensor, max_logvar: Tensor) -> Tensor:
    """Squash ``raw`` smoothly into (min_logvar, max_logvar) with two softplus steps (PETS)."""
    logvar = max_logvar - F.softplus(max_logvar - raw)
    return min_logvar + F.softplus(logvar - min_logvar)


def gaussian_nll(mean: Tensor, logvar: Tensor, target: Tensor) -> Tensor:
    """Gaussian negative log-likelihood per transition, summed over the last dimension and averaged
    over the second to last: shape (..., N, D) -> (...,)."""
    nll = 0.5 * ((mean - target).square() * torch.exp(-logvar) + logvar + LOG_2PI)
    return nll.sum(dim=-1).mean(dim=-1)


def make_adam(params: list[Tensor], lr: float) -> torch.optim.Optimizer:
    """Adam, fused into one kernel per step where this torch supports it (CPU since 2.4).

    The fused and the plain implementation follow the same update rule; fused saves the
    per-tensor overhead of a dozen elementwise kernels per step (~10% of a step here).
    """
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(params, lr=lr)

