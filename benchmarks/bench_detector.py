"""Speed of the GalilAI detector on Hopper, measured side by side in one run.

1. Backend throughput: env steps/s of ``MujocoBackend.rollout`` against a bare ``mujoco.rollout``
   call on the same models, initial states and controls (one CEM iteration of the paper:
   20 plans x 10 envs x 60 frames), on Hopper or on every env ``--env`` names (``--env all``:
   every GalilAI MuJoCo robot), ten masses 0.2-2.0 of each.
2. One full paper-protocol fit and detection (9 training masses, 20 x 20 plans per search, the
   default belief set) on the MuJoCo backend against the same protocol on the Gymnasium step
   loop, the way the authors' code runs its experiments.
3. The share of the detection's wall time spent outside the physics (outside ``mujoco.rollout``).

    python benchmarks/bench_detector.py [--repeats 5] [--skip-step-loop]
    python benchmarks/bench_detector.py --env GalilAI/Humanoid-v0 --throughput-only --repeats 10
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym
import numpy as np
from _timing import load_average, time_fit_and_detect  # benchmarks/, the script's own directory
from mujoco import rollout as mj_rollout

import galilai_envs  # noqa: F401
from galilai_detect import GalilAIDetector
from galilai_detect.backends import MujocoBackend
from galilai_envs.robots import ROBOTS

HOPPER = "GalilAI/Hopper-v0"
#: every GalilAI MuJoCo robot (``--env all``)
ALL_ENVS = [HOPPER, "GalilAI/Walker2d-v0", "GalilAI/HalfCheetah-v0", *(r.env_id for r in ROBOTS.values())]


def make(env_id: str, **do: float) -> gym.Env:
    # No early termination where the env has it: both backends then simulate every frame of every experiment.
    try:
        return gym.make(env_id, do=do, terminate_when_unhealthy=False)
    except TypeError:  # a robot that never terminates early (HalfCheetah, Swimmer, ...) has no such argument
        return gym.make(env_id, do=do)


def hopper(**do: float) -> gym.Env:
    return make(HOPPER, **do)


def backend_throughput(repeats: int, env_id: str = HOPPER) -> float:
    """Prints and returns the backend's rate as a share of bare ``mujoco.rollout``'s on ``env_id``."""
    envs = [make(env_id, mass=float(m)) for m in np.linspace(0.2, 2.0, 10)]
    low, high = envs[0].action_space.low, envs[0].action_space.high
    actions = np.random.default_rng(0).uniform(low, high, (20, 60, len(low)))
    backend = MujocoBackend([MujocoBackend.copy_env(e) for e in envs])
    models, initial, control = backend.rollout_inputs(actions)
    nthread = os.cpu_count() or 1
    pool = mj_rollout.Rollout(nthread=nthread)
    datas = backend._datas
    env_steps = actions.shape[0] * len(envs) * actions.shape[1]
    ours, bare = [], []
    for _ in range(repeats):  # alternate so machine load affects both alike
        t = time.perf_counter()
        pool.rollout(models, datas, initial, control)
        bare.append(time.perf_counter() - t)
        t = time.perf_counter()
        backend.rollout(actions)
        ours.append(time.perf_counter() - t)
    pool.close()
    backend.close()
    b, o = min(bare), min(ours)
    print(f"1. backend on {env_id}, one paper CEM iteration ({env_steps} env steps, {nthread} threads, "
          f"best of {repeats}; {load_average()})")
    print(f"   bare mujoco.rollout   {b * 1e3:8.1f} ms  {env_steps / b:10,.0f} env steps/s")
    print(f"   MujocoBackend.rollout {o * 1e3:8.1f} ms  {env_steps / o:10,.0f} env steps/s   ratio {b / o:.3f}x of bare")
    return b / o


def protocol(backend: str, train: list[gym.Env], test: gym.Env) -> tuple[float, float, float, object]:
    det = GalilAIDetector(backend=backend, progress=False, verdict="paper")  # the speed of one fit and detection
    r = time_fit_and_detect(det, train, test)
    return r.fit, r.detect, r.detect_physics, r.detection


def full_protocol(skip_step_loop: bool) -> None:
    train = [hopper(mass=float(m)) for m in np.linspace(0.2, 2.0, 9)]
    test = hopper(gravity_x=10.0)
    fit_mj, det_mj, physics, d_mj = protocol("mujoco", train, test)
    print("2. full paper protocol on Hopper (fit: 9 envs; detect: belief set of 3 + test; 20 x 20 plans each)")
    print(f"   MujocoBackend  fit {fit_mj:7.2f} s   detect {det_mj:7.2f} s   verdict ootd={d_mj.is_ootd} score={d_mj.score:.3f}")
    if not skip_step_loop:
        fit_sl, det_sl, _, d_sl = protocol("step_loop", train, test)
        print(f"   step loop      fit {fit_sl:7.2f} s   detect {det_sl:7.2f} s   verdict ootd={d_sl.is_ootd} score={d_sl.score:.3f}")
        print(f"   speed-up       fit {fit_sl / fit_mj:7.2f} x   detect {det_sl / det_mj:7.2f} x   "
              f"fit+detect {(fit_sl + det_sl) / (fit_mj + det_mj):.2f} x")
    print("3. share of the MuJoCo detection's wall time outside the physics")
    print(f"   {det_mj - physics:.3f} s of {det_mj:.3f} s = {100 * (det_mj - physics) / det_mj:.1f}% outside mujoco.rollout")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--skip-step-loop", action="store_true", help="skip the slow step-loop protocol run")
    parser.add_argument("--env", nargs="+", default=[HOPPER], help="env ids of part 1, or 'all' (default: Hopper)")
    parser.add_argument("--throughput-only", action="store_true", help="only part 1 (parts 2-3 are Hopper's)")
    args = parser.parse_args()
    print(f"[{load_average()}]")
    for env_id in ALL_ENVS if args.env == ["all"] else args.env:
        backend_throughput(args.repeats, env_id)
    if not args.throughput_only:
        full_protocol(args.skip_step_loop)
    print(f"[{load_average()}]")


if __name__ == "__main__":
    main()
