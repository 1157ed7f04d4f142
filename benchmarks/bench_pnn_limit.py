"""The PNN's training throughput next to the limit of the same arithmetic on this machine.

For the detector's default model (10 members of 2 x 200 SiLU units, batch 256) at Hopper's and
Walker2d's sizes (state = [qpos, qvel]: 12 and 18; actions 3 and 6), one run prints:

* the trainer (``ProbabilisticEnsemble.fit``, one epoch over a detection's 24,000 transitions:
  minibatch gathering, loss, backward, Adam, everything);
* the same trainer fitting K ensembles as one stack (``fit_ensembles``), per ensemble;
* the previous trainer (autograd backward, ``x[idx]`` gathering), rebuilt here as the reference;
* the limit: the same batched matmuls (``baddbmm`` forward, two ``bmm`` per layer backward, into
  preallocated buffers) in a tight loop at batch 256 and larger, nothing else; and that loop
  with the hidden activation and its derivative added (arithmetic the model cannot skip).

Throughput is samples x members per second and the FLOP rate it implies (forward + backward of
the member MLPs: ``2 in out`` per layer forward, as much for the weight gradients, as much again
for the input gradients of all but the first layer). Each round runs every measurement once,
alternating; the figure kept is each one's best round. The load average is printed at the start
and the end: compare ratios from one run, never figures from runs under different loads.

    python benchmarks/bench_pnn_limit.py [--threads 1] [--rounds 3] [--transitions 24000]
                                         [--stack 6] [--envs hopper walker2d]

``--threads 1`` (default) is what a harness worker uses.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F

from galilai_detect.pnn import ProbabilisticEnsemble, fit_ensembles
from galilai_detect.pnn.stacked import ACTIVATION_GRADS
from galilai_detect.pnn.training import epoch_orders, gaussian_nll, make_adam

ENVS = {"hopper": (12, 3), "walker2d": (18, 6)}  # (state = [qpos, qvel], action) of the MuJoCo backend
MEMBERS, HIDDEN, BATCH = 10, (200, 200), 256


def flop_per_sample_member(sizes: list[int]) -> int:
    """Forward + backward FLOPs of one member on one sample (matmuls only)."""
    pairs = list(zip(sizes[:-1], sizes[1:], strict=False))
    forward = sum(2 * i * o for i, o in pairs)
    return 2 * forward + sum(2 * i * o for i, o in pairs[1:])


def synthetic(n: int, state_dim: int, action_dim: int, seed: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(n, state_dim)).astype(np.float32)
    a = rng.uniform(-1, 1, size=(n, action_dim)).astype(np.float32)
    w = rng.normal(scale=0.3, size=(state_dim + action_dim, state_dim))
    delta = 0.1 * np.tanh(np.concatenate([s, a], 1) @ w) + 0.01 * rng.normal(size=(n, state_dim))
    return s, a, (s + delta).astype(np.float32)


def autograd_fit(model: ProbabilisticEnsemble, data: tuple[np.ndarray, ...], seed: int) -> None:
    """One epoch of the previous trainer: ``x[idx]`` per minibatch, autograd backward, fused Adam."""
    s, a, s2 = (torch.as_tensor(t) for t in data)
    gen = torch.Generator().manual_seed(seed)
    x, y = model._prepare_fit(s, a, s2, gen)
    optimiser = make_adam(list(model.parameters()), 1e-3)
    for order in epoch_orders(gen, len(s), model.ensemble_size, 1, model.bootstrap):
        for start in range(0, len(s), BATCH):
            idx = order[:, start:start + BATCH]
            mean, logvar = model(x[idx])
            nll = gaussian_nll(mean, logvar, y[idx])
            loss = nll.sum() + model.logvar_bound_penalty * (model.max_logvar.sum() - model.min_logvar.sum())
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            float(nll.detach().mean())


def matmul_loop(sizes: list[int], batch: int, steps: int, activation: bool) -> Callable[[], None]:
    """A tight loop of the model's batched matmuls forward and backward (and the activation)."""
    gen = torch.Generator().manual_seed(0)
    w = [torch.rand(MEMBERS, i, o, generator=gen) * 0.1 for i, o in zip(sizes[:-1], sizes[1:], strict=False)]
    b = [torch.rand(MEMBERS, 1, o, generator=gen) for o in sizes[1:]]
    x = torch.randn(MEMBERS, batch, sizes[0], generator=gen)
    g_out = torch.randn(MEMBERS, batch, sizes[-1], generator=gen)
    z = [torch.empty(MEMBERS, batch, o) for o in sizes[1:]]
    gw = [torch.empty_like(t) for t in w]
    gh = [torch.empty(MEMBERS, batch, i) for i in sizes[1:-1]]
    act, act_grad = F.silu, ACTIVATION_GRADS["silu"]
    last = len(w) - 1

    def run() -> None:
        for _ in range(steps):
            hs = [x]
            for i in range(len(w)):
                torch.baddbmm(b[i], hs[-1], w[i], out=z[i])
                if i < last:
                    hs.append(act(z[i]) if activation else z[i])
            g = g_out
            for i in range(last, -1, -1):
                torch.bmm(hs[i].transpose(1, 2), g, out=gw[i])
                if i > 0:
                    torch.bmm(g, w[i].transpose(1, 2), out=gh[i - 1])
                    g = act_grad(gh[i - 1], z[i - 1], hs[i]) if activation else gh[i - 1]
    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (a harness worker: 1)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--transitions", type=int, default=24_000, help="rows per fit (a detection's)")
    parser.add_argument("--stack", type=int, default=6, help="ensembles fitted as one stack")
    parser.add_argument("--envs", nargs="*", default=list(ENVS), choices=list(ENVS))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    n = args.transitions
    steps_per_epoch = -(-n // BATCH)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), os.cpu_count() = {os.cpu_count()}, "
          f"load average {os.getloadavg()[0]:.2f}")
    print(f"M = {MEMBERS}, hidden {list(HIDDEN)}, batch {BATCH}; fits of 1 epoch over {n} transitions "
          f"({steps_per_epoch} minibatches); best of {args.rounds} alternating rounds")
    for env in args.envs:
        state_dim, action_dim = ENVS[env]
        sizes = [state_dim + action_dim, *HIDDEN, 2 * state_dim]
        flop = flop_per_sample_member(sizes)
        data = synthetic(n, state_dim, action_dim, 0)
        stack = [synthetic(n, state_dim, action_dim, k) for k in range(args.stack)]

        def model() -> ProbabilisticEnsemble:
            return ProbabilisticEnsemble(state_dim, action_dim, ensemble_size=MEMBERS, hidden_sizes=HIDDEN)  # noqa: B023

        # name -> (callable, samples x members it processes); all run within this iteration, so
        # their closures over the loop's variables are what they mean (ruff's B023 waived here)
        # The previous trainer first in each round: it allocates per step, and runs slower right
        # after the stacked fits' large allocations.
        work: dict[str, tuple[Callable[[], None], int]] = {
            "previous trainer (autograd)": (lambda: autograd_fit(model(), data, 0), n * MEMBERS),  # noqa: B023
            "trainer (fit)": (lambda: model().fit(*data, epochs=1, batch_size=BATCH, seed=0), n * MEMBERS),  # noqa: B023
            f"trainer, {args.stack} fits stacked": (
                lambda: fit_ensembles([model() for _ in stack], stack, epochs=1, batch_size=BATCH,  # noqa: B023
                                      seeds=list(range(len(stack)))), n * MEMBERS * len(stack)),  # noqa: B023
        }
        for batch in (BATCH, 1024, 4096):
            steps = max(4, steps_per_epoch * BATCH // batch // 2)
            work[f"limit: matmuls, batch {batch}"] = (matmul_loop(sizes, batch, steps, False), steps * batch * MEMBERS)
        steps = steps_per_epoch // 2
        work[f"limit: matmuls + SiLU, batch {BATCH}"] = (matmul_loop(sizes, BATCH, steps, True),
                                                          steps * BATCH * MEMBERS)
        for fn, _ in work.values():  # warm-up: thread pools, allocator, kernel dispatch
            fn()
        best = {name: math.inf for name in work}
        for _ in range(args.rounds):
            for name, (fn, _) in work.items():
                t = time.perf_counter()
                fn()
                best[name] = min(best[name], time.perf_counter() - t)
        rate = {name: work[name][1] / best[name] for name in work}
        limit = rate[f"limit: matmuls, batch {BATCH}"]
        top = max(v for k, v in rate.items() if k.startswith("limit: matmuls, batch"))
        print(f"\n{env}: in {sizes[0]}, out {sizes[-1]}, {flop:,} FLOP per sample x member (forward + backward)")
        print(f"  {'':38s} {'samples x members/s':>20s} {'GFLOP/s':>8s} {'/ limit@256':>12s} {'/ best limit':>12s}")
        for name in work:
            print(f"  {name:38s} {rate[name]:20,.0f} {rate[name] * flop / 1e9:8.1f} {rate[name] / limit:12.2f} "
                  f"{rate[name] / top:12.2f}")
    print(f"\nload average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
