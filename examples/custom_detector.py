"""Write your own OOTD detector and benchmark it against the PNN baseline.

`RandomProbeNN` is a small real detector: it plays a few random open-loop action sequences in
every training env and in the test env (through the same experiment backends GalilAI uses, so it
only ever acts in black-box copies) and scores the test env by how far its trajectories lie from
the nearest training env's, relative to how far training envs lie from each other. Anything with
`fit(train_envs, seed=...)` and `detect(test_env) -> Detection` is a detector: the benchmark loads
it by its name, `"module:Class"`.

    python examples/custom_detector.py [--out runs/custom-detector] [--seeds 2]
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

import gymnasium as gym
import numpy as np

from galilai_detect import Detection
from galilai_detect.backends import backend_for
from galilai_detect.galilai.distances import standardized_euclidean


class RandomProbeNN:
    """Nearest-neighbour distance between trajectories under random probing actions.

    Args:
        n_probes: random action sequences played in every env.
        steps: frames per sequence (each random action is held ``hold`` frames).
        hold: frames each random action is held.
        margin: the test env is flagged when it lies ``margin`` times farther from its nearest
            training env than the most isolated training env lies from its own nearest one.
    """

    def __init__(self, n_probes: int = 8, steps: int = 60, hold: int = 10, margin: float = 1.5,
                 n_threads: int | None = None, progress: bool = False) -> None:
        self.n_probes, self.steps, self.hold, self.margin = n_probes, steps, hold, margin
        self.n_threads = n_threads
        self._backend_cls = None
        self._copies: list = []
        self._actions: np.ndarray | None = None
        self._scale = 1.0

    def _probe(self, copies: list) -> np.ndarray:
        """Distances ``(envs, envs)`` between envs, averaged over the probes."""
        with self._backend_cls(copies, self.n_threads) as backend:
            traj = backend.rollout(self._actions)
        return standardized_euclidean(traj.obs).mean(axis=0)

    def fit(self, train_envs: Sequence[gym.Env], seed: int | None = None) -> RandomProbeNN:
        train_envs = list(train_envs)
        if len(train_envs) < 2:
            raise ValueError("fit needs at least two training envs")
        self._backend_cls = backend_for(train_envs[0])
        self._copies = [self._backend_cls.copy_env(e) for e in train_envs]
        low, high = self._backend_cls(self._copies[:1]).action_bounds
        rng = np.random.default_rng(seed)
        coarse = rng.uniform(low, high, size=(self.n_probes, self.steps // self.hold, len(low)))
        self._actions = np.repeat(coarse, self.hold, axis=1)
        d = self._probe(self._copies)
        np.fill_diagonal(d, np.inf)
        self._scale = float(d.min(axis=1).max())  # the most isolated training env's nearest neighbour
        return self

    def detect(self, test_env: gym.Env, seed: int | None = None) -> Detection:
        # Deterministic: the probes were drawn at fit time, so ``seed`` has nothing to seed.
        if self._actions is None:
            raise RuntimeError("call fit(train_envs) before detect")
        d = self._probe([*self._copies, self._backend_cls.copy_env(test_env)])
        nearest = float(d[-1, :-1].min())
        score = nearest / self._scale
        return Detection(score > self.margin, score, {"nearest_distance": nearest, "scale": self._scale})


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The docstring as written, and every option's default after its description."""


def build_parser() -> argparse.ArgumentParser:
    """The command line, every option described and with its default."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--out", default="runs/custom-detector", help="run directory (results.db, metrics, heatmaps)")
    parser.add_argument("--seeds", type=int, default=2, help="seeds 0..N-1 of the sweep to run")
    parser.add_argument("--sweep", default="hopper-gravity_x-mass-quick",
                        help="a shipped sweep (galilai bench list) whose PNN the custom detector is set against")
    return parser


def main() -> None:
    from galilai_detect.bench.report import format_table, make_report
    from galilai_detect.bench.runner import run_sweep
    from galilai_detect.bench.sweep import DetectorSpec, resolve_sweep

    args = build_parser().parse_args()
    base = resolve_sweep(args.sweep)
    pnn = next(d for d in base.detectors if d.name == "pnn")
    # This file is importable as `custom_detector` when run as a script (its folder is on sys.path).
    sweep = base.__class__(**{**base.__dict__, "detectors": (DetectorSpec("custom_detector:RandomProbeNN",
                              label="random-probe-nn"), pnn), "seeds": tuple(range(args.seeds)),
                              "name": f"{base.name}-custom"})
    summary = run_sweep(sweep, args.out, executor="inline")
    print(summary)
    report = make_report(args.out, n_bootstrap=200)
    print(format_table(report.metrics, n_bootstrap=200))
    print("files:", *[str(f) for f in report.files], sep="\n  ")


if __name__ == "__main__":
    main()
