"""The training loop of stacked ensembles: one forward and one hand-written backward per minibatch.

The members of every ensemble being trained live in the same tensors (weights of shape
(members, in, out), the members of all ensembles one after the other), so a minibatch step is
one ``baddbmm`` per layer forward and two ``bmm`` per layer backward, whatever the number of
ensembles. The backward pass is written out instead of left to autograd: the network is a plain
MLP with a closed-form loss, and doing it by hand skips the graph, writes every intermediate into
a buffer allocated once, and sums nothing twice. The gradients equal autograd's to float
roundoff (the tests compare the training with a member-by-member autograd reference).

The loss of a member depends only on that member's parameters, and Adam's update is elementwise,
so training several ensembles stacked gives each the updates it would get trained alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

import torch
import torch.nn.functional as F
from torch import Tensor

from galilai_detect.pnn.training import ACTIVATIONS, LOG_2PI, make_adam

__all__ = ["ACTIVATION_GRADS", "StackedParameters", "check_finite_losses", "train_stacked"]

#: Per activation name, ``d act(z) / dz`` applied to an incoming gradient: ``fn(grad, z, act(z))``,
#: the same kernels autograd calls.
ACTIVATION_GRADS: dict[str, Callable[[Tensor, Tensor, Tensor], Tensor]] = {
    "silu": lambda g, z, h: torch.ops.aten.silu_backward(g, z),
    "relu": lambda g, z, h: torch.ops.aten.threshold_backward(g, h, 0),
    "tanh": lambda g, z, h: torch.ops.aten.tanh_backward(g, h),
    "elu": lambda g, z, h: torch.ops.aten.elu_backward(g, 1.0, 1.0, 1.0, False, z),
    "gelu": lambda g, z, h: torch.ops.aten.gelu_backward(g, z),
}


class StackedParameters:
    """The trainable tensors of stacked members: per layer a weight (S, in, out) and a bias
    (S, 1, out), and the log-variance bounds (S, 1, state_dim), S members in all."""

    def __init__(self, weights: list[Tensor], biases: list[Tensor], max_logvar: Tensor,
                 min_logvar: Tensor) -> None:
        def leaf(t: Tensor) -> torch.nn.Parameter:
            p = torch.nn.Parameter(t.detach().clone())
            p.grad = torch.zeros_like(p)  # written in place every step
            return p

        self.weights = [leaf(w) for w in weights]
        self.biases = [leaf(b) for b in biases]
        self.max_logvar = leaf(max_logvar)
        self.min_logvar = leaf(min_logvar)

    def all(self) -> list[torch.nn.Parameter]:
        return [*self.weights, *self.biases, self.max_logvar, self.min_logvar]


def _soft_bound_with_grads(raw: Tensor, lo: Tensor, hi: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``soft_bound_logvar(raw, lo, hi)`` and its two local slopes (d u/d raw, d logvar/d u)."""
    a1 = hi - raw
    u = hi - F.softplus(a1)
    a2 = u - lo
    return lo + F.softplus(a2), torch.sigmoid(a1), torch.sigmoid(a2)


