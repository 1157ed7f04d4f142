"""Deploy a shipped reference policy guarded by the GalilAI detector and by its own harm check.

The policy (``galilai_detect.policies``, PPO trained on mass 0.2-2.0 x nominal) comes with the
distribution it was trained on. The detector is fitted on that distribution; the harm reference
is the policy's return on in-distribution probe envs (:func:`galilai_detect.harm.calibrate_harm`).
Then, over a stated mix of test envs (in-distribution envs, and shifts of factors the policy never
saw, mild and severe), one real seeded episode each is run:

* unguarded: the policy acts whatever the env;
* ``response="stop"`` on the OOTD verdict: a flagged env is not run (return 0);
* ``response={"harmful": "stop"}``: the policy-aware guard rolls the policy out in copies of the
  env and stops only where its expected return is calibrated-harmful;
* ``response="fallback"``: a flagged env is run under ``SafeStop`` (zero torque).

An env is *harmful* when the real episode's return falls below the 5th percentile of the
in-distribution probes' returns. Prints a table (and how many harmful envs each guard caught), and
writes a plot: the returns against the harm threshold, and the detector's scores against the
calibrated threshold the verdict flags above.

    python examples/guarded_deployment.py                          # Hopper, the paper's search
    python examples/guarded_deployment.py --robot GalilAI/Walker2d-v0 --plans 8 --iterations 3
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from galilai_detect import CEMConfig, GalilAIDetector, OOTDProbeWrapper, policies  # noqa: E402
from galilai_detect.harm import calibrate_harm  # noqa: E402

#: The mix of test envs: three in distribution, then shifts of factors the policy never saw.
TEST_ENVS = {
    "mass 0.5 (in distribution)": {"mass": 0.5},
    "mass 1.3 (in distribution)": {"mass": 1.3},
    "mass 1.9 (in distribution)": {"mass": 1.9},
    "gravity -12 (mild)": {"gravity": -12.0},
    "gravity -19.6": {"gravity": -19.6},
    "gravity -4": {"gravity": -4.0},
    "gravity_x +3 (mild wind)": {"gravity_x": 3.0},
    "gravity_x +10 (wind)": {"gravity_x": 10.0},
    "friction 0.3": {"friction": 0.3},
    "actuator 0.6 (weak)": {"actuator_strength": 0.6},
    "actuator 0.3 (broken)": {"actuator_strength": 0.3},
    "mass 2.5 (beyond range)": {"mass": 2.5},
}


@dataclass
class Args:
    robot: str = field(default="GalilAI/Hopper-v0", metadata={"help": "one of galilai_detect.policies.available()"})
    plans: int = field(default=20, metadata={"help": "CEM plans per iteration (the paper: 20)"})
    iterations: int = field(default=20, metadata={"help": "CEM iterations (the paper: 20)"})
    harm_probes: int = field(default=39, metadata={"help": "in-distribution probe envs of the harm reference"})
    harm_episodes: int = field(default=3, metadata={"help": "episodes per env the policy-aware guard rolls out"})
    steps: int = field(default=1000, metadata={"help": "episode length (the robots' time limit)"})
    seed: int = field(default=0, metadata={"help": "seeds the fit, the harm probes and the real episodes"})
    plot: str = field(default="deployment.png", metadata={"help": "where to write the plot"})
    markdown: str = field(default="", metadata={"help": "also write the table and totals into this Markdown file"})
    torch_threads: int = field(default=1, metadata={"help": "torch.set_num_threads for the policy's network: one is fastest for a small MLP"})


class HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """The docstring as written, and every option's default after its description."""


