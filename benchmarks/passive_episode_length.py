"""Why k-NN scores 0.92-0.97 per step on Hopper under bench_passive.py and 0.64-0.73 in the hopper-passive sweep.

The same detector (k-NN, its defaults) and reference policy (action noise 0.1), on severe mass and
gravity shifts; one protocol setting changed at a time: the episodes' length (200 steps as
bench_passive.py, 500 as the sweep; `terminate_when_unhealthy=False` in both, so a robot that falls
goes on), the number of training episodes and the shift's window. Prints the per-step AUROC over
all test steps (and over the first 200 steps of each episode), and the share of test steps in
which Hopper lies fallen (torso below 0.7 m, its healthy bound). Output of the published run:
docs/results/passive/episode-length.txt.

    python benchmarks/passive_episode_length.py
"""
import os
import time
import numpy as np
import torch
import gymnasium as gym
import galilai_envs  # noqa: F401
from galilai_envs import ScheduledIntervention
from galilai_detect.passive import collect_transitions
from galilai_detect.passive.policies import make_policy
from galilai_detect.registry import make_passive_detector
from galilai_detect.bench.metrics import auroc

torch.set_num_threads(1)
G = -9.81
SHIFTS = {"mass x1.5": {"mass": 1.5}, "gravity x1.5": {"gravity": 1.5 * G}}


def run(label, n_train, steps, window, n_test=40, seed=0, first=None):
    def hopper(**kw):
        return gym.make("GalilAI/Hopper-v0", terminate_when_unhealthy=False, max_episode_steps=steps, **kw)
    pol = lambda env, s: make_policy("reference", env, seed=s)  # noqa: E731
    env = hopper()
    train = collect_transitions(env, pol(env, seed), n_episodes=n_train, seed=seed)
    det = make_passive_detector("knn", {}).fit(train)
    out = []
    for name, do in SHIFTS.items():
        env = ScheduledIntervention(hopper(), do, at_step=window)
        test = collect_transitions(env, pol(env, seed + 3), n_episodes=n_test, seed=seed + 3)
        s = np.asarray(det.score(test))
        lab = np.asarray(test.shifted, bool)
        a = auroc(s, lab)
        extra = ""
        if first:
            keep = np.asarray(test.step) < first
            extra = f", first {first} steps {auroc(s[keep], lab[keep]):.3f}"
        # fallen: torso height (obs[0]) below 0.7 (Hopper's healthy bound)
        fallen = float((np.asarray(test.obs)[:, 0] < 0.7).mean())
        out.append(f"{name} {a:.3f}{extra} (fallen steps {fallen:.2f})")
    print(f"{label:55s}: " + "; ".join(out), f"[load {os.getloadavg()[0]:.1f}]", flush=True)


t = time.time()
run("bench: 100 x 200 train, shift 20-150", 100, 200, (20, 150))
run("sweep: 50 x 500 train, shift 50-400", 50, 500, (50, 400), first=200)
run("50 x 500 train, shift 20-150", 50, 500, (20, 150), first=200)
run("40 x 500 train, shift 20-150", 40, 500, (20, 150))
run("bench shape, 50 x 200 train", 50, 200, (20, 150))
print(f"{time.time() - t:.0f} s")
