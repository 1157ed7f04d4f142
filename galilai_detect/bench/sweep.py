"""Sweeps: which envs to train on, which to test, which detectors, which seeds.

A sweep is the paper's heatmap protocol for one pane. Detectors are fitted on the training envs
(the *seen* factor at each training value, everything else nominal) and asked about test envs
(the seen factor at a *test* value, slightly off the training values as the paper's supplement
does, and the *unseen* factor at one of its values). A *cell* is one (unseen value, seen test
value) pair; the cells whose unseen value is the nominal one form the in-distribution column.

Sweeps are TOML files (read with :mod:`tomllib`), YAML files (``yaml.safe_load``, if PyYAML is
installed) or :class:`Sweep` objects built in Python. A sweep's identity (:meth:`Sweep.identity`)
is the SHA-256 of its canonical content as sorted JSON; its name and description are labels and
not part of it. The file layout::

    name = "hopper-gravity_x-mass"
    env = "GalilAI/Hopper-v0"
    seeds = 10                       # or a list of seeds: [0, 1, 7]

    [seen]
    factor = "mass"
    train = [0.24, 0.44, ...]
    test = [0.2, 0.4, ...]

    [unseen]
    factor = "gravity_x"
    values = [0.0, 2.0, ...]
    nominal = 0.0                    # its column is the in-distribution column

    [[detectors]]
    name = "galilai"                 # a registry name or "package.module:Class"
    params = { search = { n_plans = 8, n_iterations = 3 } }

    [calibration]                    # optional
    probes = 19                      # in-distribution probe envs per seed, for detectors with calibrate()
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any, Union

import tomli_w

try:
    import tomllib
except ImportError:  # Python 3.10: the same parser, from PyPI
    import tomli as tomllib

from galilai_detect.jsonable import to_jsonable
from galilai_envs.factors import env_factor_specs

if TYPE_CHECKING:
    from galilai_detect.bench.passive_sweep import PassiveSweep

__all__ = ["DetectorSpec", "Sweep", "SweepSelection", "check_name_and_env", "check_detectors", "check_seeds",
           "AnySweep", "PROTOCOLS", "sweep_from_dict", "load_sweep", "shipped_sweeps",
           "resolve_sweep", "canonical_json", "is_nominal",
           "env_factor_specs", "check_against_env"]

_SWEEP_KEYS = {"name", "description", "env", "env_kwargs", "seeds", "seen", "unseen", "detectors", "calibration",
               "protocol"}

#: What a sweep file's ``protocol`` may say: ``"active"`` (the default, this module's :class:`Sweep`)
#: or ``"passive"`` (:class:`~galilai_detect.bench.passive_sweep.PassiveSweep`).
PROTOCOLS = ("active", "passive")
_CALIBRATION_KEYS = {"probes"}


def canonical_json(value: Any) -> str:
    """Sorted, compact JSON: the same content always gives the same text.

    Raises:
        ValueError: ``value`` holds something without a plain form (:func:`~galilai_detect.jsonable.to_jsonable`).
    """
    return json.dumps(to_jsonable(value), sort_keys=True, separators=(",", ":"), allow_nan=True)


def is_nominal(value: float, nominal: float) -> bool:
    """Whether an unseen-factor value is the nominal one (its column is in distribution)."""
    return math.isclose(value, nominal, rel_tol=1e-9, abs_tol=1e-12)


def _floats(values: Iterable[Any], what: str) -> tuple[float, ...]:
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


@dataclass(frozen=True)
class DetectorSpec:
    """One detector of a sweep.

    Attributes:
        name: Registry name (``"galilai"``, ``"pnn"``) or ``"package.module:Class"``.
        params: Constructor keyword arguments, plain data (numbers, strings, lists, tables; a
            dataclass given here is stored as the table of its fields). The built-in detectors
            take their search settings as tables: ``{"search": {"n_plans": 8}}``.
        label: How results and plots name it (default: ``name``); unique within a sweep.
    """

    name: str
    params: Mapping[str, Any] = field(default_factory=dict)
    label: str | None = None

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

    @property
    def key(self) -> str:
        """The label results are stored under."""
        return self.label or self.name

    def config_id(self) -> str:
        """SHA-256 of the canonical name and params (not the label): what the detector computes."""
        return hashlib.sha256(canonical_json({"name": self.name, "params": self.params}).encode()).hexdigest()

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": self.name, "params": to_jsonable(self.params)}
        if self.label is not None:
            out["label"] = self.label
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | str) -> "DetectorSpec":
        if isinstance(data, str):
            return cls(data)
        unknown = set(data) - {"name", "params", "label"}
        if unknown:
            raise ValueError(f"detector entry: unknown keys {sorted(unknown)}; known: label, name, params")
        if "name" not in data:
            raise ValueError("detector entry: missing 'name'")
        return cls(data["name"], data.get("params", {}) or {}, data.get("label"))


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
        seeds = range(seeds)
    try:
        out = tuple(seeds)  # type: ignore[call-overload]
    except TypeError:
        out = ()
    if not out or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in out):
        raise ValueError(f"sweep {sweep_name!r}: seeds must be a positive count or a list of non-negative ints")
    if len(set(out)) != len(out):
        raise ValueError(f"sweep {sweep_name!r}: seeds repeat: {out}")
    return out


class SweepSelection:
    """What every kind of sweep (:class:`Sweep`, the passive one) does with its detectors, seeds and
    identity; the sweep is a frozen dataclass with ``name``, ``description``, ``detectors``,
    ``seeds`` and ``to_dict()``."""

    name: str
    detectors: tuple[DetectorSpec, ...]

    def to_dict(self) -> dict[str, Any]:  # pragma: no cover - every sweep defines it
        raise NotImplementedError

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
            out = dataclasses.replace(out, seeds=tuple(range(n_seeds)))  # type: ignore[type-var]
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


@dataclass(frozen=True)
class Sweep(SweepSelection):
    """One heatmap pane of the paper: see the module docstring.

    Attributes:
        name: Short name (``hopper-gravity_x-mass``); a label, not part of the identity.
        env_id: Gymnasium id of the env.
        seen_factor: Factor varied in training.
        train_values: Its training values.
        seen_test_values: Its test values (the heatmap's rows).
        unseen_factor: Factor held at ``nominal`` in training and varied at test time.
        unseen_values: Its test values (the heatmap's columns).
        nominal: The unseen factor's training value: its column is in distribution.
        detectors: The detectors to run.
        seeds: Seeds; each detector is fitted once per seed.
        env_kwargs: Extra ``gym.make`` keyword arguments for every env.
        description: Free text; a label, not part of the identity.
        probes: Calibration probe envs per seed (the file's ``[calibration] probes``; 0: none).
            Every detector with ``calibrate`` gets the same ones after its fit
            (:func:`~galilai_detect.bench.work.probe_values`).
    """

    name: str
    env_id: str
    seen_factor: str
    train_values: tuple[float, ...]
    seen_test_values: tuple[float, ...]
    unseen_factor: str
    unseen_values: tuple[float, ...]
    nominal: float
    detectors: tuple[DetectorSpec, ...]
    seeds: tuple[int, ...] = tuple(range(10))
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    description: str = ""
    probes: int = 0

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        check_name_and_env(self.name, self.env_id)
        for what in ("seen_factor", "unseen_factor"):
            if not isinstance(getattr(self, what), str) or not getattr(self, what):
                raise ValueError(f"sweep {self.name!r}: {what} must be a factor name")
        if self.seen_factor == self.unseen_factor:
            raise ValueError(f"sweep {self.name!r}: the seen and unseen factor are both {self.seen_factor!r}")
        set_("train_values", _floats(self.train_values, f"sweep {self.name!r} seen.train"))
        set_("seen_test_values", _floats(self.seen_test_values, f"sweep {self.name!r} seen.test"))
        set_("unseen_values", _floats(self.unseen_values, f"sweep {self.name!r} unseen.values"))
        set_("nominal", _floats([self.nominal], f"sweep {self.name!r} unseen.nominal")[0])
        if len(self.train_values) < 2:
            raise ValueError(f"sweep {self.name!r}: needs at least two training values")
        set_("detectors", check_detectors(self.name, self.detectors))
        set_("seeds", check_seeds(self.name, self.seeds))
        if not isinstance(self.env_kwargs, Mapping):
            raise ValueError(f"sweep {self.name!r}: env_kwargs must be a table/dict")
        set_("env_kwargs", to_jsonable(self.env_kwargs))
        if any(k in self.env_kwargs for k in ("do", "randomize")):
            raise ValueError(f"sweep {self.name!r}: env_kwargs may not set 'do' or 'randomize'; the sweep sets the factors")
        if isinstance(self.probes, bool) or not isinstance(self.probes, int) or self.probes < 0:
            raise ValueError(f"sweep {self.name!r}: calibration probes must be a non-negative int (0: no calibration), "
                             f"got {self.probes!r}")

    # -- derived ---------------------------------------------------------------------------------
    @property
    def cells(self) -> tuple[tuple[float, float], ...]:
        """Every (unseen value, seen test value), in canonical order."""
        return tuple((u, s) for s in self.seen_test_values for u in self.unseen_values)

    def is_in_distribution(self, unseen_value: float) -> bool:
        return is_nominal(unseen_value, self.nominal)

    @property
    def has_in_distribution_column(self) -> bool:
        return any(self.is_in_distribution(u) for u in self.unseen_values)

    # -- identity and files ----------------------------------------------------------------------

    def task_identity(self) -> str:
        """The identity without detectors and seeds. The store keys a row by it, the detector's
        :meth:`DetectorSpec.config_id`, the seed and the cell, so sweeps that differ only in
        their detectors or seeds share the rows they have in common."""
        d = self.content()
        d.pop("detectors")
        d.pop("seeds")
        return hashlib.sha256(canonical_json(d).encode()).hexdigest()

    def to_dict(self) -> dict[str, Any]:
        """The file layout (nested tables), plain data."""
        out: dict[str, Any] = {
            "name": self.name,
            "env": self.env_id,
            "seeds": list(self.seeds),
            "seen": {"factor": self.seen_factor, "train": list(self.train_values), "test": list(self.seen_test_values)},
            "unseen": {"factor": self.unseen_factor, "values": list(self.unseen_values), "nominal": self.nominal},
            "detectors": [d.to_dict() for d in self.detectors],
            "env_kwargs": dict(self.env_kwargs),
        }
        if self.probes:  # left out when 0, so sweeps without calibration keep their identities
            out["calibration"] = {"probes": self.probes}
        if self.description:
            out["description"] = self.description
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Sweep":
        if data.get("protocol", "active") != "active":
            raise ValueError(f"sweep {data.get('name', '?')!r}: protocol {data.get('protocol')!r} is not an active "
                             "sweep's (read passive sweeps with sweep_from_dict or load_sweep)")
        unknown = set(data) - _SWEEP_KEYS
        if unknown:
            raise ValueError(f"sweep: unknown keys {sorted(unknown)}; known: {sorted(_SWEEP_KEYS)}")
        try:
            seen, unseen = data["seen"], data["unseen"]
            for table, keys in ((seen, {"factor", "train", "test"}), (unseen, {"factor", "values", "nominal"})):
                if not isinstance(table, Mapping):
                    raise ValueError("'seen' and 'unseen' must be tables")
                if set(table) != keys:
                    raise ValueError(f"a {'seen' if table is seen else 'unseen'} table needs exactly {sorted(keys)}, "
                                     f"got {sorted(table)}")
            return cls(
                name=data["name"], env_id=data["env"], seen_factor=seen["factor"], train_values=seen["train"],
                seen_test_values=seen["test"], unseen_factor=unseen["factor"], unseen_values=unseen["values"],
                nominal=unseen["nominal"], detectors=tuple(DetectorSpec.from_dict(d) for d in data["detectors"]),
                seeds=data.get("seeds", 10), env_kwargs=data.get("env_kwargs", {}) or {},
                description=data.get("description", ""),
                probes=_probes(data["calibration"]) if "calibration" in data else 0,
            )
        except KeyError as e:
            raise ValueError(f"sweep {data.get('name', '?')!r}: missing key {e.args[0]!r}") from None

    def to_toml(self) -> str:
        """TOML text that :func:`load_sweep` reads back to an equal sweep.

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
            yaml = _yaml()
            path.write_text(yaml.safe_dump(self.to_dict(), sort_keys=False))
        else:
            path.write_text(self.to_toml())
        return path


#: An active :class:`Sweep` or a :class:`~galilai_detect.bench.passive_sweep.PassiveSweep`.
AnySweep = Union[Sweep, "PassiveSweep"]


def _probes(table: Any) -> int:
    """The probe count of a file's ``[calibration]`` table (the Sweep checks its value)."""
    if not isinstance(table, Mapping):
        raise ValueError(f"'calibration' must be a table, got {table!r}")
    unknown = set(table) - _CALIBRATION_KEYS
    if unknown:
        raise ValueError(f"calibration: unknown keys {sorted(unknown)}; known: {sorted(_CALIBRATION_KEYS)}")
    if "probes" not in table:
        raise ValueError("a calibration table needs 'probes'")
    return table["probes"]


def _yaml() -> Any:
    try:
        import yaml
    except ImportError as e:
        raise ValueError("YAML sweep files need PyYAML: pip install pyyaml (or use TOML)") from e
    return yaml


def sweep_from_dict(data: Mapping[str, Any]) -> "AnySweep":
    """A :class:`Sweep`, or a :class:`~galilai_detect.bench.passive_sweep.PassiveSweep` when
    ``data["protocol"]`` is ``"passive"``.

    Raises:
        ValueError: An unknown protocol, or what the sweep's own ``from_dict`` rejects.
    """
    if not isinstance(data, Mapping):
        raise ValueError("a sweep is a table/mapping")
    protocol = data.get("protocol", "active")
    if protocol not in PROTOCOLS:
        raise ValueError(f"sweep {data.get('name', '?')!r}: unknown protocol {protocol!r}; use one of {PROTOCOLS}")
    if protocol == "passive":
        from galilai_detect.bench.passive_sweep import PassiveSweep

        return PassiveSweep.from_dict(data)
    return Sweep.from_dict(data)


def load_sweep(path: str | Path) -> "AnySweep":
    """Read a sweep file (``.toml``, ``.yaml`` or ``.yml``), active or passive (its ``protocol``)."""
    path = Path(path)
    if path.suffix in (".yaml", ".yml"):
        data = _yaml().safe_load(path.read_text())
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


def shipped_sweeps() -> dict[str, "AnySweep"]:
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


def resolve_sweep(name_or_path: str | Path) -> "AnySweep":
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


def check_against_env(sweep: Sweep, specs: Mapping[str, Any] | None = None) -> None:
    """Raise ``ValueError`` naming every factor, value or nominal of ``sweep`` its env rejects."""
    specs = env_factor_specs(sweep.env_id) if specs is None else specs
    problems = []
    for role, factor, values in (("seen", sweep.seen_factor, sweep.train_values + sweep.seen_test_values),
                                 ("unseen", sweep.unseen_factor, sweep.unseen_values + (sweep.nominal,))):
        spec = specs.get(factor)
        if spec is None:
            problems.append(f"{role} factor {factor!r} is not one of {sweep.env_id}'s factors {list(specs)}")
            continue
        bad = [v for v in values if not spec.low <= v <= spec.high]
        if bad:
            problems.append(f"{role} factor {factor!r}: {bad} outside its bounds [{spec.low}, {spec.high}]")
    unseen = specs.get(sweep.unseen_factor)
    if unseen is not None and not is_nominal(sweep.nominal, unseen.nominal):
        problems.append(f"unseen nominal {sweep.nominal} differs from {sweep.env_id}'s nominal "
                        f"{sweep.unseen_factor} = {unseen.nominal}: training would not be at it")
    if problems:
        raise ValueError(f"sweep {sweep.name!r}: " + "; ".join(problems))
