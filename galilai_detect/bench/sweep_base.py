"""What every sweep shares, whatever its protocol: detectors, seeds, identity, files.

A sweep (active: :class:`~galilai_detect.bench.active_sweep.Sweep`; passive:
:class:`~galilai_detect.bench.passive_sweep.PassiveSweep`; harm:
:class:`~galilai_detect.bench.harm_sweep.HarmSweep`) is a frozen dataclass deriving from
:class:`SweepBase`, which gives it the one rule for choosing detectors and seeds
(:meth:`SweepBase.select`), for its identity (the SHA-256 of its canonical content, name and
description left out) and for writing it as TOML or YAML. :class:`DetectorSpec` names a detector
and its parameters; the ``check_*`` helpers validate the fields several protocols have. Which class
reads a sweep file is the protocols' business (:mod:`~galilai_detect.bench.protocols`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Iterable, Mapping, Sequence, Sized
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import tomli_w

from galilai_detect.jsonable import to_jsonable

__all__ = ["DetectorSpec", "SweepBase", "canonical_json", "check_name_and_env", "check_detectors", "check_seeds",
           "check_env_kwargs", "check_values", "load_yaml", "MAX_SEED", "MAX_SEEDS"]

#: The largest seed a sweep may hold. The seeding scheme (:mod:`galilai_detect.seeding`) takes any
#: non-negative int, but the store keeps a row's seed in an SQLite ``INTEGER`` (signed 64 bits).
MAX_SEED = 2**63 - 1
#: The most seeds a sweep may hold: each is a fit per detector, so a count beyond it is a typo, and
#: building its list would exhaust memory before any cell ran.
MAX_SEEDS = 100_000
#: What a detector of a sweep can be fitted on (:attr:`DetectorSpec.fit`).
FIT_SOURCES = ("envs", "distribution")


def canonical_json(value: Any) -> str:
    """Sorted, compact JSON: the same content always gives the same text.

    Raises:
        ValueError: ``value`` holds something without a plain form (:func:`~galilai_detect.jsonable.to_jsonable`).
    """
    return json.dumps(to_jsonable(value), sort_keys=True, separators=(",", ":"), allow_nan=True)



@dataclass(frozen=True)
class DetectorSpec:
    """One detector of a sweep.

    Attributes:
        name: Registry name (``"galilai"``, ``"pnn"``) or ``"package.module:Class"``.
        params: Constructor keyword arguments, plain data (numbers, strings, lists, tables; a
            dataclass given here is stored as the table of its fields). The built-in detectors
            take their search settings as tables: ``{"search": {"n_plans": 8}}``.
        label: How results and plots name it (default: ``name``); unique within a sweep.
        fit: What the detector is fitted on: ``"envs"`` (default), the sweep's training envs
            and, with probes, calibrated on the sweep's shared probes; or ``"distribution"``,
            the :class:`~galilai_envs.TaskDistribution` of the seen factor over the training
            values' range, so the detector places its own training envs and draws its own
            probes, as ``detector.fit(dist)`` does for a user (the shared probes go unused).
    """

    name: str
    params: Mapping[str, Any] = field(default_factory=dict)
    label: str | None = None
    fit: str = "envs"

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"a detector needs a non-empty name, got {self.name!r}")
        if not isinstance(self.params, Mapping):
            raise ValueError(f"detector {self.name!r}: params must be a table/dict, got {self.params!r}")
        try:
            object.__setattr__(self, "params", to_jsonable(self.params))
        except ValueError as e:
            raise ValueError(f"detector {self.name!r}: params must be plain data: {e}") from None
        if self.label is not None and (not isinstance(self.label, str) or not self.label):
            raise ValueError(f"detector {self.name!r}: label must be a non-empty string")
        if self.fit not in FIT_SOURCES:
            raise ValueError(f"detector {self.name!r}: fit must be one of {list(FIT_SOURCES)}, got {self.fit!r}")

    @property
    def key(self) -> str:
        """The label results are stored under."""
        return self.label or self.name

    def summary(self) -> str:
        """One phrase naming the detector: ``"knn"``, or ``"pedm-error: pedm, score='error'"``
        (label, then name and params when they say more than the label)."""
        params = ", ".join(f"{k}={_phrase(v)}" for k, v in self.params.items())
        what = ", ".join(p for p in (self.name if self.name != self.key else "", params) if p)
        return f"{self.key}: {what}" if what else self.key

    def config_id(self) -> str:
        """SHA-256 of the canonical name and params (not the label): what the detector computes."""
        what: dict[str, Any] = {"name": self.name, "params": self.params}
        if self.fit != "envs":  # (absent when default: the ids of earlier stores stay valid)
            what["fit"] = self.fit
        return hashlib.sha256(canonical_json(what).encode()).hexdigest()

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": self.name, "params": to_jsonable(self.params)}
        if self.label is not None:
            out["label"] = self.label
        if self.fit != "envs":
            out["fit"] = self.fit
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | str) -> "DetectorSpec":
        if isinstance(data, str):
            return cls(data)
        unknown = set(data) - {"name", "params", "label", "fit"}
        if unknown:
            raise ValueError(f"detector entry: unknown keys {sorted(unknown)}; known: fit, label, name, params")
        if "name" not in data:
            raise ValueError("detector entry: missing 'name'")
        return cls(data["name"], data.get("params", {}) or {}, data.get("label"), data.get("fit", "envs"))


def _phrase(value: Any) -> str:
    """A parameter's value as a sweep file would read: tables in braces, strings quoted."""
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{k}={_phrase(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_phrase(v) for v in value) + "]"
    return repr(value)


def check_name_and_env(name: object, env_id: object) -> None:
    """``ValueError`` unless a sweep's ``name`` and ``env_id`` are non-empty strings."""
    if not isinstance(name, str) or not name:
        raise ValueError("a sweep needs a non-empty name")
    if not isinstance(env_id, str) or not env_id:
        raise ValueError(f"sweep {name!r}: needs an env id")


def check_detectors(sweep_name: str, detectors: Sequence[Any]) -> tuple[DetectorSpec, ...]:
    """A sweep's detectors (specs or their tables) as :class:`DetectorSpec`s with distinct labels;
    ``ValueError`` otherwise."""
    dets = tuple(d if isinstance(d, DetectorSpec) else DetectorSpec.from_dict(d) for d in detectors)
    if not dets:
        raise ValueError(f"sweep {sweep_name!r}: needs at least one detector")
    keys = [d.key for d in dets]
    if len(set(keys)) != len(keys):
        raise ValueError(f"sweep {sweep_name!r}: detector labels repeat ({keys}); give each a unique 'label'")
    return dets


def check_seeds(sweep_name: str, seeds: object) -> tuple[int, ...]:
    """A sweep's ``seeds`` (a count or a list) as a tuple of distinct non-negative ints; ``ValueError`` otherwise."""
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        if seeds > MAX_SEEDS:
            raise ValueError(f"sweep {sweep_name!r}: {seeds} seeds is more than a sweep may hold ({MAX_SEEDS:,}: each "
                             "seed is a fit of every detector)")
        seeds = range(seeds)
    elif isinstance(seeds, Sized) and len(seeds) > MAX_SEEDS:
        raise ValueError(f"sweep {sweep_name!r}: {len(seeds)} seeds is more than a sweep may hold ({MAX_SEEDS:,})")
    try:
        out = tuple(seeds)  # type: ignore[call-overload]
    except TypeError:
        out = ()
    bad = [s for s in out if isinstance(s, bool) or not isinstance(s, int) or s < 0]
    if not out or bad:
        got = f", got {bad[0]!r}" if bad else ""
        raise ValueError(f"sweep {sweep_name!r}: seeds must be a positive count or a list of non-negative ints{got}")
    big = [s for s in out if s > MAX_SEED]
    if big:
        raise ValueError(f"sweep {sweep_name!r}: seed {big[0]} is too large: seeds run from 0 to {MAX_SEED} "
                         "(2**63 - 1, the largest integer the results store keeps)")
    if len(set(out)) != len(out):
        raise ValueError(f"sweep {sweep_name!r}: seeds repeat: {out}")
    return out


def check_env_kwargs(sweep_name: str, env_kwargs: object) -> dict[str, Any]:
    """A sweep's ``env_kwargs`` as plain data; ``ValueError`` unless it is a table that leaves the
    factors (``do``, ``randomize``) to the sweep."""
    if not isinstance(env_kwargs, Mapping):
        raise ValueError(f"sweep {sweep_name!r}: env_kwargs must be a table/dict")
    if any(k in env_kwargs for k in ("do", "randomize")):
        raise ValueError(f"sweep {sweep_name!r}: env_kwargs may not set 'do' or 'randomize'; the sweep sets the factors")
    return to_jsonable(env_kwargs)


def check_values(values: Iterable[Any], what: str) -> tuple[float, ...]:
    """Factor values as distinct finite floats, at least one; ``ValueError`` naming ``what`` otherwise."""
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{what}: values must be numbers, got {v!r}")
        if not math.isfinite(v):
            raise ValueError(f"{what}: values must be finite, got {v!r}")
        out.append(float(v))
    if not out:
        raise ValueError(f"{what}: needs at least one value")
    if len(set(out)) != len(out):
        raise ValueError(f"{what}: values repeat: {out}")
    return tuple(out)


def load_yaml() -> Any:
    """The ``yaml`` module (PyYAML), or ``ValueError`` saying how to install it."""
    try:
        import yaml
    except ImportError as e:
        raise ValueError("YAML sweep files need PyYAML: pip install pyyaml (or use TOML)") from e
    return yaml


class SweepBase:
    """What every sweep does with its detectors, seeds, identity and files. A sweep is a frozen
    dataclass deriving from this with ``name``, ``description``, ``detectors``, ``seeds``,
    ``env_kwargs`` and a ``to_dict()`` giving its file layout; ``protocol`` names its protocol
    (:mod:`~galilai_detect.bench.protocols`)."""

    #: The name of the sweep's protocol (``"active"``, ``"passive"``).
    protocol: ClassVar[str]
    #: The keys of the sweep's content that :meth:`task_identity` leaves out.
    not_in_task: ClassVar[tuple[str, ...]] = ("detectors", "seeds")
    name: str
    detectors: tuple[DetectorSpec, ...]
    seeds: tuple[int, ...]

    def to_dict(self) -> dict[str, Any]:  # pragma: no cover - every sweep defines it
        raise NotImplementedError

    def _check_shared_fields(self) -> None:
        """Check the name and env id, and set the detectors, seeds and ``env_kwargs`` to their
        checked forms (``ValueError`` naming what is wrong): the first step of every sweep's
        ``__post_init__``."""
        check_name_and_env(self.name, getattr(self, "env_id", None))
        for name, check in (("detectors", check_detectors), ("seeds", check_seeds), ("env_kwargs", check_env_kwargs)):
            object.__setattr__(self, name, check(self.name, getattr(self, name)))

    def detector(self, key: str) -> DetectorSpec:
        for d in self.detectors:
            if d.key == key:
                return d
        raise KeyError(key)

    def select(self, detectors: Sequence[str] | None = None, n_seeds: int | None = None) -> Any:
        """A copy restricted to some detectors and/or with seeds ``0..n_seeds-1``.

        A detector is chosen by its label (``key``); a name that is no detector's label chooses
        every detector of that name (``"galilai"`` is the label of the calibrated GalilAI in the
        shipped sweeps, ``"galilai-paper"`` that of the paper's verdict).
        """
        out = self
        if detectors:
            def matches(n: str) -> list[DetectorSpec]:
                by_key = [d for d in self.detectors if d.key == n]
                return by_key or [d for d in self.detectors if d.name == n]

            missing = [n for n in detectors if not matches(n)]
            if missing:
                raise ValueError(f"sweep {self.name!r} has no detector {missing}; it has {[d.key for d in self.detectors]}")
            picked = {d.key for n in detectors for d in matches(n)}
            out = dataclasses.replace(out, detectors=tuple(d for d in self.detectors if d.key in picked))  # type: ignore[type-var]
        if n_seeds is not None:
            if n_seeds < 1:
                raise ValueError("--seeds must be at least 1")
            out = dataclasses.replace(out, seeds=check_seeds(self.name, n_seeds))  # type: ignore[type-var]
        return out

    def content(self) -> dict[str, Any]:
        """Everything that determines the results (the name and description do not)."""
        d = self.to_dict()
        d.pop("name")
        d.pop("description", None)
        return d

    def identity(self) -> str:
        """SHA-256 hex digest of the canonical (sorted JSON) content."""
        return hashlib.sha256(canonical_json(self.content()).encode()).hexdigest()

    def task_identity(self) -> str:
        """The identity without the :attr:`not_in_task` parts (the detectors and seeds, and what
        else a protocol's cells hold). The store keys a row by it, the detector's
        :meth:`DetectorSpec.config_id`, the seed and the cell, so sweeps that differ only in
        those parts share the rows they have in common."""
        d = self.content()
        for key in self.not_in_task:
            d.pop(key)
        return hashlib.sha256(canonical_json(d).encode()).hexdigest()

    def to_toml(self) -> str:
        """TOML text that :func:`~galilai_detect.bench.sweep.load_sweep` reads back to an equal sweep.

        Raises:
            ValueError: A value TOML cannot hold (``None``: leave the parameter out instead).
        """
        d = self.to_dict()
        if self.seeds == tuple(range(len(self.seeds))):
            d["seeds"] = len(self.seeds)  # the short form of seeds 0 ... N-1
        if not d["env_kwargs"]:
            del d["env_kwargs"]  # an empty table: the default
        try:
            return tomli_w.dumps(d)
        except TypeError as e:
            raise ValueError(f"sweep {self.name!r} cannot be written as TOML ({e}); TOML has no null: leave a "
                             "parameter out to get its default, or save as YAML") from None

    def save(self, path: str | Path) -> Path:
        """Write the sweep as TOML (``.toml``) or YAML (``.yaml``/``.yml``, needs PyYAML)."""
        path = Path(path)
        if path.suffix in (".yaml", ".yml"):
            path.write_text(load_yaml().safe_dump(self.to_dict(), sort_keys=False))
        else:
            path.write_text(self.to_toml())
        return path
