"""Active sweeps: which envs to train on, which to test, which detectors, which seeds.

A sweep is the paper's heatmap protocol for one pane. Detectors are fitted on the training envs
(the *seen* factor at each training value, everything else nominal) and asked about test envs
(the seen factor at a *test* value, slightly off the training values as the paper's supplement
does, and the *unseen* factor at one of its values). A *cell* is one (unseen value, seen test
value) pair; the cells whose unseen value is the nominal one form the in-distribution column.

Sweeps are TOML files (read with :mod:`tomllib`), YAML files (``yaml.safe_load``, if PyYAML is
installed; :mod:`~galilai_detect.bench.sweep` reads both) or :class:`Sweep` objects built in Python. A sweep's identity (:meth:`Sweep.identity`)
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

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from galilai_detect.bench.sweep_base import DetectorSpec, SweepBase, check_values
from galilai_envs.factors import env_factor_specs

__all__ = ["Sweep", "is_nominal", "check_pane", "check_against_env"]

_SWEEP_KEYS = {"name", "description", "env", "env_kwargs", "seeds", "seen", "unseen", "detectors", "calibration",
               "protocol"}
_CALIBRATION_KEYS = {"probes"}


def is_nominal(value: float, nominal: float) -> bool:
    """Whether an unseen-factor value is the nominal one (its column is in distribution)."""
    return math.isclose(value, nominal, rel_tol=1e-9, abs_tol=1e-12)


def check_pane(sweep: Any) -> None:
    """Check the pane fields every sweep over a (seen x unseen) grid has (the active and the harm
    protocol's): two distinct factor names, the values as tuples of floats, at least two training
    values; the checked values are written back into the frozen ``sweep``."""
    where = f"sweep {sweep.name!r}"
    for what in ("seen_factor", "unseen_factor"):
        if not isinstance(getattr(sweep, what), str) or not getattr(sweep, what):
            raise ValueError(f"{where}: {what} must be a factor name")
    if sweep.seen_factor == sweep.unseen_factor:
        raise ValueError(f"{where}: the seen and unseen factor are both {sweep.seen_factor!r}")
    for attr, key in (("train_values", "seen.train"), ("seen_test_values", "seen.test"),
                      ("unseen_values", "unseen.values")):
        object.__setattr__(sweep, attr, check_values(getattr(sweep, attr), f"{where} {key}"))
    object.__setattr__(sweep, "nominal", check_values([sweep.nominal], f"{where} unseen.nominal")[0])
    if len(sweep.train_values) < 2:
        raise ValueError(f"{where}: needs at least two training values")


@dataclass(frozen=True)
class Sweep(SweepBase):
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

    protocol = "active"

    def __post_init__(self) -> None:
        self._check_shared_fields()
        check_pane(self)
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

    # -- files -----------------------------------------------------------------------------------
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
                             "sweep's (read other protocols' sweeps with sweep_from_dict or load_sweep)")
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
