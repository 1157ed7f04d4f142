"""Sweep files and the shipped sweeps, whatever their protocol; the public home of the sweep classes.

A sweep file (TOML, read with :mod:`tomllib`, or YAML, ``yaml.safe_load``, if PyYAML is
installed) says which protocol it follows in its ``protocol`` key (default ``"active"``): the
protocol's sweep class reads the rest (:mod:`~galilai_detect.bench.protocols`). The active sweep,
:class:`Sweep`, is defined in :mod:`~galilai_detect.bench.active_sweep`, the passive one in
:mod:`~galilai_detect.bench.passive_sweep`, the harm one in :mod:`~galilai_detect.bench.harm_sweep`,
what all share in :mod:`~galilai_detect.bench.sweep_base`;
this module gives them one import path and reads files.
"""

from __future__ import annotations

from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any, Union

try:
    import tomllib
except ImportError:  # Python 3.10: the same parser, from PyPI
    import tomli as tomllib

from galilai_detect.bench.active_sweep import Sweep, check_against_env, is_nominal
from galilai_detect.bench.harm_sweep import HarmSweep
from galilai_detect.bench.passive_sweep import PassiveSweep
from galilai_detect.bench.protocols import DEFAULT_PROTOCOL, PROTOCOLS, protocol_named
from galilai_detect.bench.sweep_base import DetectorSpec, SweepBase, canonical_json, load_yaml
from galilai_envs.factors import env_factor_specs

__all__ = ["DetectorSpec", "Sweep", "PassiveSweep", "HarmSweep", "SweepBase", "AnySweep", "sweep_from_dict", "load_sweep",
           "shipped_sweeps", "resolve_sweep", "canonical_json", "is_nominal", "env_factor_specs",
           "check_against_env", "PROTOCOLS"]

#: A sweep of any protocol.
AnySweep = Union[Sweep, PassiveSweep, HarmSweep]


def sweep_from_dict(data: Mapping[str, Any]) -> AnySweep:
    """The sweep of a file's table: the class of the protocol its ``protocol`` key names
    (default ``"active"``: a :class:`Sweep`).

    Raises:
        ValueError: An unknown protocol, or what the sweep's own ``from_dict`` rejects.
    """
    if not isinstance(data, Mapping):
        raise ValueError("a sweep is a table/mapping")
    name = data.get("protocol", DEFAULT_PROTOCOL)
    try:
        protocol = protocol_named(name)
    except ValueError:
        raise ValueError(f"sweep {data.get('name', '?')!r}: unknown protocol {name!r}; use one of "
                         f"{tuple(PROTOCOLS)}") from None
    return protocol.sweep_class.from_dict(data)


def load_sweep(path: str | Path) -> AnySweep:
    """Read a sweep file (``.toml``, ``.yaml`` or ``.yml``), active or passive (its ``protocol``)."""
    path = Path(path)
    if path.suffix in (".yaml", ".yml"):
        data = load_yaml().safe_load(path.read_text())
    elif path.suffix == ".toml":
        with path.open("rb") as f:
            data = tomllib.load(f)
    else:
        raise ValueError(f"{path}: a sweep file ends in .toml, .yaml or .yml")
    if not isinstance(data, Mapping):
        raise ValueError(f"{path}: a sweep file holds one table/mapping")
    return sweep_from_dict(data)


def _sweep_dir() -> Any:
    return resources.files("galilai_detect.bench").joinpath("sweeps")


def shipped_sweeps() -> dict[str, AnySweep]:
    """The sweeps shipped with the package (the paper's panes, the passive sweeps, and their
    ``-quick`` variants)."""
    out = {}
    for entry in sorted(_sweep_dir().iterdir(), key=lambda e: e.name):
        if entry.name.endswith(".toml"):
            sweep = sweep_from_dict(tomllib.loads(entry.read_text()))
            if sweep.name != entry.name[: -len(".toml")]:
                raise ValueError(f"shipped sweep file {entry.name} is named {sweep.name!r} inside")
            out[sweep.name] = sweep
    return out


def resolve_sweep(name_or_path: str | Path) -> AnySweep:
    """A shipped sweep by name, or a sweep file by path."""
    text = str(name_or_path)
    path = Path(text)
    if path.suffix in (".toml", ".yaml", ".yml") or path.exists():
        if not path.exists():
            raise ValueError(f"no sweep file {text}")
        return load_sweep(path)
    shipped = shipped_sweeps()
    if text not in shipped:
        raise ValueError(f"no shipped sweep {text!r} and no such file; `galilai bench list` shows: {sorted(shipped)}")
    return shipped[text]


