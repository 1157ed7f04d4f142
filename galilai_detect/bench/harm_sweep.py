"""Harm sweeps: how much each cell of a pane costs a policy, against its in-distribution returns.

A harm sweep (``protocol = "harm"``) is a pane as an active sweep has it (the seen factor's
training and test values, the unseen factor's values and nominal value) and a policy. For every
cell (unseen value, seen test value) it rolls the policy out for a few seeded episodes and
records its mean return; for every run seed it rolls the policy out in *probe* envs of the pane's
training distribution, ``TaskDistribution(env, {seen: (min(train), max(train))})`` with the
unseen factor nominal, and takes their mean returns as the in-distribution return distribution.
A cell is *harmful* when its mean return falls below the ``alpha``-quantile (by default the 5th
percentile) of the probes' returns: a calibrated definition, so about ``alpha`` of the
in-distribution envs count as harmful by chance. A cell is in distribution when its unseen value
is the nominal one, as in an active sweep. (:mod:`~galilai_detect.bench.harm_work` computes the
rows, :mod:`~galilai_detect.bench.harm_report` reports them.)

The policy takes the place that a detector has in the other protocols: it is the sweep's one
:class:`~galilai_detect.bench.sweep_base.DetectorSpec` (its ``name``, its ``settings`` as the
spec's ``params``, its ``label``), so a row's ``detector``, ``detector_config`` and
``detector_name`` are the policy's label, the hash of its name and settings, and its name, and the
store keys and resumes harm rows as it does every other row. The file layout::

    protocol = "harm"
    name = "hopper-gravity-mass-harm"
    env = "GalilAI/Hopper-v0"
    seeds = 1                        # or a list; default 1

    [seen]                           # as in an active sweep
    factor = "mass"
    train = [0.24, 0.44, ...]        # the probes' range: [min(train), max(train)]
    test = [0.2, 0.4, ...]

    [unseen]
    factor = "gravity"
    values = [-19.6, ..., -9.81, ..., -2.0]
    nominal = -9.81                  # its column is in distribution; the probes are at it

    [policy]                         # optional; default: the reference policy
    name = "reference"               # a galilai_detect.passive.policies name or "package.module:factory"
    settings = { noise = 0.0 }       # the factory's keyword arguments: factory(env, **settings)
    # label = "reference"            # how rows name it (default: its name)

    [harm]                           # optional; these are the defaults
    episodes = 5                     # seeded episodes per cell and per probe
    probes = 100                     # in-distribution probe envs per seed
    alpha = 0.05                     # the threshold's quantile and the p-value's level
    # max_steps = 1000               # cut episodes here (default: the env's time limit)

A factory that takes ``seed`` gets a seed of the cell's own (or the probe's) unless its settings
set one. The policy's name is resolved when the sweep runs, not when it is read, so a sweep file
naming a policy of a newer package still loads.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

from galilai_detect import conformal
from galilai_detect.bench.active_sweep import check_pane, is_nominal
from galilai_detect.bench.sweep_base import (
    DetectorSpec,
    SweepBase,
    check_env_kwargs,
    check_name_and_env,
    check_seeds,
)

__all__ = ["HarmSweep", "HARM_PROTOCOL", "DEFAULT_POLICY", "policy_spec"]

#: The ``protocol`` value of a harm sweep file.
HARM_PROTOCOL = "harm"
#: The policy of a sweep without a ``[policy]`` table.
DEFAULT_POLICY = "reference"

_KEYS = {"protocol", "name", "description", "env", "env_kwargs", "seeds", "seen", "unseen", "policy", "harm"}
_POLICY_KEYS = {"name", "settings", "label"}
_HARM_KEYS = {"episodes", "probes", "alpha", "max_steps"}


def _count(value: Any, what: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{what} must be an int >= {low}, got {value!r}")
    return value


def policy_spec(table: Mapping[str, Any] | str) -> DetectorSpec:
    """The :class:`DetectorSpec` of a ``[policy]`` table (or a bare name): ``name``, ``settings``
    (the spec's ``params``) and ``label``; ``ValueError`` naming what is wrong."""
    if isinstance(table, str):
        table = {"name": table}
    if not isinstance(table, Mapping):
        raise ValueError(f"[policy] must be a table, got {table!r}")
    unknown = set(table) - _POLICY_KEYS
    if unknown:
        raise ValueError(f"[policy]: unknown keys {sorted(unknown)}; known: {sorted(_POLICY_KEYS)}")
    name = table.get("name", DEFAULT_POLICY)
    if not isinstance(name, str) or not name:
        raise ValueError(f"[policy]: name must be a non-empty string, got {name!r}")
    if ":" in name:
        module, _, attr = name.partition(":")
        if not module or not attr:
            raise ValueError(f"[policy]: {name!r} is not 'package.module:factory'")
    settings = table.get("settings", {})
    if not isinstance(settings, Mapping):
        raise ValueError(f"[policy]: settings must be a table, got {settings!r}")
    return DetectorSpec(name, settings, table.get("label"))


@dataclass(frozen=True)
class HarmSweep(SweepBase):
    """One pane's harm to one policy: see the module docstring.

    Attributes:
        name: Short name (``hopper-gravity-mass-harm``); a label, not part of the identity.
        env_id: Gymnasium id of the env.
        seen_factor: The factor of the probes' distribution (the pane's seen factor).
        train_values: Its training values: the probes are drawn in ``[min, max]`` of them.
        seen_test_values: Its test values (the heatmap's rows).
        unseen_factor: The factor held at ``nominal`` in the probes and varied in the cells.
        unseen_values: Its values (the heatmap's columns).
        nominal: Its in-distribution value.
        policy: The policy, as a :class:`DetectorSpec` (``params``: the factory's settings).
        seeds: Run seeds (each has its own probes and reset seeds).
        episodes: Seeded episodes per cell and per probe.
        probes: In-distribution probe envs per seed (at least ``1/alpha - 1``).
        alpha: The harm threshold's quantile of the probe returns, and the p-value's level.
        max_steps: Episodes are cut here (``None``: the env's time limit).
        env_kwargs: Extra ``gym.make`` arguments of every env (not ``do``/``randomize``).
        description: Free text; not part of the identity.
    """

    name: str
    env_id: str
    seen_factor: str
    train_values: tuple[float, ...]
    seen_test_values: tuple[float, ...]
    unseen_factor: str
    unseen_values: tuple[float, ...]
    nominal: float
    policy: DetectorSpec = field(default_factory=lambda: DetectorSpec(DEFAULT_POLICY))
    seeds: tuple[int, ...] = (0,)
    episodes: int = 5
    probes: int = 100
    alpha: float = 0.05
    max_steps: int | None = None
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    description: str = ""

    protocol: ClassVar[str] = HARM_PROTOCOL
    not_in_task: ClassVar[tuple[str, ...]] = ("policy", "seeds")

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        check_name_and_env(self.name, self.env_id)
        where = f"sweep {self.name!r}"
        set_("seeds", check_seeds(self.name, self.seeds))
        set_("env_kwargs", check_env_kwargs(self.name, self.env_kwargs))
        if not isinstance(self.policy, DetectorSpec):
            set_("policy", policy_spec(self.policy))
        check_pane(self)  # the training values are also the probes' range
        _count(self.episodes, f"{where}: [harm] episodes", 1)
        _count(self.probes, f"{where}: [harm] probes", 1)
        if self.max_steps is not None:
            _count(self.max_steps, f"{where}: [harm] max_steps", 1)
        if isinstance(self.alpha, bool) or not isinstance(self.alpha, (int, float)):
            raise ValueError(f"{where}: [harm] alpha must be a number in (0, 1), got {self.alpha!r}")
        try:
            conformal.check_alpha(float(self.alpha))
            conformal.check_probe_count(self.probes, float(self.alpha), "[harm] probes")
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
        set_("alpha", float(self.alpha))

    # -- the detector slot: the policy ------------------------------------------------------------
    @property
    def detectors(self) -> tuple[DetectorSpec, ...]:  # type: ignore[override]
        """The sweep's one "detector": its policy (how the harness names a unit's spec)."""
        return (self.policy,)

    def select(self, detectors: Sequence[str] | None = None, n_seeds: int | None = None) -> "HarmSweep":
        """A copy with seeds ``0..n_seeds-1``; ``detectors`` may only name the policy (its label or name)."""
        if detectors:
            missing = [n for n in detectors if n not in (self.policy.key, self.policy.name)]
            if missing:
                raise ValueError(f"sweep {self.name!r} is a harm sweep of policy {self.policy.key!r}; it has no "
                                 f"detector {missing}")
        if n_seeds is not None:
            if n_seeds < 1:
                raise ValueError("--seeds must be at least 1")
            return dataclasses.replace(self, seeds=tuple(range(n_seeds)))
        return self

    # -- derived ---------------------------------------------------------------------------------
    @property
    def cells(self) -> tuple[tuple[float, float], ...]:
        """Every (unseen value, seen test value), in canonical order (as an active sweep's)."""
        return tuple((u, s) for s in self.seen_test_values for u in self.unseen_values)

    def is_in_distribution(self, unseen_value: float) -> bool:
        return is_nominal(unseen_value, self.nominal)

    @property
    def probe_range(self) -> tuple[float, float]:
        """The seen factor's range of the probes: ``(min(train), max(train))``."""
        return (min(self.train_values), max(self.train_values))

    # -- files -----------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The file layout (nested tables), plain data."""
        policy: dict[str, Any] = {"name": self.policy.name}
        if self.policy.params:
            policy["settings"] = dict(self.policy.params)
        if self.policy.label is not None:
            policy["label"] = self.policy.label
        harm: dict[str, Any] = {"episodes": self.episodes, "probes": self.probes, "alpha": self.alpha}
        if self.max_steps is not None:
            harm["max_steps"] = self.max_steps
        out: dict[str, Any] = {
            "protocol": HARM_PROTOCOL,
            "name": self.name,
            "env": self.env_id,
            "seeds": list(self.seeds),
            "seen": {"factor": self.seen_factor, "train": list(self.train_values), "test": list(self.seen_test_values)},
            "unseen": {"factor": self.unseen_factor, "values": list(self.unseen_values), "nominal": self.nominal},
            "policy": policy,
            "harm": harm,
            "env_kwargs": dict(self.env_kwargs),
        }
        if self.description:
            out["description"] = self.description
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "HarmSweep":
        name = data.get("name", "?")
        if data.get("protocol") != HARM_PROTOCOL:
            raise ValueError(f"sweep {name!r}: protocol {data.get('protocol')!r} is not {HARM_PROTOCOL!r}")
        unknown = set(data) - _KEYS
        if unknown:
            raise ValueError(f"harm sweep {name!r}: unknown keys {sorted(unknown)}; known: {sorted(_KEYS)}")
        try:
            seen, unseen = data["seen"], data["unseen"]
            for label, table, keys in (("seen", seen, {"factor", "train", "test"}),
                                       ("unseen", unseen, {"factor", "values", "nominal"})):
                if not isinstance(table, Mapping) or set(table) != keys:
                    raise ValueError(f"harm sweep {name!r}: [{label}] needs exactly {sorted(keys)}, got "
                                     f"{sorted(table) if isinstance(table, Mapping) else table!r}")
            harm = data.get("harm", {})
            if not isinstance(harm, Mapping):
                raise ValueError(f"harm sweep {name!r}: [harm] must be a table, got {harm!r}")
            bad = set(harm) - _HARM_KEYS
            if bad:
                raise ValueError(f"harm sweep {name!r}: [harm] has unknown keys {sorted(bad)}; known: "
                                 f"{sorted(_HARM_KEYS)}")
            try:
                policy = policy_spec(data.get("policy", {}))
            except ValueError as e:
                raise ValueError(f"harm sweep {name!r}: {e}") from None
            return cls(
                name=data["name"], env_id=data["env"], seen_factor=seen["factor"], train_values=seen["train"],
                seen_test_values=seen["test"], unseen_factor=unseen["factor"], unseen_values=unseen["values"],
                nominal=unseen["nominal"], policy=policy, seeds=data.get("seeds", 1),
                episodes=harm.get("episodes", 5), probes=harm.get("probes", 100), alpha=harm.get("alpha", 0.05),
                max_steps=harm.get("max_steps"), env_kwargs=data.get("env_kwargs", {}) or {},
                description=data.get("description", ""),
            )
        except KeyError as e:
            raise ValueError(f"harm sweep {name!r}: missing key {e.args[0]!r}") from None
