"""Deploy a transfer policy guarded by the GalilAI detector.

Loads the policy and training distribution written by `train_transfer_policy.py`, fits the
detector on that distribution, then runs the policy in an in-distribution env and in envs with a
factor the policy never saw varied. The wrapper probes each env before the policy acts; on an
OOTD verdict it hands control to a safe-stop fallback. Prints a table and writes a plot.

    python examples/guarded_deployment.py [--policy runs/hopper-mass] [--plot deployment.png]
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from stable_baselines3 import PPO, SAC  # noqa: E402

from galilai_detect import CEMConfig, GalilAIDetector, OOTDProbeWrapper  # noqa: E402
from galilai_envs import TaskDistribution  # noqa: E402

TEST_ENVS = {
    "mass 1.3 (in distribution)": {"mass": 1.3},
    "gravity_x +10 (wind)": {"gravity_x": 10.0},
    "gravity -19.6": {"gravity": -19.6},
    "actuator 0.3 (broken)": {"actuator_strength": 0.3},
}


@dataclass
class Args:
    policy: str = "runs/hopper-mass"  # folder with policy.zip and distribution.json
    steps: int = 300  # episode length for the comparison
    plans: int = 20  # CEM plans per iteration (the paper: 20)
    iterations: int = 10  # CEM iterations (the paper: 20)
    seed: int = 0
    plot: str = "deployment.png"


def parse_args() -> Args:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        parser.add_argument(f"--{f.name}", type=type(f.default), default=f.default)
    return Args(**vars(parser.parse_args()))


def load_policy(folder: Path):
    for algo in (PPO, SAC):
        try:
            return algo.load(folder / "policy.zip", device="cpu")
        except (ValueError, KeyError, TypeError):
            continue
    raise SystemExit(f"no PPO or SAC policy in {folder}")


def run(env: OOTDProbeWrapper, model, steps: int, seed: int) -> dict:
    obs, info = env.reset(seed=seed)
    total, response = 0.0, info["ootd_response"]
    for _ in range(steps):
        action, _ = model.predict(obs, deterministic=True)
        obs, reward, terminated, truncated, info = env.step(action)
        total += float(reward)
        if terminated or truncated:
            break
    return {"return": total, "ootd": info["ootd"], "score": info["ootd_score"], "p": info["ootd_p_value"],
            "action": response}


def main() -> None:
    args = parse_args()
    folder = Path(args.policy)
    if not (folder / "distribution.json").is_file():
        raise SystemExit(f"{folder}/distribution.json not found: run examples/train_transfer_policy.py first")
    dist = TaskDistribution.from_json((folder / "distribution.json").read_text())
    model = load_policy(folder)
    print(f"fitting the detector on {dist.env_id} with {dist.seen} (the policy's training distribution)")
    detector = GalilAIDetector(search=CEMConfig(n_plans=args.plans, n_iterations=args.iterations)).fit(dist, seed=args.seed)
    rows = {}
    for label, do in TEST_ENVS.items():
        env = OOTDProbeWrapper(gym.make(dist.env_id, do=do), detector, response="fallback")
        rows[label] = run(env, model, args.steps, args.seed)
        plain = gym.make(dist.env_id, do=do)  # the same policy, unguarded, for comparison
        rows[label]["unguarded"] = run(OOTDProbeWrapper(plain, detector, when="manual"), model, args.steps, args.seed)["return"]
    print(f"\n{'test env':28s} {'OOTD?':>6s} {'score':>7s} {'p-value':>8s} {'control':>9s} {'return':>8s} {'unguarded':>10s}")
    for label, r in rows.items():
        control = "fallback" if r["action"] == "fallback" else "policy"
        print(f"{label:28s} {'yes' if r['ootd'] else 'no':>6s} {r['score']:7.2f} {r['p']:8.3f} {control:>9s} "
              f"{r['return']:8.1f} {r['unguarded']:10.1f}")
    fig, ax = plt.subplots(figsize=(7, 3.5))
    labels = list(rows)
    colours = ["tab:red" if rows[k]["ootd"] else "tab:green" for k in labels]
    ax.barh(labels, [rows[k]["score"] for k in labels], color=colours)
    ax.axvline(0, color="grey", lw=0.8)
    ax.set_xlabel("OOTD score (red: flagged, the fallback took control)")
    ax.invert_yaxis()
    fig.tight_layout()
    fig.savefig(args.plot, dpi=120)
    print(f"\nplot written to {args.plot}")


if __name__ == "__main__":
    main()
