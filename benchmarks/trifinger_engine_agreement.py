"""Cross-engine agreement of the TriFinger push env: each factor's effect on pybullet and on MuJoCo.

For each causal factor, over values across its range, the same scripted pushing motion runs on
both engines: finger 0 lowers beside a cube placed at (-0.06, 0.01) for 20 control steps, then
sweeps sideways into it for 40 (the other fingers lifted away). Outcomes, from the true state:

* the cube's displacement in the table plane at the end;
* finger 0's joint trajectory: its final joint angles, and the RMS gap (rad) between the two
  engines' trajectories of its three joints.

Prints a Markdown table per factor and whether each factor's *effect* agrees: the sign of its
rank correlation with the outcome on each engine, and the ratio of the outcome's range. Writes
the plots to ``--out`` (default ``docs/environments/trifinger-engines.png``).

    python benchmarks/trifinger_engine_agreement.py [--out FILE] [--quick]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
import pybullet as pb

import galilai_envs  # noqa: F401
from galilai_envs.trifinger_factors import TRIFINGER_FACTORS

TRI = "GalilAI/TriFingerPush-v0"
VALUES = {
    "block_mass": [0.1, 0.3, 0.5, 0.9, 1.5],
    "block_size": [0.04, 0.05, 0.065, 0.08, 0.09],
    "block_friction": [0.02, 0.05, 0.1, 0.2, 0.4],
    "damping": [0.1, 0.3, 0.5, 1.0, 1.5],
    "perception_frequency": [0.25, 0.5, 1.0],
    "gravity": [-2.0, -5.0, -9.81, -15.0, -19.6],
}
START = np.array([-0.06, 0.01])
LOWER = np.array([0, -0.5, 1] + [0, -1, -1] * 2, np.float32)
ACROSS = np.array([1, -0.5, 1] + [0, -1, -1] * 2, np.float32)


def put_cube(env, xyz) -> None:
    if engine_of(env) == "pybullet":
        pb.resetBasePositionAndOrientation(env._cube, xyz, [0, 0, 0, 1], physicsClientId=env.client_id)
        pb.resetBaseVelocity(env._cube, [0, 0, 0], [0, 0, 0], physicsClientId=env.client_id)
    else:
        c = env._writer.cube_qpos
        env.data.qpos[c : c + 7] = (*xyz, 1.0, 0.0, 0.0, 0.0)
        env.data.qvel[env._writer.cube_dof : env._writer.cube_dof + 6] = 0.0
        mujoco.mj_forward(env.model, env.data)


def engine_of(env) -> str:
    return "pybullet" if hasattr(env, "client_id") else "mujoco"


def push(engine: str, do: dict[str, float]) -> tuple[float, np.ndarray]:
    """The cube's displacement (m) and finger 0's joint trajectory (60, 3) under the scripted push."""
    env = gym.make(TRI, engine=engine, do=do, reset_noise_scale=0.0).unwrapped
    env.reset(seed=0)
    put_cube(env, [*START, env.causal_factors["block_size"] / 2])
    joints = []
    for action in [LOWER] * 20 + [ACROSS] * 40:
        env.step(action)
        joints.append(env._measure()[:3])  # the true state, whatever the sensors hold
    cube = env._measure()[18:20]
    env.close()
    return float(np.linalg.norm(cube - START)), np.array(joints)


def rank_sign(x: list[float], y: list[float]) -> int:
    """Sign of the Spearman rank correlation of ``y`` with ``x`` (0 if flat)."""
    rx, ry = np.argsort(np.argsort(x)), np.argsort(np.argsort(y))
    if np.ptp(y) < 1e-4:
        return 0
    return int(np.sign(np.corrcoef(rx, ry)[0, 1]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("docs/environments/trifinger-engines.png"))
    parser.add_argument("--quick", action="store_true", help="three values per factor")
    args = parser.parse_args()
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    factors = list(TRIFINGER_FACTORS)
    fig, axes = plt.subplots(2, len(factors), figsize=(3.2 * len(factors), 6.0))
    summary = []
    for col, name in enumerate(factors):
        values = VALUES[name][::2] if args.quick else VALUES[name]
        runs = {e: [push(e, {name: v}) for v in values] for e in ("pybullet", "mujoco")}
        moved = {e: [r[0] for r in rs] for e, rs in runs.items()}
        gap = [float(np.sqrt(np.mean((a[1] - b[1]) ** 2))) for a, b in zip(runs["pybullet"], runs["mujoco"], strict=True)]
        print(f"\n### {name}\n\n| value | cube moved, pybullet (m) | cube moved, MuJoCo (m) "
              "| finger 0 final joints, pybullet | MuJoCo | joint RMS gap (rad) |")
        print("|---|---|---|---|---|---|")
        for i, v in enumerate(values):
            fp, fm = runs["pybullet"][i][1][-1], runs["mujoco"][i][1][-1]
            print(f"| {v:g} | {moved['pybullet'][i]:.3f} | {moved['mujoco'][i]:.3f} | "
                  f"{np.array2string(fp, precision=2)} | {np.array2string(fm, precision=2)} | {gap[i]:.3f} |")
        signs = {e: rank_sign(values, moved[e]) for e in moved}
        ranges = {e: float(np.ptp(moved[e])) for e in moved}
        summary.append((name, signs, ranges, float(np.mean(gap))))
        ax = axes[0, col]
        for e, style in (("pybullet", "o-"), ("mujoco", "s--")):
            ax.plot(values, moved[e], style, label=e)
        ax.axvline(TRIFINGER_FACTORS[name].nominal, color="grey", lw=0.8, ls=":")
        ax.set_title(name)
        ax.set_xlabel(f"{name} ({TRIFINGER_FACTORS[name].unit})")
        if col == 0:
            ax.set_ylabel("cube moved by the push (m)")
            ax.legend()
        ax = axes[1, col]
        t = np.arange(1, 61)
        for i in (0, len(values) - 1):
            for e, style in (("pybullet", "-"), ("mujoco", "--")):
                ax.plot(t, runs[e][i][1][:, 2], style, label=f"{e}, {values[i]:g}")
        ax.set_xlabel("control step")
        if col == 0:
            ax.set_ylabel("finger 0 lower joint (rad)")
        ax.legend(fontsize=6)
    fig.suptitle("TriFinger push: the same scripted push on pybullet (solid) and MuJoCo (dashed)")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=90)
    print("\n### Summary\n\n| factor | effect on the cube's displacement, pybullet | MuJoCo | agree "
          "| range pybullet / MuJoCo (m) | mean joint RMS gap (rad) |")
    print("|---|---|---|---|---|---|")
    word = {1: "rises", -1: "falls", 0: "flat"}
    for name, signs, ranges, gap in summary:
        print(f"| `{name}` | {word[signs['pybullet']]} | {word[signs['mujoco']]} | "
              f"{'yes' if signs['pybullet'] == signs['mujoco'] else 'no'} | "
              f"{ranges['pybullet']:.3f} / {ranges['mujoco']:.3f} | {gap:.3f} |")
    print(f"\nplots: {args.out}")


if __name__ == "__main__":
    main()
