"""TriFinger experiments on both engines, measured side by side in one run on the same cores.

1. Experiments/s: one batch of the paper's CausalWorld experiments (6 actions held 33 frames each,
   198 frames of 10 physics steps) over training envs of nine block masses, on the pybullet
   engine's process pool and on the MuJoCo engine's ``mujoco.rollout`` backend, both with as many
   workers as there are cores; repeats alternate between the engines so that the machine's load
   weighs on both alike. The issue's target: MuJoCo >= 3x pybullet.
2. One GalilAI fit and detection on the MuJoCo engine (reduced search), and the share of its wall
   time spent outside the physics (outside ``mujoco.rollout``): the detector's own overhead.
3. Closed-loop pushes (two 99-frame pushes per experiment, the same 198 frames): experiments/s of
   ``mujoco-push`` and of ``pybullet-push`` with one worker and with one per core, beside each
   engine's open-loop experiments, alternated as in 1.

The load average is printed with the figures: quote ratios, not absolute numbers, taken on a
loaded machine.

    python benchmarks/bench_trifinger_engines.py [--quick] [--repeats 3] [--pushes-only]
"""

from __future__ import annotations

import argparse
import os
import time

import gymnasium as gym
import numpy as np
from _timing import load_average, time_fit_and_detect  # benchmarks/, the script's own directory

import galilai_envs  # noqa: F401
from galilai_detect import GalilAIDetector
from galilai_detect.backends import MujocoBackend, ProcessPoolBackend, PybulletPushBackend, TriFingerPushBackend
from galilai_detect.backends.push_backend import PUSH_FRAMES

TRI = "GalilAI/TriFingerPush-v0"
HOLD, ACTIONS = 33, 6  # the paper's CausalWorld protocol


def plans(n: int, seed: int = 0) -> np.ndarray:
    """``n`` piecewise-constant plans of the protocol: (n, 198, 9)."""
    coarse = np.random.default_rng(seed).uniform(-1, 1, (n, ACTIONS, 9))
    return np.repeat(coarse, HOLD, axis=1)


def experiments_per_second(n_plans: int, n_envs: int, repeats: int) -> None:
    masses = np.linspace(0.1, 0.9, n_envs)
    workers = os.cpu_count() or 1
    actions = plans(n_plans)
    backends = {}
    for engine, cls in (("pybullet", ProcessPoolBackend), ("mujoco", MujocoBackend)):
        envs = [gym.make(TRI, engine=engine, do={"block_mass": float(m)}) for m in masses]
        backends[engine] = cls([cls.copy_env(e) for e in envs], n_workers=workers)
        for e in envs:
            e.close()
        backends[engine].rollout(actions[:1])  # start the pool / threads outside the clock
    times: dict[str, list[float]] = {name: [] for name in backends}
    for _ in range(repeats):
        for name, backend in backends.items():
            t = time.perf_counter()
            traj = backend.rollout(actions)
            times[name].append(time.perf_counter() - t)
            assert traj.valid.all(), f"{name}: an unstable experiment"
    for backend in backends.values():
        backend.close()
    n = n_plans * n_envs
    print(f"1. experiments/s: {n_plans} plans x {n_envs} envs of {ACTIONS * HOLD} frames "
          f"({ACTIONS * HOLD * 10} physics steps each), {workers} workers, best of {repeats}")
    rate = {name: n / min(t) for name, t in times.items()}
    for name, t in times.items():
        print(f"   {name:9s} {min(t):7.2f} s   {rate[name]:8.1f} experiments/s   "
              f"{rate[name] * ACTIONS * HOLD * 10:10,.0f} physics steps/s")
    print(f"   mujoco / pybullet: {rate['mujoco'] / rate['pybullet']:.2f}x   [{load_average()}]")