def train_stacked(
    params: StackedParameters,
    x: Tensor,
    y: Tensor,
    orders: Iterable[Tensor],
    *,
    groups: int,
    batch_size: int,
    lr: float,
    penalty: float,
    activation: str,
    on_epoch: Callable[[Tensor], None] | None = None,
) -> None:
    """Train ``params`` in place: Adam on the summed Gaussian NLL of every member, plus the penalty.

    Args:
        params: The stacked members (S of them).
        x: Standardised inputs of all ensembles' rows, shape (R, in).
        y: Standardised delta targets of the same rows, shape (R, state_dim).
        orders: Per epoch, a (S, n) tensor of row indices into ``x``: member s's visiting order.
        groups: How many consecutive members form one ensemble (their mean NLL is its loss).
        batch_size: Minibatch length; the last minibatch of an epoch holds the rest.
        lr: Adam's learning rate.
        penalty: Weight of ``sum(max_logvar) - sum(min_logvar)``.
        activation: Hidden activation name (a key of :data:`ACTIVATION_GRADS`).
        on_epoch: Called after every epoch with the per-ensemble mean NLL per transition, shape
            (S // groups,); may raise to stop the training.
    """
    act = ACTIVATIONS[activation][0]
    act_grad = ACTIVATION_GRADS[activation]
    weights, biases = params.weights, params.biases
    n_layers = len(weights)
    d = params.max_logvar.shape[-1]
    optimiser = make_adam(params.all(), lr)
    buffers: dict[int, tuple[Tensor, Tensor, list[Tensor], Tensor]] = {}
    # the epoch's loss is summed in float64, on a device that has it (Apple's MPS has not)
    sum_dtype = torch.float32 if x.device.type == "mps" else torch.float64

    def buffers_for(b: int, s: int) -> tuple[Tensor, Tensor, list[Tensor], Tensor]:
        # One set per minibatch length (two per epoch at most): allocated once, reused every step.
        if b not in buffers:
            buffers[b] = (torch.empty(s, b, x.shape[1], device=x.device),
                          torch.empty(s, b, d, device=x.device),
                          [torch.empty(s, b, w.shape[2], device=x.device) for w in weights],
                          torch.empty(s, b, 2 * d, device=x.device))
        return buffers[b]

    with torch.no_grad():
        for order in orders:
            s, n = order.shape
            total = torch.zeros(s, dtype=sum_dtype, device=x.device)
            for start in range(0, n, batch_size):
                idx = order[:, start:start + batch_size].contiguous()
                b = idx.shape[1]
                xb, yb, zs, g_out = buffers_for(b, s)
                torch.index_select(x, 0, idx.view(-1), out=xb.view(-1, x.shape[1]))
                torch.index_select(y, 0, idx.view(-1), out=yb.view(-1, d))

                # Forward: z_l = b_l + h_{l-1} W_l, h_l = act(z_l); the last z holds mean and raw log-var.
                hs = [xb]
                for i in range(n_layers):
                    torch.baddbmm(biases[i], hs[-1], weights[i], out=zs[i])
                    if i < n_layers - 1:
                        hs.append(act(zs[i]))
                out = zs[-1]
                mean, raw = out[..., :d], out[..., d:]
                logvar, du_draw, dlv_du = _soft_bound_with_grads(raw, params.min_logvar, params.max_logvar)
                inv_var = torch.exp(-logvar)
                r = mean - yb
                q = r.square().mul_(inv_var)
                total += (0.5 * (q + logvar + LOG_2PI)).sum(-1).sum(-1, dtype=sum_dtype)

                # Backward of the mean over the minibatch of sum_d 0.5 (r^2 / var + logvar + log 2 pi).
                torch.mul(r, inv_var, out=g_out[..., :d]).mul_(1.0 / b)
                g_lv = q.neg_().add_(1.0).mul_(0.5 / b)
                g_u = g_lv * dlv_du
                g_raw = g_u * du_draw
                g_out[..., d:].copy_(g_raw)
                torch.sum(g_lv - g_u, 1, keepdim=True, out=params.min_logvar.grad).sub_(penalty)
                torch.sum(g_u - g_raw, 1, keepdim=True, out=params.max_logvar.grad).add_(penalty)
                g = g_out
                for i in range(n_layers - 1, -1, -1):
                    torch.bmm(hs[i].transpose(1, 2), g, out=weights[i].grad)
                    torch.sum(g, 1, keepdim=True, out=biases[i].grad)
                    if i > 0:
                        g = act_grad(torch.bmm(g, weights[i].transpose(1, 2)), zs[i - 1], hs[i])
                optimiser.step()
            if on_epoch is not None:
                on_epoch(total.view(-1, groups).mean(1) / n)


def check_finite_losses(losses: Tensor, epoch: int) -> None:
    """RuntimeError when an ensemble's epoch loss is not finite (the training diverged)."""
    bad = [i for i, v in enumerate(losses.tolist()) if not math.isfinite(v)]
    if bad:
        which = "" if len(losses) == 1 else f" of ensemble(s) {bad}"
        raise RuntimeError(f"training diverged (loss {losses[bad[0]].item()}{which} in epoch {epoch}); "
                           f"try a smaller lr")
