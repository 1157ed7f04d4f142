"""Training time of the batched PNN ensemble next to the same model trained member by member.

Both train on the same synthetic Hopper-sized transitions (state dim 11, action dim 3) with the
same seed, epochs, batch size and optimiser; with one seed they start from the same weights and
see the same minibatches, so they do the same arithmetic and end at the same losses (printed as
a check). The default size is one first round of the paper's search on the training envs:
20 plans x 20 CEM iterations x 9 envs x 60 steps = 216,000 transitions. An epoch costs the same
every time, so by default one epoch is timed per round and the paper's 40 extrapolated.

    python benchmarks/bench_pnn.py [--transitions 216000] [--epochs 1] [--rounds 3]
                                   [--batch-size 256] [--ensemble-size 10]
                                   [--hidden 200 200 200 200] [--threads N]

Each round times both trainers back to back; the figure per trainer is its best round (least
disturbed by the rest of the machine: other processes competing for the cores slow torch's
OpenMP threads down by far more than their share, so compare ratios, and check the load).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from galilai_detect.pnn import ProbabilisticEnsemble

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the member-by-member reference lives with the tests
from memberwise_ensemble import MemberwiseEnsemble  # noqa: E402

STATE_DIM, ACTION_DIM = 11, 3


def synthetic_transitions(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Smooth nonlinear dynamics with noise; only the sizes matter for timing."""
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(n, STATE_DIM)).astype(np.float32)
    a = rng.uniform(-1, 1, size=(n, ACTION_DIM)).astype(np.float32)
    w_s = rng.normal(scale=0.3, size=(STATE_DIM, STATE_DIM))
    w_a = rng.normal(scale=0.3, size=(ACTION_DIM, STATE_DIM))
    delta = 0.1 * np.tanh(s @ w_s + a @ w_a) + 0.01 * rng.normal(size=(n, STATE_DIM))
    return s, a, (s + delta).astype(np.float32)


def timed_fit(model: torch.nn.Module, data, **fit_kwargs) -> tuple[float, float, list[float]]:
    """Wall seconds, process CPU seconds (all threads) and the per-epoch losses of one fit."""
    wall, cpu = time.perf_counter(), time.process_time()
    losses = model.fit(*data, **fit_kwargs)
    return time.perf_counter() - wall, time.process_time() - cpu, losses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--transitions", type=int, default=20 * 20 * 9 * 60)
    parser.add_argument("--epochs", type=int, default=1, help="epochs per timed fit")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--ensemble-size", type=int, default=10)
    parser.add_argument("--hidden", type=int, nargs="*", default=[200, 200, 200, 200])
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    data = synthetic_transitions(args.transitions)
    arch = {"ensemble_size": args.ensemble_size, "hidden_sizes": args.hidden}
    fit_kwargs = {"epochs": args.epochs, "batch_size": args.batch_size, "lr": 1e-3, "seed": 0}
    steps = -(-args.transitions // args.batch_size)
    print(f"torch {torch.__version__}, torch.get_num_threads() = {torch.get_num_threads()}, "
          f"os.cpu_count() = {os.cpu_count()}, load average {os.getloadavg()[0]:.2f}")
    print(f"{args.transitions} transitions (state {STATE_DIM}, action {ACTION_DIM}), "
          f"M = {args.ensemble_size}, hidden {args.hidden}, batch {args.batch_size} "
          f"({steps} minibatches per epoch), {args.epochs} epoch(s) x {args.rounds} round(s)")

    # Warm-up: the first fit in a process pays one-off costs (thread pools, kernel dispatch).
    warm = tuple(x[:2048] for x in data)
    for cls in (ProbabilisticEnsemble, MemberwiseEnsemble):
        cls(STATE_DIM, ACTION_DIM, **arch).fit(*warm, epochs=1, batch_size=args.batch_size, seed=0)

    best = {"batched": (float("inf"), 0.0), "member loop": (float("inf"), 0.0)}
    losses = {}
    for _ in range(args.rounds):
        for name, cls in (("batched", ProbabilisticEnsemble), ("member loop", MemberwiseEnsemble)):
            wall, cpu, losses[name] = timed_fit(cls(STATE_DIM, ACTION_DIM, **arch), data,
                                                **fit_kwargs)
            best[name] = min(best[name], (wall, cpu))

    print(f"{'trainer':<12} {'wall s':>9} {'cpu s':>9} {'wall s/epoch':>13} "
          f"{'40 epochs s':>12}  final loss")
    for name, (wall, cpu) in best.items():
        per_epoch = wall / args.epochs
        print(f"{name:<12} {wall:9.2f} {cpu:9.2f} {per_epoch:13.2f} {40 * per_epoch:12.1f}  "
              f"{losses[name][-1]:.6f}")
    print(f"ratio member loop / batched (wall): "
          f"{best['member loop'][0] / best['batched'][0]:.2f}x")
    print(f"load average at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