def detector_share(n_plans: int, n_iterations: int, n_envs: int) -> None:
    train = [gym.make(TRI, engine="mujoco", do={"block_mass": float(m)}) for m in np.linspace(0.1, 0.9, n_envs)]
    test = gym.make(TRI, engine="mujoco", do={"damping": 1.5})
    det = GalilAIDetector(search={"n_plans": n_plans, "n_iterations": n_iterations}, progress=False, verdict="paper")
    r = time_fit_and_detect(det, train, test)
    fit, detect, detection = r.fit, r.detect, r.detection
    total, physics = fit + detect, r.fit_physics + r.detect_physics
    print(f"2. GalilAI on the MuJoCo engine ({n_envs} training masses, {n_plans} x {n_iterations} plans per search)")
    print(f"   fit {fit:6.2f} s   detect {detect:6.2f} s   verdict ootd={detection.is_ootd} score={detection.score:.3f}")
    print(f"   outside mujoco.rollout: fit {100 * (fit - r.fit_physics) / fit:.1f}%, "
          f"detect {100 * (detect - r.detect_physics) / detect:.1f}%, "
          f"together {total - physics:.2f} s of {total:.2f} s = {100 * (total - physics) / total:.1f}%   [{load_average()}]")


def push_experiments_per_second(n_plans: int, n_envs: int, repeats: int) -> None:
    sizes = np.linspace(0.047, 0.087, n_envs)
    workers = os.cpu_count() or 1
    rng = np.random.default_rng(0)
    runs = {  # name: (backend class, engine, workers)
        "pybullet open-loop": (ProcessPoolBackend, "pybullet", workers),
        "pybullet-push, 1 worker": (PybulletPushBackend, "pybullet", 1),
        f"pybullet-push, {workers} workers": (PybulletPushBackend, "pybullet", workers),
        "mujoco open-loop": (MujocoBackend, "mujoco", workers),
        "mujoco-push": (TriFingerPushBackend, "mujoco", workers),
    }
    backends, batches = {}, {}
    for name, (cls, engine, n) in runs.items():
        envs = [gym.make(TRI, engine=engine, do={"block_size": float(s)}) for s in sizes]
        backends[name] = cls([cls.copy_env(e) for e in envs], n_workers=n)
        for e in envs:
            e.close()
        low, high = backends[name].action_bounds
        if cls in (PybulletPushBackend, TriFingerPushBackend):
            batches[name] = np.repeat(rng.uniform(low, high, (n_plans, 2, 3)), PUSH_FRAMES, axis=1)
        else:
            batches[name] = plans(n_plans)
        backends[name].rollout(batches[name][:1])  # start the pool / threads outside the clock
    times: dict[str, list[float]] = {name: [] for name in backends}
    for _ in range(repeats):
        for name, backend in backends.items():
            t = time.perf_counter()
            traj = backend.rollout(batches[name])
            times[name].append(time.perf_counter() - t)
            assert traj.valid.all(), f"{name}: an unstable experiment"
    for backend in backends.values():
        backend.close()
    n = n_plans * n_envs
    print(f"3. pushes: {n_plans} plans x {n_envs} block sizes of 198 frames, best of {repeats}")
    rate = {name: n / min(t) for name, t in times.items()}
    for name, t in times.items():
        print(f"   {name:26s} {min(t):7.2f} s   {rate[name]:8.1f} experiments/s")
    print(f"   pybullet-push, {workers} workers / 1 worker: {rate[f'pybullet-push, {workers} workers'] / rate['pybullet-push, 1 worker']:.2f}x;"
          f"   push / open-loop: pybullet {rate[f'pybullet-push, {workers} workers'] / rate['pybullet open-loop']:.2f}x,"
          f" mujoco {rate['mujoco-push'] / rate['mujoco open-loop']:.2f}x   [{load_average()}]")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="smaller batches and search (about a minute)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--pushes-only", action="store_true", help="only part 3")
    args = parser.parse_args()
    print(f"[{load_average()}]")
    if args.pushes_only:
        push_experiments_per_second(n_plans=4 if args.quick else 20, n_envs=5 if args.quick else 9, repeats=args.repeats)
        return
    if args.quick:
        experiments_per_second(n_plans=4, n_envs=5, repeats=args.repeats)
        detector_share(n_plans=8, n_iterations=3, n_envs=5)
        push_experiments_per_second(n_plans=4, n_envs=5, repeats=args.repeats)
    else:
        experiments_per_second(n_plans=20, n_envs=9, repeats=args.repeats)  # one CEM iteration of the paper
        detector_share(n_plans=20, n_iterations=5, n_envs=9)
        push_experiments_per_second(n_plans=20, n_envs=9, repeats=args.repeats)


if __name__ == "__main__":
    main()
