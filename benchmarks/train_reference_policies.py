"""Train the reference transfer policies shipped in ``galilai_detect/policies/`` (PPO, 1M steps).

One Stable-Baselines3 PPO policy per locomotion robot, trained on the randomised training
distribution of the shipped panes: body masses drawn uniformly in 0.2-2.0 x nominal at every reset
(``TaskDistribution(env_id, {"mass": (0.2, 2.0)})``, the paper's seen factor). Hyperparameters are
RL Zoo's tuned PPO settings for the MuJoCo robot (``rl_zoo3/hyperparams/ppo.yml`` of rl-zoo3 2.9.2,
entries ``Hopper-v4``, ``Walker2d-v4``, ``HalfCheetah-v4``), with observation and reward
normalisation as RL Zoo's ``normalize: true``. What this script departs from, and why:

* the env is the mass-randomised ``GalilAI/<Robot>-v0`` (the v5 base env), not the nominal v4 one:
  the policy must be a transfer policy for the distribution the detectors are fitted on;
* one torch thread (small MLPs run several times faster on one thread of a shared CPU);
* Hopper trains with SB3's PPO defaults, not RL Zoo's tuned settings, which stayed at the standing
  optimum under mass randomisation (see ``DEPARTURES``).

Each run writes into ``galilai_detect/policies/data/<robot>/``: ``policy.zip`` (the SB3 model),
``obs_norm.npz`` (the observation normaliser's running mean and variance), ``distribution.json``
(the training distribution) and ``training.json`` (hyperparameters, seed, wall time, versions, the
learning curve); and a learning-curve PNG into ``docs/results/policies/``. Runs are seeded: the same
seed on the same versions gives the same policy bit for bit.

    python benchmarks/train_reference_policies.py --robot hopper          # one robot
    python benchmarks/train_reference_policies.py --robot all             # all three, one after another
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "galilai_detect" / "policies" / "data"
FIGURES = ROOT / "docs" / "results" / "policies"

#: RL Zoo's tuned PPO hyperparameters (rl-zoo3 2.9.2, ppo.yml), as SB3 keyword arguments.
#: ``net_arch``/``log_std_init``/``ortho_init``/``activation`` go into ``policy_kwargs``.
ZOO_PPO: dict[str, dict[str, Any]] = {
    "hopper": dict(n_steps=512, batch_size=32, gamma=0.999, learning_rate=9.80828e-05, ent_coef=0.00229519,
                   clip_range=0.2, n_epochs=5, gae_lambda=0.99, max_grad_norm=0.7, vf_coef=0.835671,
                   policy=dict(log_std_init=-2, ortho_init=False, activation="relu", net_arch=[256, 256])),
    "walker2d": dict(n_steps=512, batch_size=32, gamma=0.99, learning_rate=5.05041e-05, ent_coef=0.000585045,
                     clip_range=0.1, n_epochs=20, gae_lambda=0.95, max_grad_norm=1.0, vf_coef=0.871923,
                     policy=dict()),  # RL Zoo gives Walker2d no policy_kwargs: SB3's default 64-64 MLP
    "halfcheetah": dict(n_steps=512, batch_size=64, gamma=0.98, learning_rate=2.0633e-05, ent_coef=0.000401762,
                        clip_range=0.1, n_epochs=20, gae_lambda=0.92, max_grad_norm=0.8, vf_coef=0.58096,
                        policy=dict(log_std_init=-2, ortho_init=False, activation="relu", net_arch=[256, 256])),
}
#: Where a robot's settings depart from RL Zoo's, and why. Hopper: RL Zoo's tuned settings (a
#: narrow initial action noise, log_std_init=-2, and 256-256 ReLU nets) found the standing optimum
#: under mass randomisation (nominal return ~1000 for 600k steps, falling to ~20 at every third
#: evaluation, never hopping; seed 0); SB3's PPO defaults, the PPO paper's MuJoCo settings (unit
#: initial noise, 64-64 tanh nets, 2048-step rollouts), explore enough to leave it.
DEPARTURES: dict[str, tuple[dict[str, Any], str]] = {
    "hopper": (dict(n_steps=2048, batch_size=64, gamma=0.99, learning_rate=3e-4, ent_coef=0.0, clip_range=0.2,
                    n_epochs=10, gae_lambda=0.95, max_grad_norm=0.5, vf_coef=0.5, policy=dict()),
               "RL Zoo's tuned Hopper settings stayed at the standing optimum under mass randomisation "
               "(nominal return ~1000 up to 600k steps, collapsing to ~20 at times); SB3's PPO defaults "
               "(the PPO paper's MuJoCo settings) with RL Zoo's normalisation instead"),
}


#: SB3's PPO defaults (the PPO paper's MuJoCo settings: 2048-step rollouts, 64-64 tanh MLPs).
SB3_PPO: dict[str, Any] = dict(n_steps=2048, batch_size=64, gamma=0.99, learning_rate=3e-4, ent_coef=0.0,
                               clip_range=0.2, n_epochs=10, gae_lambda=0.95, max_grad_norm=0.5, vf_coef=0.5,
                               policy=dict())


def hyperparameters(robot: str, which: str = "shipped") -> tuple[dict[str, Any], str]:
    """The PPO settings a robot is trained with, and where they come from."""
    if which == "zoo":
        return dict(ZOO_PPO[robot]), "rl-zoo3 2.9.2 ppo.yml"
    if which == "sb3":
        return dict(SB3_PPO), "SB3 PPO defaults"
    if which != "shipped":
        raise SystemExit(f"unknown --hyperparameters {which!r}; known: shipped, zoo, sb3")
    if robot in DEPARTURES:
        hp, why = DEPARTURES[robot]
        return dict(hp), f"SB3 PPO defaults: {why}"
    return dict(ZOO_PPO[robot]), "rl-zoo3 2.9.2 ppo.yml"


ENV_IDS = {"hopper": "GalilAI/Hopper-v0", "walker2d": "GalilAI/Walker2d-v0", "halfcheetah": "GalilAI/HalfCheetah-v0"}


@dataclass
class Args:
    robot: str = "hopper"  # hopper, walker2d, halfcheetah or all
    timesteps: int = 1_000_000  # RL Zoo's budget for these robots
    seed: int = 0
    mass_low: float = 0.2  # the seen factor's range, x nominal (the shipped panes' training range)
    mass_high: float = 2.0
    eval_every: int = 50_000  # steps between learning-curve evaluations
    eval_episodes: int = 5  # deterministic episodes at nominal factors per evaluation
    out: str = str(DATA)  # where the policy directories go
    figures: str = str(FIGURES)
    shrink_only: bool = False  # only re-save existing policies without optimizer state (no training)
    hyperparameters: str = "shipped"  # "shipped" (the table below), "zoo" (RL Zoo's) or "sb3" (SB3's PPO defaults)
    lr_schedule: str = "constant"  # "constant" or "linear" (annealed to zero over the run, as PPO's MuJoCo runs)
    select: str = "final"  # "final" (the last weights) or "best" (the evaluation with the highest mean return
    #                        over the training range; its observation statistics with it)
    range_points: int = 10  # masses evenly spaced over the training range at each evaluation
    finalists: int = 1  # with --select best: keep the K evaluations with the highest range mean (one episode
    #                     per mass, a noisy ranking) and ship the one best over finalist_episodes per mass
    finalist_episodes: int = 5


def parse_args() -> Args:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        if f.type in (bool, "bool"):
            parser.add_argument(f"--{f.name.replace('_', '-')}", action="store_true")
        else:
            parser.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default)
    return Args(**vars(parser.parse_args()))


def policy_kwargs(spec: dict[str, Any]) -> dict[str, Any]:
    """SB3 ``policy_kwargs`` from the table's ``policy`` entry."""
    import torch.nn as nn

    kw = dict(spec)
    if "activation" in kw:
        kw["activation_fn"] = {"relu": nn.ReLU, "tanh": nn.Tanh}[kw.pop("activation")]
    if "net_arch" in kw:
        kw["net_arch"] = dict(pi=list(kw["net_arch"]), vf=list(kw["net_arch"]))
    return kw


