"""The ``galilai`` command line."""

from __future__ import annotations

import argparse
import sys

import gymnasium as gym

import galilai_envs
from galilai_detect.bench.cli import add_bench_parser
from galilai_envs.factors import env_factor_specs, factor_table

DESCRIPTION = ("GalilAI: out-of-task-distribution detection for transfer RL. List the envs and their causal "
               "factors, or run and report the benchmark sweeps.")


def _envs(_: argparse.Namespace) -> int:
    for env_id in galilai_envs.ENV_IDS:
        try:
            specs = env_factor_specs(env_id)
        except gym.error.DependencyNotInstalled as err:  # an optional extra is not installed
            print(f"## {env_id}\n\nunavailable: {err}\n")
            continue
        print(f"## {env_id}\n\n{factor_table(specs)}\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``galilai`` console script."""
    # Plain text: argparse prints a description as it is, so no reST markup (the module docstring has it).
    parser = argparse.ArgumentParser(prog="galilai", description=DESCRIPTION)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("envs", help="list the registered envs and their causal factors").set_defaults(run=_envs)
    add_bench_parser(sub)
    args = parser.parse_args(argv)
    return int(args.run(args))


if __name__ == "__main__":
    sys.exit(main())
