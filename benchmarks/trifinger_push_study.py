"""Can closed-loop pushes see TriFinger's block mass where open-loop torques cannot?

The block-mass pane (block mass unseen, nominal 0.5 kg; block size seen over 0.047-0.087 m) stays
undetected at heavy blocks: under open-loop torque plans the fingers touch the cube only by
chance, and how often depends steeply on its size (``trifinger_mass_study.py``). This study runs
experiments of other kinds on the MuJoCo engine, beside the open-loop ones, on the same envs
(``--kinds``):

* ``push``: force-controlled pushes (:class:`ForcePush`). A plan is ``--pushes`` pushes, each a
  direction, a force (``--force``, N) and a height; the finger behind the cube goes behind its
  *observed* centre, comes down, then pushes with the set force through a damper: once it meets
  the cube, both slide at the speed where ``force - kd v`` equals the cube's friction
  ``mu m g``, whatever the cube's size.
* ``closed``: every fingertip driven to random targets around the cube's observed centre
  (``--reach``) by a spring-damper (:class:`PushController`): closed loop, but not a push.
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
import mujoco
import numpy as np

import galilai_envs  # noqa: F401
from galilai_detect.galilai.statistics import interquartile_mean
from galilai_detect.galilai.verification import departure
from galilai_envs.mujoco_env import EXPERIMENT_KEYFRAME
from galilai_envs.trifinger_factors import MAX_TORQUE
from galilai_envs.trifinger_mujoco import CUBE, build_trifinger_model

TRAIN_SIZES = (0.047, 0.052, 0.057, 0.062, 0.067, 0.072, 0.077, 0.082, 0.087)
TEST_MASSES = (0.3, 0.4, 0.6, 0.7, 0.9)
TEST_SIZES = (0.05, 0.065, 0.08)
CUBE_XY = slice(9, 11)  # the cube's position in the recorded state (qpos, then qvel)
N_JOINTS = 9


class PushController:
    """Joint torques (as motor fractions) that drive each fingertip to a target near the cube.

    Built on a nominal model of the robot: it reads the observed joint angles, velocities and cube
    position only, never the env's model, so a copy's factors reach it only through what it sees.
    """

    def __init__(self, reach: np.ndarray, kp: float, kd: float) -> None:
        self.model = build_trifinger_model()
        self.data = mujoco.MjData(self.model)
        self.reach, self.kp, self.kd = reach, kp, kd
        # the fingertips: the small end geom of each lower link (the URDF's tip link, fused into it)
        lower = [self.model.body(f"finger_lower_link_{a}").id for a in (0, 120, 240)]
        self.tips = [min((g for g in range(self.model.ngeom) if self.model.geom_bodyid[g] == b),
                         key=lambda g: self.model.geom_pos[g, 2]) for b in lower]  # lowest: the tip
        self.cube = int(self.model.joint(CUBE).qposadr[0])
        self._jac = np.zeros((3, self.model.nv))

    def __call__(self, qpos: np.ndarray, qvel: np.ndarray, action: np.ndarray) -> np.ndarray:
        d, m = self.data, self.model
        d.qpos[:N_JOINTS], d.qvel[:N_JOINTS] = qpos[:N_JOINTS], qvel[:N_JOINTS]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        cube = qpos[self.cube:self.cube + 3]
        torque = np.zeros(N_JOINTS)
        for i, g in enumerate(self.tips):
            tip = d.geom_xpos[g]
            mujoco.mj_jacGeom(m, d, self._jac, None, g)
            jac = self._jac[:, :N_JOINTS]
            target = cube + self.reach * action[3 * i:3 * i + 3]
            force = self.kp * (target - tip) - self.kd * (jac @ qvel[:N_JOINTS])
            torque += jac.T @ force
        return np.clip(torque / MAX_TORQUE, -1.0, 1.0)


class ForcePush(PushController):
    """A force-controlled push: one finger moves behind the cube (its observed centre), comes down
    to a height, then pushes along a direction with a set force; the other fingers hold still.

    Along the push the fingertip feels ``force - kd v``: once it meets the cube, the two slide at
    the speed where that equals the cube's friction ``mu m g`` (a steady speed of
    ``(force - mu m g) / kd``), whatever the cube's size. Across the push and in height, a spring
    keeps the fingertip on the line through the cube's centre. A plan is ``(pushes, 3)``: the
    direction (rad), the force (N), the height above the table (m); each push lasts ``steps``
    control steps: a quarter to get behind the cube, a quarter to come down, half to push.
    """

    #: the fingertips' angles about the arena centre at rest (0, 120, 240 degree fingers)
    REST_ANGLE = np.radians([33.0, -87.0, 153.0])
    BEHIND = 0.075  # m from the cube's centre: clear of the largest cube (43.5 mm half-edge + tip)

    def __init__(self, kp: float, kd: float) -> None:
        super().__init__(np.zeros(3), kp, kd)
        mujoco.mj_resetDataKeyframe(self.model, self.data, self.model.key(EXPERIMENT_KEYFRAME).id)
        mujoco.mj_forward(self.model, self.data)
        self.rest = np.array([self.data.geom_xpos[g] for g in self.tips])
        self._bias = np.zeros(self.model.nv)

    def torque(self, qpos: np.ndarray, qvel: np.ndarray, push: np.ndarray, phase: float) -> np.ndarray:
        d, m = self.data, self.model
        d.qpos[:N_JOINTS], d.qvel[:N_JOINTS] = qpos[:N_JOINTS], qvel[:N_JOINTS]
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        cube = qpos[self.cube:self.cube + 3]
        angle, force, height = push
        u = np.array([np.cos(angle), np.sin(angle), 0.0])
        pusher = int(np.argmin(np.abs(np.angle(np.exp(1j * (self.REST_ANGLE - angle - np.pi))))))
        torque = np.zeros(N_JOINTS)
        for i, g in enumerate(self.tips):
            tip = d.geom_xpos[g]
            mujoco.mj_jacGeom(m, d, self._jac, None, g)
            jac = self._jac[:, :N_JOINTS]
            velocity = jac @ qvel[:N_JOINTS]
            if i != pusher:
                f = self.kp * (self.rest[i] - tip) - self.kd * velocity
            else:
                behind = cube - self.BEHIND * u
                if phase < 0.25:
                    target = np.array([behind[0], behind[1], self.rest[i, 2]])
                elif phase < 0.5:
                    target = np.array([behind[0], behind[1], height])
                else:
                    target = None
                if target is not None:
                    f = self.kp * (target - tip) - self.kd * velocity
                else:
                    off = tip - cube
                    off[2] = tip[2] - height
                    across = off - (off @ u) * u  # the error off the push line, and in height
                    f = force * u - self.kp * across - self.kd * velocity
            torque += jac.T @ f
        # the fingers' own weight at nominal gravity (from the observed angles, at rest): without it,
        # the arm's load adds to the push a force that depends on where the finger stands
        d.qvel[:] = 0.0
        mujoco.mj_rne(m, d, 0, self._bias)
        return np.clip((torque + self._bias[:N_JOINTS]) / MAX_TORQUE, -1.0, 1.0)


def run_push(model: mujoco.MjModel, plan: np.ndarray, steps: int, frame_skip: int, controller: ForcePush) -> np.ndarray:
    """One push experiment (``plan``: ``(pushes, 3)``) from the keyframe: ``(pushes * steps, nq + nv)``."""
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key(EXPERIMENT_KEYFRAME).id)
    mujoco.mj_forward(model, data)
    out = np.empty((len(plan) * steps, model.nq + model.nv))
    k = 0
    for push in plan:
        for t in range(steps):
            data.ctrl[:] = controller.torque(data.qpos, data.qvel, push, t / steps)
            mujoco.mj_step(model, data, nstep=frame_skip)
            out[k] = np.concatenate([data.qpos, data.qvel])
            k += 1
    return out


def make_models(specs: list[tuple[float, float]]) -> list[mujoco.MjModel]:
    models = []
    for m, s in specs:
        env = gym.make("GalilAI/TriFingerPush-v0", engine="mujoco", do={"block_mass": m, "block_size": s})
        models.append(env.unwrapped.model)
    return models


def run(model: mujoco.MjModel, plan: np.ndarray, hold: int, frame_skip: int,
        controller: PushController | None) -> np.ndarray:
    """One experiment in one env from its keyframe: ``(frames, nq + nv)`` states after each step."""
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key(EXPERIMENT_KEYFRAME).id)
    mujoco.mj_forward(model, data)
    out = np.empty((len(plan) * hold, model.nq + model.nv))
    k = 0
    for action in plan:
        for _ in range(hold):
            data.ctrl[:] = action if controller is None else controller(data.qpos, data.qvel, action)
            mujoco.mj_step(model, data, nstep=frame_skip)
            out[k] = np.concatenate([data.qpos, data.qvel])
            k += 1
    return out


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
    parser.add_argument("--force", type=float, nargs=2, default=(0.2, 1.2), help="push force range (N)")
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
    models = make_models(specs)
    frame_skip = gym.make("GalilAI/TriFingerPush-v0", engine="mujoco").unwrapped.frame_skip
    plans = rng.uniform(-1.0, 1.0, size=(args.plans, args.pieces, N_JOINTS))
    controller = PushController(np.tile(np.asarray(args.reach), 1), args.kp, args.kd)
    pusher = ForcePush(args.kp, args.kd)
    push_plans = np.stack([rng.uniform(-np.pi, np.pi, (args.plans, args.pushes)),
                           rng.uniform(*args.force, (args.plans, args.pushes)),
                           rng.uniform(0.012, 0.03, (args.plans, args.pushes))], axis=-1)
    steps = args.pieces * args.hold // args.pushes
    for kind in args.kinds:
        t0 = time.perf_counter()
        if kind == "push":
            obs = np.array([[run_push(m, p, steps, frame_skip, pusher) for m in models] for p in push_plans])
        else:
            ctrl = controller if kind == "closed" else None
            obs = np.array([[run(m, p, args.hold, frame_skip, ctrl) for m in models] for p in plans])
        print(f"\n{kind}: {len(plans)} plans x {len(specs)} envs ({args.pieces} x {args.hold} steps) in "
              f"{time.perf_counter() - t0:.0f}s; load average {tuple(round(x, 2) for x in os.getloadavg())}")
        dep = report(kind, obs, tests, len(TRAIN_SIZES), args.probes, args.held_out)
        if args.save:  # departures (plans, envs after the training ones) and those envs' (mass, size)
            np.savez(f"{args.save}-{kind}.npz", departures=dep, specs=np.array(specs[len(TRAIN_SIZES):]),
                     n_probe=args.probes, n_held=args.held_out)


if __name__ == "__main__":
    main()