def frozen(model: Any, venv: Any, dist: Any) -> Any:
    """The model behind its normaliser's current statistics, frozen, as ``policies.load`` ships it."""
    from galilai_detect.policies import ReferencePolicy

    rms = venv.obs_rms
    return ReferencePolicy(model, dist, rms.mean.copy(), rms.var.copy(), float(venv.clip_obs), float(venv.epsilon), {})


def evaluate(policy: Any, envs: list[Any], episodes: int, seed: int) -> np.ndarray:
    """Deterministic returns, ``(len(envs), episodes)``: episode ``e`` of every env from ``reset(seed=seed + e)``."""
    from galilai_detect.harm import episode_returns

    return episode_returns(policy, envs, episodes, seed=seed)


def train(robot: str, args: Args) -> dict[str, Any]:
    """Train one robot's policy; write its files; return its training record."""
    import gymnasium as gym
    import stable_baselines3
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecNormalize

    import galilai_envs  # noqa: F401  (registers the ids)
    from galilai_envs import TaskDistribution

    torch.set_num_threads(1)
    env_id = ENV_IDS[robot]
    hp, source = hyperparameters(robot, args.hyperparameters)
    used = dict(hp, lr_schedule=args.lr_schedule)
    pk = policy_kwargs(hp.pop("policy"))
    if args.lr_schedule == "linear":
        lr0 = hp["learning_rate"]
        hp["learning_rate"] = lambda remaining: lr0 * remaining  # SB3 passes the share of training left
    elif args.lr_schedule != "constant":
        raise SystemExit(f"unknown --lr-schedule {args.lr_schedule!r}; known: constant, linear")
    if args.select not in ("final", "best"):
        raise SystemExit(f"unknown --select {args.select!r}; known: final, best")
    if args.finalists < 1 or args.finalist_episodes < 1:
        raise SystemExit("--finalists and --finalist-episodes must be at least 1")
    dist = TaskDistribution(env_id, {"mass": (args.mass_low, args.mass_high)})
    range_envs = dist.grid_envs(args.range_points)  # the training range, evenly: what "best" is judged on
    nominal_env = [gym.make(env_id)]
    venv = VecNormalize(dist.make_vec_env(n_envs=1, seed=args.seed), gamma=hp["gamma"])
    model = PPO("MlpPolicy", venv, seed=args.seed, device="cpu", verbose=0, policy_kwargs=pk, **hp)
    curve: list[dict[str, float]] = []
    kept: list[dict[str, Any]] = []  # the best evaluations so far (--select best), highest range mean first
    start = time.perf_counter()

    class Curve(BaseCallback):
        """Training episode returns, and nominal-factor evaluations every ``eval_every`` steps."""

        def __init__(self) -> None:
            super().__init__()
            self.next_eval = 0
            self.train_returns: list[tuple[int, float]] = []

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", []):
                if "episode" in info:
                    self.train_returns.append((self.num_timesteps, float(info["episode"]["r"])))
            if self.num_timesteps >= self.next_eval:
                self.next_eval += args.eval_every
                self._evaluate()
            return True

        def _evaluate(self) -> None:
            policy = frozen(model, venv, dist)
            r = evaluate(policy, nominal_env, args.eval_episodes, seed=10_000)[0]
            over_range = evaluate(policy, range_envs, 1, seed=20_000)[:, 0]
            recent = [x for _, x in self.train_returns[-20:]]
            curve.append({"step": self.num_timesteps, "eval_mean": float(np.mean(r)), "eval_std": float(np.std(r)),
                          "range_mean": float(np.mean(over_range)), "range_returns": over_range.round(2).tolist(),
                          "train_mean": float(np.mean(recent)) if recent else float("nan"),
                          "wall_s": time.perf_counter() - start})
            if args.select == "best" and not any(k["step"] == self.num_timesteps for k in kept):
                kept.append(dict(range_mean=curve[-1]["range_mean"], step=self.num_timesteps,
                                 obs_rms=copy.deepcopy(venv.obs_rms), weights=copy.deepcopy(model.policy.state_dict())))
                kept.sort(key=lambda k: -k["range_mean"])  # stable: the earlier of two equal evaluations first
                del kept[args.finalists:]
            print(f"{robot} {self.num_timesteps:>8d} steps  nominal return {np.mean(r):8.1f} +- {np.std(r):6.1f}  "
                  f"over the range {curve[-1]['range_mean']:8.1f}  training episodes {curve[-1]['train_mean']:8.1f}  "
                  f"{curve[-1]['wall_s']:7.0f} s", flush=True)

    callback = Curve()
    model.learn(total_timesteps=args.timesteps, callback=callback)
    if curve[-1]["step"] != callback.num_timesteps:
        callback._evaluate()
    wall = time.perf_counter() - start
    selected = args.timesteps
    finalists: list[dict[str, float]] = []
    if args.select == "best" and args.finalists > 1:
        # re-rank the kept evaluations on more episodes per mass, at seeds no evaluation used
        for k in kept:
            model.policy.load_state_dict(k["weights"])
            venv.obs_rms = k["obs_rms"]
            r = evaluate(frozen(model, venv, dist), range_envs, args.finalist_episodes, seed=30_000)
            k["final_mean"] = float(r.mean())
            finalists.append({"step": k["step"], "range_mean": round(k["range_mean"], 2), "final_mean": round(k["final_mean"], 2)})
            print(f"{robot} finalist at {k['step']:>8d} steps: {k['final_mean']:8.1f} over {r.size} episodes", flush=True)
        kept.sort(key=lambda k: -k["final_mean"])
    best = kept[0] if kept else {}
    if args.select == "best" and (best["step"] != callback.num_timesteps or finalists):
        # ship the best evaluation's weights and the observation statistics they were trained with
        selected = best["step"]
        model.policy.load_state_dict(best["weights"])
        venv.obs_rms = best["obs_rms"]
        callback._evaluate()  # the shipped policy's own row closes the curve (the tests check it)
        curve[-1]["step"], curve[-1]["selected"] = selected, True

    out = Path(args.out) / robot
    out.mkdir(parents=True, exist_ok=True)
    save_for_shipping(model, out / "policy.zip")
    np.savez(out / "obs_norm.npz", mean=venv.obs_rms.mean, var=venv.obs_rms.var, count=venv.obs_rms.count,
             clip_obs=venv.clip_obs, epsilon=venv.epsilon)
    (out / "distribution.json").write_text(dist.to_json() + "\n")
    record = {"robot": robot, "env_id": env_id, "algorithm": "PPO", "timesteps": args.timesteps, "seed": args.seed,
              "hyperparameters": used, "hyperparameters_source": source, "rl_zoo_hyperparameters": ZOO_PPO[robot],
              "select": args.select, "selected_step": selected,
              "finalists": finalists, "finalist_episodes": args.finalist_episodes if finalists else None,
              "wall_time_s": round(wall, 1), "load_average": os.getloadavg(),
              "versions": {"stable_baselines3": stable_baselines3.__version__, "torch": torch.__version__,
                           "python": platform.python_version()},
              "learning_curve": curve,
              "train_returns": [[s, round(r, 3)] for s, r in callback.train_returns]}
    (out / "training.json").write_text(json.dumps(record, indent=1) + "\n")
    plot_curve(record, Path(args.figures) / f"{robot}-learning-curve.png")
    print(f"{robot}: {wall:.0f} s, final nominal return {curve[-1]['eval_mean']:.1f}; wrote {out}", flush=True)
    return record


