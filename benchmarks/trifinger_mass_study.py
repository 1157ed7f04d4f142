"""Why TriFinger's block mass hides behind its block size: what open-loop experiments can show.

The block-mass pane (block mass unseen, nominal 0.5 kg; block size seen over 0.047-0.087 m) is
detected at about a quarter of its cells on both engines. This study asks whether any experiment
of the detector's kind (open-loop joint torques, piecewise constant) could do better, on the MuJoCo
engine: it rolls out ``--plans`` random plans (and, if asked, plans that hold one torque throughout)
in 9 training envs (0.5 kg, the pane's training sizes), ``--probes`` in-distribution probes (0.5 kg,
sizes drawn over the range) and 15 shifted envs (0.3, 0.4, 0.6, 0.7, 0.9 kg at sizes 0.05, 0.065,
0.08 m), and prints

* how far the cube moves (its largest horizontal displacement, the median over plans): the signal
  a mass change can give, and how it varies with the block size;
* per shifted mass, how many single plans separate it at every size from every probe (its
  departure above the probes' largest under the same plan), and the best margin: an upper bound on
  what a search for one experiment could find, chosen with the answer known;
* which shifted envs each reduction over 40 random views (mean, interquartile mean, median of the
  departures) flags above the probes' largest value.

    python benchmarks/trifinger_mass_study.py --plans 200 --const 60
    python benchmarks/trifinger_mass_study.py --plans 200 --pieces 24 --hold 8
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym
import numpy as np

import galilai_envs  # noqa: F401
from galilai_detect.backends import MujocoBackend
from galilai_detect.galilai.planner import expand_plan
from galilai_detect.galilai.statistics import interquartile_mean
from galilai_detect.galilai.verification import departure

TRAIN_SIZES = (0.047, 0.052, 0.057, 0.062, 0.067, 0.072, 0.077, 0.082, 0.087)
TEST_MASSES = (0.3, 0.4, 0.6, 0.7, 0.9)
TEST_SIZES = (0.05, 0.065, 0.08)
CUBE_XY = slice(9, 11)  # the cube's position in the MuJoCo backend's observation (qpos, then qvel)


def rollouts(plans: np.ndarray, hold: int, specs: list[tuple[float, float]], workers: int) -> np.ndarray:
    envs = [gym.make("GalilAI/TriFingerPush-v0", engine="mujoco", do={"block_mass": m, "block_size": s})
            for m, s in specs]
    for env in envs:
        env.reset(seed=0)
    with MujocoBackend([MujocoBackend.copy_env(env) for env in envs], workers) as backend:
        out = []
        for i in range(0, len(plans), 20):
            traj = backend.rollout(expand_plan(plans[i:i + 20], hold))
            out.append(np.where(traj.valid[..., None, None], traj.obs, np.nan))
    return np.concatenate(out)  # (plans, envs, frames, obs_dim)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plans", type=int, default=200, help="random plans")
    parser.add_argument("--const", type=int, default=0, help="plans holding one random torque throughout")
    parser.add_argument("--pieces", type=int, default=6, help="actions per plan (the paper: 6)")
    parser.add_argument("--hold", type=int, default=33, help="frames each action is held (the paper: 33)")
    parser.add_argument("--probes", type=int, default=12)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    probe_sizes = [round(float(v), 4) for v in rng.uniform(TRAIN_SIZES[0], TRAIN_SIZES[-1], args.probes)]
    tests = [(m, s) for m in TEST_MASSES for s in TEST_SIZES]
    specs = [(0.5, s) for s in TRAIN_SIZES] + [(0.5, s) for s in probe_sizes] + tests
    dim = 9  # the fingers' joints
    low, high = -np.ones(dim), np.ones(dim)
    random_plans = rng.uniform(low, high, size=(args.plans, args.pieces, dim))
    const_plans = np.repeat(rng.uniform(low, high, size=(args.const, 1, dim)), args.pieces, axis=1)
    plans = np.concatenate([random_plans, const_plans])
    kinds = np.array(["random"] * args.plans + ["constant"] * args.const)
    t0 = time.perf_counter()
    obs = rollouts(plans, args.hold, specs, args.workers)
    print(f"{len(plans)} plans x {len(specs)} envs ({args.pieces} x {args.hold} frames) rolled out in "
          f"{time.perf_counter() - t0:.0f}s; load average {tuple(round(x, 2) for x in os.getloadavg())}")
    stable = np.isfinite(obs).all(axis=(1, 2, 3))
    obs, kinds = obs[stable], kinds[stable]
    n_train, n_probe = len(TRAIN_SIZES), args.probes
    xy = obs[..., CUBE_XY]
    moved = np.linalg.norm(xy - xy[:, :, :1], axis=-1).max(axis=-1) * 1000  # mm, (plans, envs)
    print("\nthe cube's largest displacement, median over plans (mm)")
    print("  training envs (0.5 kg) by size: " + ", ".join(f"{s * 1000:.0f} mm {v:.1f}" for s, v in
                                                           zip(TRAIN_SIZES, np.median(moved[:, :n_train], axis=0))))
    for (m, s), v in zip(tests, np.median(moved[:, n_train + n_probe:], axis=0), strict=True):
        print(f"  {m:.1f} kg at {s * 1000:.0f} mm: {v:.1f}")
    dep = np.array([[departure(o[:n_train], o[j]) for j in range(n_train, len(specs))] for o in obs])
    probe, test = dep[:, :n_probe], dep[:, n_probe:]
    tspecs = np.array(tests)
    for kind in dict.fromkeys(kinds):
        mine = kinds == kind
        print(f"\n{kind} plans ({mine.sum()}): single plans that separate a mass at every size from every probe")
        margin = test[mine] - probe[mine].max(axis=1, keepdims=True)
        for m in TEST_MASSES:
            worst = margin[:, np.isclose(tspecs[:, 0], m)].min(axis=1)
            print(f"  {m:.1f} kg: {int((worst > 0).sum())} of {mine.sum()} plans, best margin {worst.max():.2f}")
        views = np.flatnonzero(mine)[:40]
        for name, reduce in (("mean", np.mean), ("interquartile mean", interquartile_mean), ("median", np.median)):
            stat = np.array([reduce(dep[views, j]) for j in range(dep.shape[1])])
            flagged = [f"{m:.1f}/{s * 1000:.0f}" for (m, s), v in zip(tests, stat[n_probe:], strict=True)
                       if v > stat[:n_probe].max()]
            print(f"  {len(views)} views, {name}: {len(flagged)}/15 flagged above every probe: {' '.join(flagged)}")


if __name__ == "__main__":
    main()
