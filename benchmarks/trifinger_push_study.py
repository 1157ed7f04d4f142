"""Can closed-loop pushes see TriFinger's block mass where open-loop torques cannot?

The block-mass pane (block mass unseen, nominal 0.5 kg; block size seen over 0.047-0.087 m) stays
undetected at heavy blocks: under open-loop torque plans the fingers touch the cube only by
chance, and how often depends steeply on its size (``trifinger_mass_study.py``). This study runs
experiments of other kinds on the MuJoCo engine, beside the open-loop ones, on the same envs
(``--kinds``):

* ``push``: force-controlled pushes (:class:`~galilai_envs.trifinger_pushes.TriFingerPushes`, run
  by the MuJoCo backend's ``rollout_closed_loop``). A plan is ``--pushes`` pushes, each a
  direction, a force (0.2-1.2 N) and a height; the finger behind the cube goes behind its
  *observed* centre, comes down, then pushes with the set force through a damper: once it meets
  the cube, both slide at the speed where ``force - kd v`` equals the cube's friction
  ``mu m g``, whatever the cube's size.
* ``closed``: every fingertip driven to random targets around the cube's observed centre
  (``--reach``) by a spring-damper (:class:`RandomTargets`): closed loop, but not a push.
* ``open``: the detector's experiments today (random piecewise-constant torques, 6 x 33 steps).

Both controllers compute joint torques through the Jacobian of a *nominal* copy of the robot fed
the observed joint angles (and compensate the fingers' weight at nominal gravity), clipped to the
motors' 0.36 N m: they read what the robot observes, never the env's model or factors.

Envs: 9 training envs (0.5 kg, the pane's training sizes), ``--probes`` in-distribution probes and
``--held-out`` in-distribution test envs (0.5 kg, sizes drawn over the range, from separate
streams) and 15 shifted envs (0.3, 0.4, 0.6, 0.7, 0.9 kg at 50, 65 and 80 mm). Printed per kind,
as ``trifinger_mass_study.py`` prints it: how far the cube moves; per mass, how many single plans
separate it at every size from every probe (an upper bound on what a search could find); which
held-out and shifted envs the mean / interquartile mean / median of 40 views' departures flag
above the probes' largest (a rank threshold at 1 / (probes + 1)).

    python benchmarks/trifinger_push_study.py --plans 40 --probes 24 --held-out 24 --kinds push open --seed 1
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
from galilai_envs.trifinger_factors import MAX_TORQUE
from galilai_envs.trifinger_mujoco import CUBE
from galilai_envs.trifinger_pushes import PUSH_HIGH, PUSH_LOW, TriFingerPushes

TRAIN_SIZES = (0.047, 0.052, 0.057, 0.062, 0.067, 0.072, 0.077, 0.082, 0.087)
TEST_MASSES = (0.3, 0.4, 0.6, 0.7, 0.9)
TEST_SIZES = (0.05, 0.065, 0.08)
CUBE_XY = slice(9, 11)  # the cube's position in the recorded state (qpos, then qvel)
N_JOINTS = 9


class RandomTargets:
    """The ``closed`` kind: every fingertip driven to a target around the cube's observed centre
    (``[-1, 1]^3`` scaled by ``reach``) by a spring-damper, through the nominal robot's Jacobians
    (:class:`~galilai_envs.trifinger_pushes.TriFingerPushes`'s), clipped to the motors."""

    def __init__(self, reach: np.ndarray, kp: float, kd: float) -> None:
        self.nominal = TriFingerPushes(kp, kd)
        self.reach = reach

    def policy(self, nq: int, cube_q: int):  # noqa: ANN201 - a ClosedLoopPolicy
        p = self.nominal

        def act(frames: np.ndarray, params: np.ndarray, step: int) -> np.ndarray:
            tips, jacs, _ = p.kinematics(frames[:, :N_JOINTS])  # no weight compensation in this kind
            targets = frames[:, None, cube_q:cube_q + 3] + self.reach * params.reshape(len(params), 3, 3)
            velocity = np.einsum("nfij,nj->nfi", jacs, frames[:, nq:nq + N_JOINTS])
            torque = np.einsum("nfij,nfi->nj", jacs, p.kp * (targets - tips) - p.kd * velocity)
            return np.clip(torque / MAX_TORQUE, -1.0, 1.0)

        return act


def rollouts(kind: str, plans: np.ndarray, hold: int, specs: list[tuple[float, float]], args: argparse.Namespace) -> np.ndarray:
    """``(plans, envs, frames, nq + nv)`` of one kind's experiments, NaN where a rollout diverged."""
    envs = [gym.make("GalilAI/TriFingerPush-v0", engine="mujoco", do={"block_mass": m, "block_size": s})
            for m, s in specs]
    copies = [MujocoBackend.copy_env(env) for env in envs]
    model = copies[0].model
    cube_q = int(model.joint(CUBE).qposadr[0])
    out = []
    with MujocoBackend(copies, args.workers) as backend:
        for i in range(0, len(plans), 10):
            batch = expand_plan(plans[i:i + 10], hold)
            if kind == "open":
                traj = backend.rollout(batch)
            elif kind == "push":
                traj = backend.rollout_closed_loop(TriFingerPushes(args.kp, args.kd).mujoco_policy(model, hold), batch)
            else:
                traj = backend.rollout_closed_loop(
                    RandomTargets(np.asarray(args.reach), args.kp, args.kd).policy(model.nq, cube_q), batch)
            out.append(np.where(traj.valid[..., None, None], traj.obs, np.nan))
    return np.concatenate(out)


def report(kind: str, obs: np.ndarray, tests: list[tuple[float, float]], n_train: int, n_probe: int,
           n_held: int) -> np.ndarray:
    """``obs``: ``(plans, envs, frames, dim)`` over the training envs, the probes, then ``tests``
    (the ``n_held`` held-out in-distribution envs first, then the shifted ones)."""
    stable = np.isfinite(obs).all(axis=(1, 2, 3))
    obs = obs[stable]
    xy = obs[..., CUBE_XY]
    moved = np.linalg.norm(xy - xy[:, :, :1], axis=-1).max(axis=-1) * 1000  # mm, (plans, envs)
    print(f"\n== {kind}: {len(obs)} plans ==\nthe cube's largest displacement, median over plans (mm)")
    print("  training envs (0.5 kg) by size: " + ", ".join(
        f"{s * 1000:.0f} mm {v:.1f}" for s, v in zip(TRAIN_SIZES, np.median(moved[:, :n_train], axis=0))))
    shifted = tests[n_held:]
    for (m, s), v in zip(shifted, np.median(moved[:, n_train + n_probe + n_held:], axis=0), strict=True):
        print(f"  {m:.1f} kg at {s * 1000:.0f} mm: {v:.1f}")
    dep = np.array([[departure(o[:n_train], o[j]) for j in range(n_train, o.shape[0])] for o in obs])
    probe, held, test = dep[:, :n_probe], dep[:, n_probe:n_probe + n_held], dep[:, n_probe + n_held:]
    tspecs = np.array(shifted)
    print("single plans that separate a mass at every size from every probe (and the held-out envs they flag)")
    margin = test - probe.max(axis=1, keepdims=True)
    for m in TEST_MASSES:
        worst = margin[:, np.isclose(tspecs[:, 0], m)].min(axis=1)
        good = worst > 0
        false = int((held[good] > probe[good].max(axis=1, keepdims=True)).sum())
        print(f"  {m:.1f} kg: {int(good.sum())} of {len(obs)} plans, best margin {worst.max():.2f}; "
              f"held-out in-distribution envs above every probe under them: {false}/{int(good.sum()) * n_held}")
    views = np.arange(min(40, len(obs)))
    print(f"{len(views)} views reduced; flagged above every one of {n_probe} probes "
          f"(held-out in distribution: {n_held} envs at 0.5 kg; shifted: {len(shifted)})")
    for name, reduce in (("mean", np.mean), ("interquartile mean", interquartile_mean), ("median", np.median)):
        stat = np.array([reduce(dep[views, j]) for j in range(dep.shape[1])])
        top = stat[:n_probe].max()
        false = int((stat[n_probe:n_probe + n_held] > top).sum())
        flagged = [f"{m:.1f}/{s * 1000:.0f}" for (m, s), v in zip(shifted, stat[n_probe + n_held:], strict=True)
                   if v > top]
        print(f"  {name}: in distribution {false}/{n_held}, shifted {len(flagged)}/{len(shifted)}: {' '.join(flagged)}")
    return dep


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plans", type=int, default=40)
    parser.add_argument("--pieces", type=int, default=6, help="actions per plan (the paper: 6)")
    parser.add_argument("--hold", type=int, default=33, help="control steps each action is held (the paper: 33)")
    parser.add_argument("--probes", type=int, default=12, help="in-distribution probes: the threshold")
    parser.add_argument("--held-out", type=int, default=12, help="in-distribution test envs (0.5 kg)")
    parser.add_argument("--reach", type=float, nargs=3, default=(0.06, 0.06, 0.03),
                        help="the targets' half-range around the cube's centre (m): x, y, z")
    parser.add_argument("--kp", type=float, default=300.0, help="fingertip stiffness (N/m)")
    parser.add_argument("--kd", type=float, default=5.0, help="fingertip damping (N s/m)")
    parser.add_argument("--kinds", nargs="+", default=["push", "open"], choices=["push", "closed", "open"])
    parser.add_argument("--workers", type=int, default=2, help="mujoco.rollout threads")
    parser.add_argument("--pushes", type=int, default=2, help="pushes per push plan")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--save", default=None, help="also save each kind's departures to SAVE-<kind>.npz")
    args = parser.parse_args()
    # one stream each: the probes, the held-out envs and the plans do not move when another count changes
    sizes, held, rng = (np.random.default_rng([args.seed, k]) for k in range(3))
    probe_sizes = [round(float(v), 4) for v in sizes.uniform(TRAIN_SIZES[0], TRAIN_SIZES[-1], args.probes)]
    held_sizes = [round(float(v), 4) for v in held.uniform(TRAIN_SIZES[0], TRAIN_SIZES[-1], args.held_out)]
    tests = [(0.5, s) for s in held_sizes] + [(m, s) for m in TEST_MASSES for s in TEST_SIZES]
    specs = [(0.5, s) for s in TRAIN_SIZES] + [(0.5, s) for s in probe_sizes] + tests
    open_plans = rng.uniform(-1.0, 1.0, size=(args.plans, args.pieces, N_JOINTS))
    push_plans = rng.uniform(PUSH_LOW, PUSH_HIGH, size=(args.plans, args.pushes, len(PUSH_LOW)))
    steps = args.pieces * args.hold // args.pushes  # frames per push: every kind runs as long
    for kind in args.kinds:
        t0 = time.perf_counter()
        if kind == "push":
            obs = rollouts(kind, push_plans, steps, specs, args)
        else:
            obs = rollouts(kind, open_plans, args.hold, specs, args)
        print(f"\n{kind}: {args.plans} plans x {len(specs)} envs ({args.pieces * args.hold} steps) in "
              f"{time.perf_counter() - t0:.0f}s on {args.workers} threads; load average "
              f"{tuple(round(x, 2) for x in os.getloadavg())}")
        dep = report(kind, obs, tests, len(TRAIN_SIZES), args.probes, args.held_out)
        if args.save:  # departures (plans, envs after the training ones) and those envs' (mass, size)
            np.savez(f"{args.save}-{kind}.npz", departures=dep, specs=np.array(specs[len(TRAIN_SIZES):]),
                     n_probe=args.probes, n_held=args.held_out)


if __name__ == "__main__":
    main()