def save_for_shipping(model: Any, path: Path) -> None:
    """Save ``model`` without Adam's moment estimates: they are two thirds of the file and only a
    run that resumes training needs them (it then starts from fresh moments)."""
    policy = model.policy
    policy.optimizer = policy.optimizer_class(policy.parameters(), lr=model.lr_schedule(1.0), **policy.optimizer_kwargs)
    model.save(path)


def shrink(folder: Path) -> None:
    """Re-save an existing ``policy.zip`` as :func:`save_for_shipping` would have."""
    from stable_baselines3 import PPO

    path = folder / "policy.zip"
    before = path.stat().st_size
    save_for_shipping(PPO.load(path, device="cpu"), path)
    print(f"{path}: {before / 1e6:.2f} MB -> {path.stat().st_size / 1e6:.2f} MB")


def plot_curve(record: dict[str, Any], path: Path) -> None:
    """The learning curve: training-episode returns and nominal-factor evaluations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    steps = np.array([s for s, _ in record["train_returns"]])
    rets = np.array([r for _, r in record["train_returns"]])
    c = [x for x in record["learning_curve"] if not x.get("selected")]  # the shipped row repeats an evaluation
    fig, ax = plt.subplots(figsize=(3.4, 2.6), dpi=150, constrained_layout=True)
    if len(rets):
        k = min(20, len(rets))
        smooth = np.convolve(rets, np.ones(k) / k, mode="valid")
        ax.plot(steps[k - 1:] / 1e6, smooth, lw=0.8, color="0.6", label="training episodes (mass 0.2-2.0x)")
    ax.errorbar([x["step"] / 1e6 for x in c], [x["eval_mean"] for x in c], yerr=[x["eval_std"] for x in c],
                lw=1.0, ms=2, marker="o", capsize=1.5, label="nominal mass (deterministic)")
    if all("range_mean" in x for x in c):
        ax.plot([x["step"] / 1e6 for x in c], [x["range_mean"] for x in c], lw=1.0, ms=2, marker="s",
                label="10 masses over the range")
    if record.get("select") == "best":
        ax.axvline(record["selected_step"] / 1e6, color="k", lw=0.6, ls=":", label="shipped weights")
    ax.set_xlabel("environment steps (millions)", fontsize=8)
    ax.set_ylabel("episode return", fontsize=8)
    ax.set_title(f"PPO on {record['env_id']}", fontsize=8)
    ax.tick_params(labelsize=7)
    low, high = ax.get_ylim()
    ax.set_ylim(low, high + 0.55 * (high - low))  # headroom: the legend sits above the curves, hiding none
    ax.legend(fontsize=5.5, frameon=False, loc="upper left")
    fig.savefig(path)
    plt.close(fig)


def main() -> None:
    args = parse_args()
    robots = list(ZOO_PPO) if args.robot == "all" else [args.robot]
    unknown = [r for r in robots if r not in ZOO_PPO]
    if unknown:
        raise SystemExit(f"unknown --robot {unknown[0]!r}; known: {', '.join(ZOO_PPO)} or all")
    for robot in robots:
        if args.shrink_only:
            shrink(Path(args.out) / robot)
        else:
            train(robot, args)


if __name__ == "__main__":
    main()
