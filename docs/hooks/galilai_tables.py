"""MkDocs hook: tables generated from the code, so the pages cannot drift from the factor specifications.

Markers (HTML comments, so an unprocessed page still renders cleanly):

* ``<!-- factor-table: GalilAI/Hopper-v0 -->``: the env's causal factors
  (:func:`galilai_envs.factors.factor_table` with the simulator-field column);
* ``<!-- intervention-table: GalilAI/Hopper-v0 | "gravity": -19.6 | "mass": 1.5 | "mass": (0.2, 2.0) -->``:
  :func:`galilai_envs.factors.intervention_table` with those example arguments (construct, reset, randomize);
* ``<!-- env-table -->``: every registered id with its episode length and factor names;
* ``<!-- omitted-table: GalilAI/Pusher-v0 -->``: the standard factors a robot of
  :data:`galilai_envs.robots.ROBOTS` leaves out, and why.

An unknown env id, a malformed marker or an unknown ``*-table`` marker fails the build.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

from mkdocs.exceptions import PluginError

# Document the checkout being built, not whichever copy of the package happens to be installed.
ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import gymnasium as gym  # noqa: E402

import galilai_envs  # noqa: E402  (registers the GalilAI/* ids)
from galilai_envs.factors import env_factor_specs, factor_table, intervention_table  # noqa: E402

MARKER = re.compile(r"<!--\s*([a-z]+-table)\b(.*?)-->", re.DOTALL)


def _specs(env_id: str, where: str):
    if env_id not in galilai_envs.ENV_IDS:
        raise PluginError(f"{where}: unknown env id {env_id!r} in a table marker; known: {list(galilai_envs.ENV_IDS)}")
    try:
        return env_factor_specs(env_id)
    except Exception as err:  # e.g. an optional extra missing: the docs need every env
        raise PluginError(f"{where}: cannot load the factor specifications of {env_id}: {err}") from err


def _argument(kind: str, rest: str, where: str) -> str:
    if not rest.startswith(":"):
        raise PluginError(f"{where}: marker {kind!r} needs ': <env id>'")
    return rest[1:].strip()


def env_table() -> str:
    """Every registered id: its class, episode length and causal factors."""
    rows = ["| id | class | steps per episode | causal factors |", "|---|---|---|---|"]
    for env_id in galilai_envs.ENV_IDS:
        spec = gym.spec(env_id)
        names = ", ".join(f"`{name}`" for name in env_factor_specs(env_id))
        creator = gym.envs.registration.load_env_creator(spec.entry_point)
        classes = getattr(creator, "env_class_names", None)  # an entry point that picks an engine
        label = (", ".join(f"`{c}` ({engine})" for engine, c in classes.items()) if classes
                 else f"`{spec.entry_point.split(':')[-1]}`")
        rows.append(f"| `{env_id}` | {label} | {spec.max_episode_steps} | {names} |")
    return "\n".join(rows)


def omitted_table(env_id: str, where: str) -> str:
    """The standard factors a robot of ``galilai_envs.robots.ROBOTS`` leaves out, and why."""
    from galilai_envs.robots import ROBOTS

    robots = {robot.env_id: robot for robot in ROBOTS.values()}
    if env_id not in robots:
        raise PluginError(f"{where}: omitted-table: {env_id!r} is not a robot of galilai_envs.robots.ROBOTS")
    left_out = robots[env_id].left_out
    if not left_out:
        return "None: every standard factor means something for it."
    return "\n".join(["| left out | why |", "|---|---|", *(f"| `{name}` | {why} |" for name, why in left_out.items())])


def render(kind: str, rest: str, where: str) -> str:
    """The Markdown that replaces one marker."""
    if kind == "factor-table":
        env_id = _argument(kind, rest, where)
        return factor_table(_specs(env_id, where), fields=True)
    if kind == "intervention-table":
        parts = [p.strip() for p in _argument(kind, rest, where).split("|")]
        if len(parts) != 4:
            raise PluginError(f"{where}: intervention-table needs '<env id> | construct | reset | randomize'")
        env_id, construct, reset, randomize = parts
        _specs(env_id, where)
        return intervention_table(env_id, construct, reset, randomize)
    if kind == "omitted-table":
        return omitted_table(_argument(kind, rest, where), where)
    if kind == "env-table":
        if rest.strip():
            raise PluginError(f"{where}: env-table takes no argument")
        return env_table()
    raise PluginError(f"{where}: unknown table marker {kind!r}")


def on_page_markdown(markdown: str, page, config, files) -> str:
    where = page.file.src_uri
    return MARKER.sub(lambda m: "\n" + render(m.group(1), m.group(2).strip(), where) + "\n", markdown)
