"""Demo: intervene on causal factors of GalilAI/Hopper-v0, then detect out-of-task-distribution envs.

Part 1 replays the same open-loop actions under gravity and wind interventions: every difference
in the trajectory is the factor's effect. Part 2 fits a GalilAI detector on Hoppers of varied mass
(the training distribution of a transfer policy), calibrates its verdict on 99 fresh Hoppers of
that distribution (a false-positive rate of at most 1%), and asks it about test envs: some of a
mass it never saw (in distribution) and some with a factor it never saw varied (out of
distribution).

    python examples/demo.py [--seed 0] [--gif experiment.gif]
"""

from __future__ import annotations

import argparse
import dataclasses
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
TRAIN_MASSES = np.round(np.linspace(0.2, 2.0, 9), 3)  # DIST's grid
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
    print(f"\nPart 2. GalilAI detector trained on Hopper masses {TRAIN_MASSES.tolist()} (x nominal)\n")
    t = time.perf_counter()
    # At most 1% false alarms: a guard that rarely stops a policy for nothing. 99 probes are the
    # fewest that allow 0.01 (the default, 0.05, draws 99 and flags above the 5th-highest).
    detector = GalilAIDetector(alpha=0.01, n_probes=99).fit(DIST, seed=seed)  # the 9-mass grid, 99 probes off it
    # The paper's own rule on the same fitted experiment: a second search per test env.
    state = detector.get_state()
    paper = GalilAIDetector.from_state(dataclasses.replace(state, params={**state.params, "verdict": "paper",
                                                                           "progress": False}))
    cal = detector.calibration
    print(f"  fit and calibration: {time.perf_counter() - t:.1f} s, experiment reward {detector.experiment.reward:.3f}, "
          f"training clusters {detector.experiment.labels.tolist()}")
    print(f"  calibrated on {len(cal.probe_statistics)} probe Hoppers: {cal.statistic} from "
          f"{min(cal.probe_statistics):.3f} to {max(cal.probe_statistics):.3f}\n")
    print(f"  {'test env':32s} {'OOTD?':>6s} {'score':>7s} {'p-value':>8s} {'paper rule':>10s}  {'belief set (masses)':24s} {'time':>6s}")
    for label, do in TEST_ENVS.items():
        test_env = gym.make("GalilAI/Hopper-v0", do=do)
        t = time.perf_counter()
        d = detector.detect(test_env)
        elapsed = time.perf_counter() - t
        belief = [float(TRAIN_MASSES[i]) for i in d.info["belief_set"]]
        rule = "OOTD" if paper.detect(test_env).is_ootd else "in dist."
        print(f"  {label:32s} {'yes' if d.is_ootd else 'no':>6s} {d.score:7.3f} {d.info['p_value']:8.3f} {rule:>10s}  "
              f"{str(belief):24s} {elapsed:5.2f}s")
        if gif and do == {"gravity_x": 10.0}:
            from galilai_detect.render import render_detection
            print(f"    (experiment in the belief set and the test env written to {render_detection(detector, test_env, d, gif)})")
    print(f"\n  score: the {cal.statistic} statistic (higher = more OOTD); OOTD when its p-value among the probes is "
          f"at most alpha = {detector.alpha}.\n  paper rule: the paper's verdict, OOTD when its second search leaves "
          "the test env alone in its cluster (GalilAIDetector(verdict='paper'), no stated false-alarm rate).")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--gif", default=None, help="render the gravity_x experiment to this GIF (needs MUJOCO_GL=egl without a display)")
    args = parser.parse_args()
    interventions(args.seed)
    detection(args.seed, args.gif)


if __name__ == "__main__":
    main()
