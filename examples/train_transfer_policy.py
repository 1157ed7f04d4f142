"""Train a transfer policy on mass-randomised Hopper with Stable-Baselines3 and save it.

The training distribution is one `TaskDistribution`; it is saved as JSON next to the policy so
the deployment script fits its detector on exactly the distribution the policy saw.

    python examples/train_transfer_policy.py                   # short default budget
    python examples/train_transfer_policy.py --timesteps 1000000 --algo sac

Torch runs on one thread unless ``--torch-threads`` says otherwise: SB3's policies are small
MLPs, and on a shared two-core machine 8,000 PPO steps took 4 min 10 s with torch's default of
one thread per core against 10 s with one.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from galilai_envs import TaskDistribution


@dataclass
class Args:
    algo: str = field(default="ppo", metadata={"help": "'ppo' or 'sac'"})
    timesteps: int = field(default=20_000, metadata={"help": "a smoke-test budget; Hopper needs ~1e6 for a good policy"})
    n_envs: int = field(default=4, metadata={"help": "parallel training envs (PPO); each draws its own mass at every reset"})
    mass_low: float = field(default=0.2, metadata={"help": "the seen factor's range, x nominal"})
    mass_high: float = field(default=2.0, metadata={"help": "the top of that range"})
    seed: int = field(default=0, metadata={"help": "seeds the envs' draws and the algorithm"})
    out: str = field(default="runs/hopper-mass", metadata={"help": "writes policy.zip and distribution.json here"})
    torch_threads: int = field(default=1, metadata={"help": "torch.set_num_threads: one is fastest for these small networks"})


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


def main() -> None:
    args = parse_args()
    if args.torch_threads < 1:
        raise SystemExit(f"--torch-threads must be at least 1, got {args.torch_threads}")
    import torch  # here, like SB3: --help needs no torch
    from stable_baselines3 import PPO, SAC

    torch.set_num_threads(args.torch_threads)
    dist = TaskDistribution("GalilAI/Hopper-v0", {"mass": (args.mass_low, args.mass_high)})
    if args.algo == "ppo":
        venv = dist.make_vec_env(n_envs=args.n_envs, seed=args.seed)
        model = PPO("MlpPolicy", venv, seed=args.seed, device="cpu", verbose=0)
    elif args.algo == "sac":
        venv = dist.make_vec_env(n_envs=1, seed=args.seed)
        model = SAC("MlpPolicy", venv, seed=args.seed, device="cpu", verbose=0)
    else:
        raise SystemExit(f"unknown --algo {args.algo!r}: use ppo or sac")
    model.learn(total_timesteps=args.timesteps, progress_bar=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    model.save(out / "policy.zip")
    (out / "distribution.json").write_text(dist.to_json())
    print(f"saved {args.algo.upper()} policy ({args.timesteps} steps) and its training distribution to {out}/")


if __name__ == "__main__":
    main()
