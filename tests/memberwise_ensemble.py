"""Member-by-member reference for :class:`~galilai_detect.pnn.ProbabilisticEnsemble`.

The same model written the obvious way: M separate ``nn.Sequential`` networks, each with its own
log-variance bounds and its own Adam optimiser, trained in a Python loop over members. It exists
to check the batched ensemble (same weights give the same outputs; same seed gives the same
training) and to measure what batching saves (``benchmarks/bench_pnn.py``). Use the batched
ensemble for real work.

With one seed both trainers draw the same initial weights, bootstrap resamples and minibatch
orders (from :mod:`galilai_detect.pnn.training`), and the loss of member m depends only on member m's parameters, so
each member follows the same optimisation path in both, up to floating-point roundoff.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from galilai_detect.pnn.ensemble import ProbabilisticEnsemble, moment_match
from galilai_detect.pnn.training import (
    ACTIVATIONS,
    check_fit_arguments,
    check_inputs,
    check_transitions,
    epoch_orders,
    gaussian_nll,
    init_layers,
    make_adam,
    mean_std,
    soft_bound_logvar,
)
from galilai_detect.seeding import resolve_seed

__all__ = ["MemberwiseEnsemble"]


class MemberwiseEnsemble(torch.nn.Module):
    """M independent ``nn.Sequential`` members; same arguments as ``ProbabilisticEnsemble``."""

    def __init__(self, state_dim: int, action_dim: int, **hyperparameters: Any) -> None:
        super().__init__()
        # The batched ensemble validates the arguments and fills in the defaults: one source of both.
        spec = ProbabilisticEnsemble(state_dim, action_dim, **hyperparameters).hyperparameters()
        for name, value in spec.items():
            setattr(self, name, value)
        hidden, activation = self.hidden_sizes, self.activation

        sizes = [self.state_dim + self.action_dim, *hidden, 2 * self.state_dim]
        act_cls = ACTIVATIONS[activation][1]

        def member() -> torch.nn.Sequential:
            layers: list[torch.nn.Module] = []
            for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
                # skip_init: no draw from the global RNG; ``fit`` or ``from_ensemble`` sets weights.
                layers.append(torch.nn.utils.skip_init(torch.nn.Linear, fan_in, fan_out))
                if i < len(sizes) - 2:
                    layers.append(act_cls())
            return torch.nn.Sequential(*layers)

        self.members = torch.nn.ModuleList([member() for _ in range(self.ensemble_size)])
        d = self.state_dim
        self.max_logvar = torch.nn.ParameterList(
            [torch.nn.Parameter(torch.full((d,), self.init_max_logvar))
             for _ in range(self.ensemble_size)])
        self.min_logvar = torch.nn.ParameterList(
            [torch.nn.Parameter(torch.full((d,), self.init_min_logvar))
             for _ in range(self.ensemble_size)])
        n_in = self.state_dim + self.action_dim
        self.register_buffer("input_mean", torch.zeros(n_in))
        self.register_buffer("input_std", torch.ones(n_in))
        self.register_buffer("delta_mean", torch.zeros(d))
        self.register_buffer("delta_std", torch.ones(d))

    @classmethod
    def from_ensemble(cls, ensemble: ProbabilisticEnsemble) -> "MemberwiseEnsemble":
        """A copy of ``ensemble``'s weights, bounds and normalisation as separate members."""
        ref = cls(**ensemble.hyperparameters())
        with torch.no_grad():
            for m, net in enumerate(ref.members):
                linears = [layer for layer in net if isinstance(layer, torch.nn.Linear)]
                for linear, w, b in zip(linears, ensemble.weights, ensemble.biases, strict=True):
                    linear.weight.copy_(w[m].T)
                    linear.bias.copy_(b[m, 0])
                ref.max_logvar[m].copy_(ensemble.max_logvar[m, 0])
                ref.min_logvar[m].copy_(ensemble.min_logvar[m, 0])
            for name in ("input_mean", "input_std", "delta_mean", "delta_std"):
                getattr(ref, name).copy_(getattr(ensemble, name))
        return ref

    def _load_initial(self, layers: list[tuple[Tensor, Tensor]]) -> None:
        with torch.no_grad():
            for m, net in enumerate(self.members):
                linears = [layer for layer in net if isinstance(layer, torch.nn.Linear)]
                for linear, (w, b) in zip(linears, layers, strict=True):
                    linear.weight.copy_(w[m].T)
                    linear.bias.copy_(b[m, 0])
                self.max_logvar[m].fill_(self.init_max_logvar)
                self.min_logvar[m].fill_(self.init_min_logvar)

    def member_forward(self, m: int, x: Tensor) -> tuple[Tensor, Tensor]:
        """Member m on standardised inputs (B, in): standardised delta mean and log-variance."""
        mean, raw = self.members[m](x).split(self.state_dim, dim=-1)
        return mean, soft_bound_logvar(raw, self.min_logvar[m], self.max_logvar[m])

    def fit(self, states: Any, actions: Any, next_states: Any, *, epochs: int = 40,
            batch_size: int = 256, lr: float = 1e-3, seed: int | None = None) -> list[float]:
        """Train member after member within each epoch; same schedule and loss as the ensemble."""
        check_fit_arguments(epochs, batch_size, lr, seed)
        device = self.input_mean.device
        s, a, s2 = check_transitions(states, actions, next_states, self.state_dim,
                                     self.action_dim, device)
        generator = torch.Generator().manual_seed(resolve_seed(seed) % 2**64)
        n = len(s)
        x_raw, delta = torch.cat([s, a], dim=-1), s2 - s
        with torch.no_grad():
            for buf, value in zip((self.input_mean, self.input_std, self.delta_mean,
                                   self.delta_std), (*mean_std(x_raw), *mean_std(delta)), strict=True):
                buf.copy_(value)
        x = (x_raw - self.input_mean) / self.input_std
        y = (delta - self.delta_mean) / self.delta_std
        sizes = [self.state_dim + self.action_dim, *self.hidden_sizes, 2 * self.state_dim]
        self._load_initial(init_layers(generator, self.ensemble_size, sizes))

        optimisers = [
            make_adam([*net.parameters(), self.max_logvar[m], self.min_logvar[m]], lr)
            for m, net in enumerate(self.members)]
        penalty = self.logvar_bound_penalty
        losses = []
        for order in epoch_orders(generator, n, self.ensemble_size, epochs, self.bootstrap):
            order = order.to(device)
            total = 0.0
            for m in range(self.ensemble_size):
                member_order = order[m] if self.bootstrap else order[0]
                optimiser = optimisers[m]
                for start in range(0, n, batch_size):
                    idx = member_order[start:start + batch_size]
                    mean, logvar = self.member_forward(m, x[idx])
                    nll = gaussian_nll(mean, logvar, y[idx])
                    loss = nll + penalty * (self.max_logvar[m].sum() - self.min_logvar[m].sum())
                    optimiser.zero_grad(set_to_none=True)
                    loss.backward()
                    optimiser.step()
                    total += float(nll.detach()) * len(idx)
            losses.append(total / (n * self.ensemble_size))
        return losses

    @torch.no_grad()
    def predict_members(self, states: Any, actions: Any, *,
                        delta: bool = False) -> tuple[Tensor, Tensor]:
        """Per-member means and variances, shape (M, N, state_dim), like the ensemble's."""
        s, a = check_inputs(states, actions, self.state_dim, self.action_dim,
                            self.input_mean.device)
        x = (torch.cat([s, a], dim=-1) - self.input_mean) / self.input_std
        means, variances = [], []
        for m in range(self.ensemble_size):
            mean, logvar = self.member_forward(m, x)
            mean = mean * self.delta_std + self.delta_mean
            means.append(mean if delta else mean + s)
            variances.append(torch.exp(logvar) * self.delta_std.square())
        return torch.stack(means), torch.stack(variances)

    @torch.no_grad()
    def predict(self, states: Any, actions: Any, *, delta: bool = False) -> tuple[Tensor, Tensor]:
        s, a = check_inputs(states, actions, self.state_dim, self.action_dim,
                            self.input_mean.device)
        mean, var = moment_match(*self.predict_members(s, a, delta=True))
        return (mean if delta else mean + s), var
