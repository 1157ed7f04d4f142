"""Passive sweeps: the mid-episode protocol of passive detectors, as a file the harness runs.

A passive sweep (``protocol = "passive"``) runs a policy in the task distribution (every factor
nominal), fits each passive detector (:data:`~galilai_detect.registry.PASSIVE_DETECTORS`) on its
training episodes, sets an alarm threshold at a fixed false-alarm rate on held-out calibration
episodes, and scores test episodes in which one factor is shifted at a random step
(:class:`~galilai_envs.ScheduledIntervention`). A *cell* is one (factor, shift size, aggregate):
its row holds the per-step AUROC, AP and FPR@95TPR, the detection delay and the false alarms
(:mod:`~galilai_detect.bench.passive_work`). The file layout::

    protocol = "passive"
    name = "hopper-passive"
    env = "GalilAI/Hopper-v0"
    env_kwargs = { terminate_when_unhealthy = false }
    seeds = 5

    [policy]
    name = "random"              # or "standing" (galilai_detect.passive.policies), "sb3:PATH.zip"
                                 # (with algorithm = "SAC"), or "package.module:factory"
    # params = { noise = 0.1 }   # a factory's keyword arguments: factory(env, **params)

    [episodes]
    train = 50                   # training episodes (the task distribution)
    calibration = 199            # held-out episodes that set the threshold
    test = 100                   # test episodes per factor and shift size
    steps = 500                  # steps per episode (at most)
    shift_step = [50, 400]       # the shift's step, drawn uniformly in this range (inclusive)

    [alarm]
    false_alarm_rate = 0.01
    per = "episode"              # or "step"

    [shifts]                     # per factor: shifted values, multipliers of the nominal value
    mass = { minor = 1.1, severe = 1.5 }
    gravity_x = { minor = 2.0, severe = 8.0, scale = "absolute" }   # values as they are

    [[detectors]]
    name = "gaussian"            # a passive registry name or "package.module:Class"
    params = {}

    [[aggregates]]               # optional; default: raw scores only
    kind = "window_mean"
    window = 10
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from galilai_detect.bench.sweep_base import DetectorSpec, SweepBase
from galilai_detect.jsonable import to_jsonable
from galilai_detect.passive.aggregates import CUSUM, Raw, WindowMean
from galilai_detect.passive.policies import POLICIES
from galilai_envs.factors import env_factor_specs

__all__ = ["PolicySpec", "EpisodeSpec", "AlarmSpec", "ShiftSpec", "AggregateSpec", "PassiveSweep",
           "PASSIVE_PROTOCOL", "SHIFT_SIZES", "check_passive_against_env"]

#: The ``protocol`` value of a passive sweep file.
PASSIVE_PROTOCOL = "passive"
#: The shift sizes every factor of ``[shifts]`` gives, in table order.
SHIFT_SIZES = ("minor", "severe")

_POLICY_NAMES = (f"use 'random', one of {sorted(POLICIES)} (galilai_detect.passive.policies), 'sb3:PATH.zip' "
                 "or 'package.module:factory'")

_KEYS = {"protocol", "name", "description", "env", "env_kwargs", "seeds", "policy", "episodes", "alarm",
         "shifts", "detectors", "aggregates"}


def _int(value: Any, what: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"{what} must be an int >= {low}, got {value!r}")
    return value


def _number(value: Any, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{what} must be a finite number, got {value!r}")
    return float(value)


def _table(value: Any, what: str, keys: set[str], required: set[str]) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ValueError(f"{what} must be a table, got {value!r}")
    unknown = set(value) - keys
    if unknown:
        raise ValueError(f"{what}: unknown keys {sorted(unknown)}; known: {sorted(keys)}")
    missing = required - set(value)
    if missing:
        raise ValueError(f"{what}: missing {sorted(missing)}")
    return value


@dataclass(frozen=True)
class PolicySpec:
    """The policy that acts in every episode.

    Attributes:
        name: ``"random"`` (uniform actions from a seeded generator), ``"sb3:PATH.zip"`` (a
            Stable-Baselines3 checkpoint, acting deterministically), a policy of
            :data:`galilai_detect.passive.policies.POLICIES` by name (``"standing"``) or a
            ``"package.module:factory"``, where ``factory(env)`` returns a callable ``obs -> action``.
        algorithm: The SB3 class of a checkpoint (``"SAC"``, ``"TD3"``, ``"PPO"``, ...); only with ``sb3:``.
        params: Keyword arguments of a factory, ``factory(env, **params)``; only with a factory. A
            factory that takes ``seed`` gets the collection's seed unless ``params`` sets one.
    """

    name: str = "random"
    algorithm: str | None = None
    params: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"policy name must be a non-empty string, got {self.name!r}")
        if self.kind == "sb3":
            if not self.name[4:]:
                raise ValueError("an sb3 policy needs a checkpoint path: 'sb3:PATH.zip'")
            if not isinstance(self.algorithm, str) or not self.algorithm.isidentifier():
                raise ValueError(f"policy {self.name!r}: an sb3 checkpoint needs its algorithm "
                                 f"(algorithm = \"SAC\", \"TD3\", ...), got {self.algorithm!r}")
        elif self.algorithm is not None:
            raise ValueError(f"policy {self.name!r}: 'algorithm' is only for sb3 checkpoints")
        if self.kind == "factory" and ":" in self.name:
            module, _, attr = self.name.partition(":")
            if not module or not attr:
                raise ValueError(f"policy {self.name!r}: {_POLICY_NAMES}")
        if not isinstance(self.params, Mapping):
            raise ValueError(f"policy {self.name!r}: params must be a table, got {self.params!r}")
        if self.params and self.kind != "factory":
            raise ValueError(f"policy {self.name!r}: 'params' are for a factory policy (a name of "
                             "galilai_detect.passive.policies or 'package.module:factory')")
        object.__setattr__(self, "params", to_jsonable(self.params))

    @property
    def kind(self) -> str:
        """``"random"``, ``"sb3"`` or ``"factory"`` (a :data:`~galilai_detect.passive.policies.POLICIES`
        name or a ``"package.module:factory"``)."""
        if self.name == "random":
            return "random"
        if self.name.startswith("sb3:"):
            return "sb3"
        if ":" in self.name or self.name in POLICIES:
            return "factory"
        raise ValueError(f"policy {self.name!r}: {_POLICY_NAMES}")

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": self.name}
        if self.algorithm is not None:
            out["algorithm"] = self.algorithm
        if self.params:
            out["params"] = dict(self.params)
        return out


@dataclass(frozen=True)
class EpisodeSpec:
    """How many episodes of each kind, how long, and where the shift falls.

    Attributes:
        train: Training episodes (>= 1), every factor nominal.
        calibration: Held-out nominal episodes the alarm threshold is set on (>= 1; a rate
            ``alpha`` per episode needs ``1 / alpha - 1`` of them).
        test: Test episodes per factor and shift size (>= 1).
        steps: Steps per episode at most (an episode that terminates earlier is shorter).
        shift_step: ``(low, high)``: the shift's step, drawn uniformly in this inclusive range per
            test episode; ``high < steps``.
    """

    train: int = 50
    calibration: int = 199
    test: int = 100
    steps: int = 500
    shift_step: tuple[int, int] = (50, 400)

    def __post_init__(self) -> None:
        for what in ("train", "calibration", "test", "steps"):
            _int(getattr(self, what), f"episodes.{what}", 1)
        s = self.shift_step
        if not (isinstance(s, (tuple, list)) and len(s) == 2):
            raise ValueError(f"episodes.shift_step must be [low, high], got {s!r}")
        low, high = _int(s[0], "episodes.shift_step low", 1), _int(s[1], "episodes.shift_step high", 1)
        if low > high or high >= self.steps:
            raise ValueError(f"episodes.shift_step [{low}, {high}] must have 1 <= low <= high < steps ({self.steps})")
        object.__setattr__(self, "shift_step", (low, high))

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["shift_step"] = list(self.shift_step)
        return d


@dataclass(frozen=True)
class AlarmSpec:
    """The alarm's calibration: a threshold at ``false_alarm_rate`` per episode (default) or per step."""

    false_alarm_rate: float = 0.01
    per: str = "episode"

    def __post_init__(self) -> None:
        rate = _number(self.false_alarm_rate, "alarm.false_alarm_rate")
        if not 0.0 < rate < 1.0:
            raise ValueError(f"alarm.false_alarm_rate must be in (0, 1), got {rate}")
        if self.per not in ("episode", "step"):
            raise ValueError(f"alarm.per must be 'episode' or 'step', got {self.per!r}")
        object.__setattr__(self, "false_alarm_rate", rate)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class ShiftSpec:
    """One factor's two shift sizes.

    Attributes:
        factor: The factor shifted mid-episode.
        minor: The minor shift, as ``scale`` says.
        severe: The severe shift.
        scale: ``"relative"`` (default): the values multiply the factor's nominal value
            (``mass = {minor = 1.1, severe = 1.5}`` is mass x1.1 and x1.5); ``"absolute"``: they
            are the factor's values themselves (needed for a factor whose nominal value is 0).
    """

    factor: str
    minor: float
    severe: float
    scale: str = "relative"

    def __post_init__(self) -> None:
        if not isinstance(self.factor, str) or not self.factor:
            raise ValueError(f"a shift needs a factor name, got {self.factor!r}")
        for size in SHIFT_SIZES:
            object.__setattr__(self, size, _number(getattr(self, size), f"shifts.{self.factor}.{size}"))
        if self.scale not in ("relative", "absolute"):
            raise ValueError(f"shifts.{self.factor}.scale must be 'relative' or 'absolute', got {self.scale!r}")
        if self.minor == self.severe:
            raise ValueError(f"shifts.{self.factor}: minor and severe are both {self.minor}")

    def value(self, size: str, nominal: float) -> float:
        """The factor's shifted value for ``size`` (``"minor"``/``"severe"``), given its nominal value."""
        given = getattr(self, size)
        return given * nominal if self.scale == "relative" else given

    def to_dict(self) -> dict[str, Any]:
        return {"minor": self.minor, "severe": self.severe, "scale": self.scale}


