"""Which experiments should ``multi_experiment`` compare under? The fit's views, varied.

One fit per robot and seed (mass seen, the paper's 20 x 20 search), then the same test envs as
``verdict_study.py`` (in-distribution and 25% / 50% gravity and horizontal-gravity shifts)
examined with different sets of views swapped into the fitted state: the best plan of every
search iteration (the default), or the first 20, 40, 60 plans the search evaluated (nearly
uniform random experiments, before the search narrows). Prints AUROC and the conformal verdict's
false positives and detection at alpha = 0.05 with 19 probes (random splits, as the study does).

    python benchmarks/views_study.py --robots walker2d hopper --seeds 0 2
"""

from __future__ import annotations

import argparse
import os

import gymnasium as gym
import numpy as np
from verdict_study import PANES, ROBOTS, auroc, test_cases

import galilai_envs  # noqa: F401
from galilai_detect import GalilAIDetector
from galilai_detect.galilai.planner import expand_plan
from galilai_detect.galilai.statistics import multi_experiment

SPLITS = 300


def with_views(det: GalilAIDetector, plans: np.ndarray) -> GalilAIDetector:
    """The same fitted detector comparing under ``plans`` (those stable in every training env)."""
    fitted = det.fitted
    with fitted.backend(list(fitted.copies), det.n_threads) as backend:
        traj = backend.rollout(expand_plan(plans, fitted.experiment.hold))
    stable = traj.valid.all(axis=1)
    state = det.get_state()
    state.arrays.update(view_plans=plans[stable], view_trajectories=traj.obs[stable])
    return GalilAIDetector.from_state(state)


def conformal(ids: np.ndarray, shifted: np.ndarray, sizes: np.ndarray, rng: np.random.Generator) -> tuple[float, ...]:
    fp, d25, d50 = [], [], []
    for _ in range(SPLITS):
        perm = rng.permutation(len(ids))
        probes, held = ids[perm[:19]], ids[perm[19:]]

        def p(x: np.ndarray) -> np.ndarray:
            return (1 + (probes[None] >= x[:, None]).sum(axis=1)) / 20  # noqa: B023  (used at once)

        fp.append((p(held) <= 0.05).mean())
        d25.append((p(shifted[sizes == 0.25]) <= 0.05).mean())
        d50.append((p(shifted[sizes == 0.5]) <= 0.05).mean())
    return float(np.mean(fp)), float(np.mean(d25)), float(np.mean(d50))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robots", nargs="+", default=["walker2d", "hopper", "halfcheetah"], choices=list(ROBOTS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 2])
    parser.add_argument("--n-id", type=int, default=40)
    args = parser.parse_args()
    seen, (lo, hi), _ = PANES["gravity"]
    grid = np.linspace(lo, hi, 9)
    rng = np.random.default_rng(0)
    for robot in args.robots:
        for seed in args.seeds:
            det = GalilAIDetector(progress=False, verdict="paper").fit(
                [gym.make(ROBOTS[robot], do={seen: float(v)}) for v in grid], seed=seed)
            search = det.fitted.experiment.search
            assert search.plans is not None and det.fitted.views is not None
            flat = search.plans.reshape(-1, *search.plans.shape[2:])
            sets = {"best of each iteration (default)": det.fitted.views.plans,
                    **{f"first {n} plans": flat[:n] for n in (20, 40, 60)}}
            cases = test_cases("gravity", args.n_id, 3, np.random.default_rng([seed, 7, 7]))
            for name, plans in sets.items():
                d = with_views(det, plans)
                values = []
                for _, _, _, do in cases:
                    ex = d.examine(gym.make(ROBOTS[robot], do=do), second_search=False)
                    values.append(float("inf") if ex is None else multi_experiment(ex))
                v = np.array(values)
                ids = np.array([k == "id" for k, _, _, _ in cases])
                sizes = np.array([abs(r) for k, _, r, _ in cases if k != "id"])
                fp, d25, d50 = conformal(v[ids], v[~ids], sizes, rng)
                print(f"{robot} seed {seed} {name:34s} AUROC {auroc(v[ids], v[~ids]):.3f}  FPR {fp:.3f}  "
                      f"det@25% {d25:.2f}  det@50% {d50:.2f}", flush=True)
    print(f"load average {os.getloadavg()}")


if __name__ == "__main__":
    main()
