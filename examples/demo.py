"""Demo: intervene on causal factors of GalilAI/Hopper-v0, then detect out-of-task-distribution envs.

Part 1 replays the same open-loop actions under gravity and wind interventions: every difference
in the trajectory is the factor's effect. Part 2 fits the default GalilAI detector on Hoppers of
varied mass (the training distribution of a transfer policy): 25 training masses placed where the
outcome moves fast, its verdict calibrated on 158 fresh Hoppers of that distribution so that, with
probability 0.9, this fit's false-positive rate is at most 5%, and that rate measured on 100 more.
It then asks about test envs: some of a mass it never saw (in distribution) and some with a factor
it never saw varied (out of distribution), beside the paper's own rule (its 9 training masses and
its second search per test env).

    python examples/demo.py [--seed 0] [--gif experiment.gif]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import galilai_envs  # noqa: F401  (registers the GalilAI/* ids)
from galilai_detect import GalilAIDetector
from galilai_envs import TaskDistribution

STEPS = 60
INTERVENTIONS = {
    "nominal": {},
    "gravity -19.6": {"gravity": -19.6},
    "gravity -2.0": {"gravity": -2.0},
    "gravity_x +10 (paper's wind)": {"gravity_x": 10.0},
    "wind +20 m/s (air)": {"wind": 20.0},
}
DIST = TaskDistribution("GalilAI/Hopper-v0", {"mass": (0.2, 2.0)})
TEST_ENVS = {
    "mass 1.0 (in distribution)": {"mass": 1.0},
    "mass 1.6 (in distribution)": {"mass": 1.6},
    "gravity -12.3 (25% stronger)": {"gravity": -12.26},
    "gravity_x +10 (unseen factor)": {"gravity_x": 10.0},
    "gravity -19.6 (unseen factor)": {"gravity": -19.6},
}


def rollout(env: gym.Env, do: dict[str, float], actions: np.ndarray, seed: int) -> dict[str, float]:
    """Replay ``actions`` under ``do``; report where the torso went."""
    env.reset(seed=seed, options={"undo": True, "do": do})
    data = env.unwrapped.data
    xs, zs = [float(data.qpos[0])], [float(data.qpos[1])]
    for action in actions:
        env.step(action)
        xs.append(float(data.qpos[0]))
        zs.append(float(data.qpos[1]))
    return {"final_x": xs[-1], "min_z": min(zs), "max_z": max(zs)}


def interventions(seed: int) -> None:
    env = gym.make("GalilAI/Hopper-v0", terminate_when_unhealthy=False)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(env.action_space.low, env.action_space.high, size=(STEPS, *env.action_space.shape))
    print(f"Part 1. GalilAI/Hopper-v0: {STEPS} steps of the same random actions under each intervention\n")
    print(f"  {'intervention':30s} {'final x (m)':>12s} {'min z (m)':>10s} {'max z (m)':>10s}")
    base = None
    for label, do in INTERVENTIONS.items():
        r = rollout(env, do, actions, seed)
        base = base or r
        shift = "" if r is base else f"   (x {r['final_x'] - base['final_x']:+.3f} vs nominal)"
        print(f"  {label:30s} {r['final_x']:12.3f} {r['min_z']:10.3f} {r['max_z']:10.3f}{shift}")
    env.close()


def detection(seed: int, gif: str | None) -> None:
    print("\nPart 2. GalilAI detector for Hoppers of mass 0.2-2.0 x nominal\n")
    t = time.perf_counter()
    detector = GalilAIDetector().fit(DIST, seed=seed)  # the default: see the docstring
    masses = [round(m, 3) for m in detector.grid_axes["mass"]]
    cal = detector.calibration
    print(f"  fit: {time.perf_counter() - t:.1f} s; training masses {masses}")
    print(f"  calibrated on {len(cal.probe_statistics)} probe Hoppers ({cal.statistic}); this fit's false positives "
          f"on {cal.held_out.n} more: {cal.held_out}")
    t = time.perf_counter()
    paper = GalilAIDetector(verdict="paper", progress=False).fit(DIST, seed=seed)  # the paper's method, by name
    print(f"  the paper's fit (9 masses, a 20 x 20 search): {time.perf_counter() - t:.1f} s\n")
    print(f"  {'test env':32s} {'OOTD?':>6s} {'score':>7s} {'p-value':>8s} {'paper rule':>10s}  {'nearest masses':22s} {'time':>6s}")
    for label, do in TEST_ENVS.items():
        test_env = gym.make("GalilAI/Hopper-v0", do=do)
        t = time.perf_counter()
        d = detector.detect(test_env)
        elapsed = time.perf_counter() - t
        belief = [masses[i] for i in d.info["belief_set"]]
        rule = "OOTD" if paper.detect(test_env).is_ootd else "in dist."
        print(f"  {label:32s} {'yes' if d.is_ootd else 'no':>6s} {d.score:7.3f} {d.info['p_value']:8.3f} {rule:>10s}  "
              f"{str(belief):22s} {elapsed:5.2f}s")
        if gif and do == {"gravity_x": 10.0}:
            from galilai_detect.render import render_detection
            print(f"    (experiment in the belief set and the test env written to {render_detection(paper, test_env, paper.detect(test_env), gif)})")
    print(f"\n  score: the {cal.statistic} statistic (higher = more OOTD): under each of 40 experiments, how far the "
          "test env's\n  trajectory lies from its two nearest training masses', over how well those interpolate each "
          "other,\n  averaged over the middle half of the 40; OOTD when it exceeds the threshold the probes set (p-value at most "
          f"{cal.level:.3f}, the conditional guarantee's level for alpha = {detector.alpha}).\n  paper rule: the "
          "paper's verdict, OOTD when its second search leaves the test env alone in its cluster\n  "
          "(GalilAIDetector(verdict='paper'), no stated false-alarm rate).")


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The docstring as written, and every option's default after its description."""


def build_parser() -> argparse.ArgumentParser:
    """The command line, every option described and with its default."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--seed", type=int, default=0, help="seeds the actions replayed, the fit and the detections")
    parser.add_argument("--gif", default=None, help="render the gravity_x experiment to this GIF (needs MUJOCO_GL=egl without a display)")
    return parser


def main() -> None:
    args = build_parser().parse_args()
    interventions(args.seed)
    detection(args.seed, args.gif)


if __name__ == "__main__":
    main()