_AGGREGATES = {"raw": (Raw, set()), "window_mean": (WindowMean, {"window"}), "cusum": (CUSUM, {"drift"})}


@dataclass(frozen=True)
class AggregateSpec:
    """A streaming aggregate the alarm watches: ``raw``, ``window_mean`` (``window``) or ``cusum`` (``drift``).

    Its :attr:`label` (``"raw"``, ``"window_mean(window=10)"``) names its rows.
    """

    kind: str = "raw"
    params: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in _AGGREGATES:
            raise ValueError(f"unknown aggregate {self.kind!r}; use one of {sorted(_AGGREGATES)}")
        cls, keys = _AGGREGATES[self.kind]
        if set(self.params) != keys:
            raise ValueError(f"aggregate {self.kind!r} takes exactly {sorted(keys) or 'no parameters'}, "
                             f"got {sorted(self.params)}")
        object.__setattr__(self, "params", to_jsonable(self.params))
        self.build()  # its own checks (a positive window, a finite drift)

    def build(self) -> Any:
        """The aggregate object (:mod:`galilai_detect.passive.aggregates`)."""
        cls, _ = _AGGREGATES[self.kind]
        return cls(**self.params)

    @property
    def label(self) -> str:
        if not self.params:
            return self.kind
        return f"{self.kind}({', '.join(f'{k}={v}' for k, v in sorted(self.params.items()))})"

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, **self.params}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any] | str) -> "AggregateSpec":
        if isinstance(data, str):
            return cls(data)
        if not isinstance(data, Mapping) or "kind" not in data:
            raise ValueError(f"an aggregate entry is a table with 'kind', got {data!r}")
        return cls(data["kind"], {k: v for k, v in data.items() if k != "kind"})


