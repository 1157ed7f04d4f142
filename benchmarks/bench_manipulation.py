"""Steps per second of the manipulation envs, next to the raw simulator and the base env.

* ``GalilAI/TriFingerPush-v0``: env steps/s (each is ``action_repeat`` = 10 physics steps), the
  same in physics steps/s, and pybullet's bare ``stepSimulation`` on the very same scene (the
  env's own client) with the same torques sent each physics step, at nominal damping and at zero
  damping (where the env adds no damping computation);
* ``GalilAI/FetchPush-v0`` next to gymnasium-robotics' FetchPush (``FetchPush-v4`` where it builds,
  on mujoco 3; on mujoco 4 the same class with only the joint-type fix).

Every figure is the best of ``--rounds`` alternating rounds in one process (the least disturbed
by the rest of the machine); the same pre-drawn actions everywhere.

    python benchmarks/bench_manipulation.py [--steps 2000] [--rounds 3]
"""

from __future__ import annotations

import argparse
import copy
import time
import warnings

import gymnasium as gym
import mujoco
import numpy as np
import pybullet as pb
from _timing import env_steps_per_second  # benchmarks/, the script's own directory

import galilai_envs  # noqa: F401  (registers the ids)
from galilai_envs.trifinger import MAX_TORQUE

warnings.filterwarnings("ignore", category=UserWarning)


def raw_bullet_steps_per_second(env, actions: np.ndarray) -> float:
    """Bare stepSimulation on the env's scene: the same torques, no damping, no sensing."""
    env.reset(seed=0)
    cid, robot, joints = env.client_id, env._robot, env._joints
    torques = (actions.astype(np.float64) * MAX_TORQUE).tolist()
    start = time.perf_counter()
    for torque in torques:
        for _ in range(env.action_repeat):
            pb.setJointMotorControlArray(robot, joints, pb.TORQUE_CONTROL, forces=torque, physicsClientId=cid)
            pb.stepSimulation(physicsClientId=cid)
    return len(torques) * env.action_repeat / (time.perf_counter() - start)


def fetch_base() -> gym.Env:
    import gymnasium_robotics
    gym.register_envs(gymnasium_robotics)
    try:
        return gym.make("FetchPush-v4")
    except AssertionError:  # gymnasium-robotics 1.4.2 on mujoco 4
        from gymnasium_robotics.envs.fetch.push import MujocoFetchPushEnv

        from galilai_envs.fetch import FetchMujoco4CompatMixin

        class FetchPushCompat(FetchMujoco4CompatMixin, MujocoFetchPushEnv):
            pass
        return gym.wrappers.TimeLimit(FetchPushCompat(), 50)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(f"mujoco {mujoco.__version__}, pybullet API {pb.getAPIVersion()}")

    # TriFinger
    tri = gym.make("GalilAI/TriFingerPush-v0")
    undamped = gym.make("GalilAI/TriFingerPush-v0", do={"damping": 0.0})
    acts = rng.uniform(-1, 1, size=(args.steps, 9)).astype(np.float32)
    best = {"env": 0.0, "env0": 0.0, "raw": 0.0}
    for _ in range(args.rounds):
        best["raw"] = max(best["raw"], raw_bullet_steps_per_second(tri.unwrapped, acts))
        best["env"] = max(best["env"], env_steps_per_second(tri, acts))
        best["env0"] = max(best["env0"], env_steps_per_second(undamped, acts))
    repeat = tri.unwrapped.action_repeat
    print(f"\n{'GalilAI/TriFingerPush-v0':34s} {'env steps/s':>12s} {'physics steps/s':>16s} {'/ raw':>7s}")
    print(f"{'  env, damping 0.5 (nominal)':34s} {best['env']:12,.0f} {best['env'] * repeat:16,.0f} "
          f"{best['env'] * repeat / best['raw']:7.2f}")
    print(f"{'  env, damping 0':34s} {best['env0']:12,.0f} {best['env0'] * repeat:16,.0f} "
          f"{best['env0'] * repeat / best['raw']:7.2f}")
    print(f"{'  raw pybullet stepSimulation':34s} {best['raw'] / repeat:12,.0f} {best['raw']:16,.0f} {1.0:7.2f}")
    env = tri.unwrapped
    start = time.perf_counter()
    for i in range(20):
        env.reset(options={"do": {"block_size": 0.05 + i % 5 / 100}})
    resets = 20 / (time.perf_counter() - start)
    start = time.perf_counter()
    for _ in range(5):
        copy.deepcopy(env).close()
    print(f"  do-resets/s (with a cube rebuild) {resets:,.0f}; deepcopy (fresh client, state restored) "
          f"{(time.perf_counter() - start) / 5 * 1000:.0f} ms")

    # FetchPush
    ours, base = gym.make("GalilAI/FetchPush-v0"), fetch_base()
    acts = rng.uniform(-1, 1, size=(args.steps, 4)).astype(np.float32)
    best_ours = best_base = 0.0
    for _ in range(args.rounds):
        best_base = max(best_base, env_steps_per_second(base, acts))
        best_ours = max(best_ours, env_steps_per_second(ours, acts))
    print(f"\n{'GalilAI/FetchPush-v0':34s} {'ours steps/s':>12s} {'base steps/s':>16s} {'ours/base':>10s}")
    print(f"{'  vs ' + base.spec.id if base.spec else '  vs FetchPush (mujoco 4 fix only)':34s} "
          f"{best_ours:12,.0f} {best_base:16,.0f} {best_ours / best_base:10.3f}")


if __name__ == "__main__":
    main()