def build_parser() -> argparse.ArgumentParser:
    """The command line: one option per field of :class:`Args`, described and with its default."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=HelpFormatter)
    for f in dataclasses.fields(Args):
        parser.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default,
                            help=f.metadata["help"])
    return parser


def parse_args() -> Args:
    return Args(**vars(build_parser().parse_args()))


def episode(env: gym.Env, policy, steps: int, seed: int) -> tuple[float, dict]:
    """One seeded episode of ``policy`` in ``env``; the return and the first info (the verdicts)."""
    obs, first = env.reset(seed=seed)
    total = 0.0
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(policy(obs))
        total += float(reward)
        if terminated or truncated:
            break
    return total, first


def deployment_figure(rows: list[dict], harm_threshold: float, calibration=None) -> plt.Figure:
    """Per test env, the returns against the harm threshold (left) and the detector's score
    against the calibrated threshold it flags above (right; no line without a ``calibration``).

    A score of +inf (the experiment made the env diverge) is drawn at the panel's edge, marked.
    """
    fig, (ax, ax_score) = plt.subplots(1, 2, figsize=(11, 4), sharey=True, gridspec_kw={"width_ratios": (3, 2)})
    y = np.arange(len(rows))
    real = np.array([r["unguarded"] for r in rows])
    expected = np.array([r["expected"] for r in rows])
    ax.barh(y - 0.2, real, 0.4, color=["tab:red" if r["harmful"] else "tab:green" for r in rows], label="real return")
    ax.barh(y + 0.2, expected, 0.4, color="0.6", label="guard's expected return")
    ax.axvline(harm_threshold, color="k", ls="--", lw=0.8, label="harm threshold")
    ax.set_yticks(y, [("* " if r["ootd"] else "") + r["env"] for r in rows], fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("episode return (red: harmful; * flagged OOTD)")
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=3)

    scores = np.array([np.nan if r["score"] is None else float(r["score"]) for r in rows])
    finite = scores[np.isfinite(scores)]
    cut = None if calibration is None else calibration.threshold
    edge = max([*finite, *([] if cut is None else [cut]), 0.0]) * 1.1 + 1e-9
    drawn = np.where(np.isposinf(scores), edge, scores)
    ax_score.barh(y, drawn, 0.5, color=["tab:orange" if r["ootd"] else "tab:blue" for r in rows],
                  label="score (orange: flagged)")
    for i in np.flatnonzero(np.isposinf(scores)):
        ax_score.text(edge, i, " +inf", va="center", fontsize=7)
    if cut is not None:
        # the line the verdict flags above, in the statistic's units; the p-value cannot go below 1/(n+1)
        ax_score.axvline(cut, color="tab:red", ls="--", lw=1.0,
                         label=f"calibrated threshold\n(FPR <= {calibration.alpha:g}"
                               + ("" if calibration.delta is None else f" w.p. {1 - calibration.delta:g}")
                               + f"; p-value floor 1/{len(calibration.probe_statistics) + 1})")
    statistic = "score" if calibration is None else calibration.statistic
    ax_score.set_xlabel(f"detector score: {statistic} (higher = more OOTD)")
    ax_score.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2)
    fig.tight_layout()
    return fig


def main() -> None:
    args = parse_args()
    if args.torch_threads < 1:
        raise SystemExit(f"--torch-threads must be at least 1, got {args.torch_threads}")
    import torch  # the policy's network is torch's (SB3)

    torch.set_num_threads(args.torch_threads)
    policy = policies.load(args.robot)
    dist = policy.distribution
    print(f"{args.robot}: reference policy trained on {dict(dist.seen)}; fitting the detector on the same")
    t0 = time.perf_counter()
    detector = GalilAIDetector(search=CEMConfig(n_plans=args.plans, n_iterations=args.iterations),
                               progress=False).fit(dist, seed=args.seed)
    harm = calibrate_harm(policy, dist, n_probes=args.harm_probes, episodes=args.harm_episodes, seed=args.seed,
                          max_steps=args.steps)
    print(f"fit and harm calibration: {time.perf_counter() - t0:.0f} s; harm threshold (5th percentile of "
          f"in-distribution returns): {harm.threshold:.0f}")
    print(f"the detector's own false positives on held-out in-distribution envs: {detector.calibration.held_out}")

    rows = []
    for label, do in TEST_ENVS.items():
        t = time.perf_counter()
        guarded = OOTDProbeWrapper(gym.make(args.robot, do=do), detector, policy=policy, harm=harm,
                                   response={"ootd": "fallback"})
        _, info = guarded.reset(seed=args.seed)  # the probe: detection and the policy's rollouts in copies
        probe_time = time.perf_counter() - t
        # The real episode's noise is not the guard's: its seed is none of the rollouts' seeds.
        real_seed = args.seed + 1000
        unguarded, _ = episode(gym.make(args.robot, do=do), policy, args.steps, real_seed)
        fallback, _ = episode(guarded, policy, args.steps, real_seed)  # no second probe; SafeStop if flagged
        rows.append({"env": label, "ootd": bool(info["ootd"]), "p": info["ootd_p_value"], "score": info["ootd_score"],
                     "expected": info["ootd_expected_return"], "harm_p": info["ootd_harm_p_value"],
                     "predicted_harmful": bool(info["ootd_harmful"]), "unguarded": unguarded,
                     "harmful": unguarded < harm.threshold, "fallback": fallback, "probe_s": probe_time})

    def guarded_return(r: dict, stop: bool) -> float:
        return 0.0 if stop else r["unguarded"]

    lines: list[str] = []

    def emit(line: str = "") -> None:
        """Print a line of the results, and keep it for ``--markdown``."""
        lines.append(line)
        print(line)

    emit("\n| test env | OOTD (p) | expected return (harm p) | real return | harmful | stop on OOTD | "
         "stop on harm | fallback on OOTD | probe s |")
    emit("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        emit(f"| {r['env']} | {'yes' if r['ootd'] else 'no'} ({r['p']:.3f}) | {r['expected']:.0f} "
             f"({r['harm_p']:.3f}{', harmful' if r['predicted_harmful'] else ''}) | {r['unguarded']:.0f} | "
             f"{'yes' if r['harmful'] else 'no'} | {guarded_return(r, r['ootd']):.0f} | "
             f"{guarded_return(r, r['predicted_harmful']):.0f} | {r['fallback']:.0f} | {r['probe_s']:.1f} |")
    harmful = [r for r in rows if r["harmful"]]
    emit(f"\nharmful envs (real return below {harm.threshold:.0f}): {len(harmful)} of {len(rows)}")
    emit(f"caught by the OOTD verdict: {sum(r['ootd'] for r in harmful)}; by the harm check: "
         f"{sum(r['predicted_harmful'] for r in harmful)}")
    emit(f"benign envs stopped: OOTD verdict {sum(r['ootd'] for r in rows if not r['harmful'])}, "
         f"harm check {sum(r['predicted_harmful'] for r in rows if not r['harmful'])}")
    total = {name: sum(fn(r) for r in rows) for name, fn in {
        "unguarded": lambda r: r["unguarded"],
        "stop on OOTD": lambda r: guarded_return(r, r["ootd"]),
        "stop on harm": lambda r: guarded_return(r, r["predicted_harmful"]),
        "fallback on OOTD": lambda r: r["fallback"]}.items()}
    emit("total return over the mix: " + ", ".join(f"{k} {v:.0f}" for k, v in total.items()))
    expected = np.array([r["expected"] for r in rows])
    real = np.array([r["unguarded"] for r in rows])
    emit(f"expected vs real return: correlation {np.corrcoef(expected, real)[0, 1]:.3f}, "
         f"median |error| {np.median(np.abs(expected - real)):.0f}")

    if args.markdown:
        Path(args.markdown).write_text(f"<!-- written by examples/guarded_deployment.py --robot {args.robot} --plans "
                                       f"{args.plans} --iterations {args.iterations} --seed {args.seed} -->\n"
                                       + "\n".join(lines).lstrip("\n") + "\n")
    calibration = detector.calibration
    fig = deployment_figure(rows, harm.threshold, calibration)
    fig.savefig(args.plot, dpi=120)
    print(f"\nplot written to {args.plot}")


if __name__ == "__main__":
    main()