@dataclass(frozen=True)
class PassiveSweep(SweepBase):
    """A passive sweep: see the module docstring.

    Attributes:
        name: Short name; a label, not part of the identity.
        env_id: Gymnasium id of the env.
        shifts: One :class:`ShiftSpec` per factor (a table ``factor -> {minor, severe}`` is accepted).
        detectors: Passive detectors by registry name or ``"package.module:Class"``, with params.
        policy: The acting policy.
        episodes: Episode counts, length and shift steps.
        alarm: The false-alarm rate the threshold is set at.
        aggregates: The streaming aggregates the alarm is computed on (default: raw scores).
        seeds: Seeds; each detector is fitted once per seed, on that seed's episodes.
        env_kwargs: Extra ``gym.make`` keyword arguments for every env.
        description: Free text; a label.
    """

    name: str
    env_id: str
    shifts: tuple[ShiftSpec, ...]
    detectors: tuple[DetectorSpec, ...]
    policy: PolicySpec = field(default_factory=PolicySpec)
    episodes: EpisodeSpec = field(default_factory=EpisodeSpec)
    alarm: AlarmSpec = field(default_factory=AlarmSpec)
    aggregates: tuple[AggregateSpec, ...] = (AggregateSpec(),)
    seeds: tuple[int, ...] = tuple(range(5))
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    description: str = ""

    protocol = PASSIVE_PROTOCOL
    #: The task identity leaves out the detectors, seeds, shifts and aggregates: it is the env,
    #: policy, episodes and alarm. Rows are keyed by it, the detector, the seed and the cell
    #: (which holds the factor, the size, the shifted value and the aggregate), so adding a
    #: factor, a shift size or an aggregate keeps the rows already computed.
    not_in_task = ("detectors", "seeds", "shifts", "aggregates")

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        self._check_shared_fields()
        shifts = self.shifts
        if isinstance(shifts, Mapping):
            shifts = tuple(ShiftSpec(f, **_table(v, f"shifts.{f}", {"minor", "severe", "scale"}, {"minor", "severe"}))
                           for f, v in shifts.items())
        shifts = tuple(shifts)
        if not shifts or not all(isinstance(s, ShiftSpec) for s in shifts):
            raise ValueError(f"sweep {self.name!r}: needs at least one shift (ShiftSpec or a [shifts] table)")
        factors = [s.factor for s in shifts]
        if len(set(factors)) != len(factors):
            raise ValueError(f"sweep {self.name!r}: shifted factors repeat: {factors}")
        set_("shifts", shifts)
        for what, cls in (("policy", PolicySpec), ("episodes", EpisodeSpec), ("alarm", AlarmSpec)):
            value = getattr(self, what)
            if not isinstance(value, cls):
                raise ValueError(f"sweep {self.name!r}: {what} must be a {cls.__name__}, got {value!r}")
        need = math.ceil(1.0 / self.alarm.false_alarm_rate - 1 - 1e-9)
        if self.alarm.per == "episode" and self.episodes.calibration < need:
            raise ValueError(f"sweep {self.name!r}: a false-alarm rate of {self.alarm.false_alarm_rate} per episode "
                             f"needs at least {need} calibration episodes, got {self.episodes.calibration}")
        aggregates = tuple(a if isinstance(a, AggregateSpec) else AggregateSpec.from_dict(a) for a in self.aggregates)
        labels = [a.label for a in aggregates]
        if not aggregates or len(set(labels)) != len(labels):
            raise ValueError(f"sweep {self.name!r}: needs distinct aggregates, got {labels}")
        set_("aggregates", aggregates)

    # -- derived ---------------------------------------------------------------------------------
    def shift_values(self) -> dict[tuple[str, str], float]:
        """``(factor, size) -> the factor's shifted value`` (relative shifts resolved against the
        env's nominal values). Raises ``ValueError`` for an unknown factor or a relative shift of
        a factor whose nominal value is 0."""
        specs = env_factor_specs(self.env_id)
        out = {}
        for s in self.shifts:
            if s.factor not in specs:
                raise ValueError(f"sweep {self.name!r}: {s.factor!r} is not one of {self.env_id}'s factors {list(specs)}")
            nominal = specs[s.factor].nominal
            if s.scale == "relative" and nominal == 0:
                raise ValueError(f"sweep {self.name!r}: {s.factor!r} has nominal value 0, so a relative shift "
                                 "leaves it there; give scale = \"absolute\" values")
            for size in SHIFT_SIZES:
                out[(s.factor, size)] = s.value(size, nominal)
        return out

    def cells(self, shift_values: Mapping[tuple[str, str], float] | None = None) -> tuple[tuple[str, str, float, str], ...]:
        """Every ``(factor, size, shifted value, aggregate label)``, in canonical order."""
        values = self.shift_values() if shift_values is None else shift_values
        return tuple((s.factor, size, values[(s.factor, size)], a.label)
                     for s in self.shifts for size in SHIFT_SIZES for a in self.aggregates)

    # -- identity and files ----------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The file layout, plain data."""
        out: dict[str, Any] = {"protocol": PASSIVE_PROTOCOL, "name": self.name}
        if self.description:
            out["description"] = self.description
        out.update({
            "env": self.env_id, "env_kwargs": to_jsonable(self.env_kwargs), "seeds": list(self.seeds),
            "policy": self.policy.to_dict(), "episodes": self.episodes.to_dict(), "alarm": self.alarm.to_dict(),
            "shifts": {s.factor: s.to_dict() for s in self.shifts},
            "detectors": [d.to_dict() for d in self.detectors],
            "aggregates": [a.to_dict() for a in self.aggregates],
        })
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "PassiveSweep":
        """A sweep from its file layout (:meth:`to_dict`). Raises ``ValueError`` naming what is wrong."""
        if not isinstance(data, Mapping):
            raise ValueError("a sweep is a table/mapping")
        if data.get("protocol") != PASSIVE_PROTOCOL:
            raise ValueError(f"a passive sweep has protocol = {PASSIVE_PROTOCOL!r}, got {data.get('protocol')!r}")
        unknown = set(data) - _KEYS
        if unknown:
            raise ValueError(f"passive sweep: unknown keys {sorted(unknown)}; known: {sorted(_KEYS)}")
        name = data.get("name", "?")
        try:
            policy = PolicySpec(**_table(data.get("policy", {}), "policy", {"name", "algorithm", "params"}, set()))
            ep = dict(_table(data["episodes"], "episodes", {"train", "calibration", "test", "steps", "shift_step"},
                             {"train", "calibration", "test", "steps", "shift_step"}))
            ep["shift_step"] = tuple(ep["shift_step"]) if isinstance(ep["shift_step"], (list, tuple)) else ep["shift_step"]
            alarm = AlarmSpec(**_table(data.get("alarm", {}), "alarm", {"false_alarm_rate", "per"}, set()))
            return cls(
                name=data["name"], env_id=data["env"], shifts=data["shifts"],
                detectors=tuple(DetectorSpec.from_dict(d) for d in data["detectors"]), policy=policy,
                episodes=EpisodeSpec(**ep), alarm=alarm,
                aggregates=tuple(AggregateSpec.from_dict(a) for a in data.get("aggregates", [{"kind": "raw"}])),
                seeds=data.get("seeds", 5), env_kwargs=data.get("env_kwargs", {}) or {},
                description=data.get("description", ""),
            )
        except KeyError as e:
            raise ValueError(f"passive sweep {name!r}: missing key {e.args[0]!r}") from None
        except TypeError as e:  # a table with a key the dataclass does not take
            raise ValueError(f"passive sweep {name!r}: {e}") from None


def check_passive_against_env(sweep: PassiveSweep) -> None:
    """Raise ``ValueError`` naming every shifted factor or value the sweep's env rejects."""
    specs = env_factor_specs(sweep.env_id)
    problems = []
    try:
        values = sweep.shift_values()
    except ValueError as e:
        raise ValueError(str(e)) from None
    for (factor, size), v in values.items():
        spec = specs[factor]
        if not spec.low <= v <= spec.high:
            problems.append(f"{factor} {size} shift {v:g} outside its bounds [{spec.low}, {spec.high}]")
    if problems:
        raise ValueError(f"sweep {sweep.name!r}: " + "; ".join(problems))
