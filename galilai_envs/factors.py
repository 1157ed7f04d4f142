"""Causal factors: their specifications, input validation and the intervention mixin.

Everything here is simulator-agnostic. A simulator-specific env mixes in
:class:`CausalFactorsMixin` and implements two hooks: ``_write_factors`` (put values into the
simulator) and ``_read_factors`` (read them back from it). The mixin's ``reset`` applies the
interventions and then starts the episode through a third hook, ``_reset_episode``, which by
default is the base env's own ``reset``.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

__all__ = ["FactorSpec", "CausalFactorsMixin", "factor_table", "intervention_table", "specs_by_name",
           "env_factor_specs", "check_action"]

#: Keys accepted under ``reset(options=...)``.
RESET_OPTION_KEYS = ("do", "undo")


@dataclass(frozen=True)
class FactorSpec:
    """Specification of one intervenable causal factor.

    Attributes:
        name: Key used in ``do``/``randomize`` dicts.
        nominal: Value of the unmodified base environment.
        low: Smallest accepted value (inclusive).
        high: Largest accepted value (inclusive).
        unit: Physical unit, or ``"x nominal"`` for a scale factor.
        description: What the factor changes, in one sentence.
        field: The simulator field it writes (for documentation).
    """

    name: str
    nominal: float
    low: float
    high: float
    unit: str
    description: str
    field: str = ""

    def __post_init__(self) -> None:
        if not self.low <= self.nominal <= self.high:
            raise ValueError(f"factor {self.name!r}: nominal {self.nominal} outside [{self.low}, {self.high}]")

    def check(self, value: object) -> float:
        """Return ``value`` as a float, or raise ``ValueError`` saying what is wrong with it."""
        # bool is an Integral in Python; a True mass is a bug in the caller, not 1.0.
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise ValueError(
                f"factor {self.name!r} takes a real number, got {type(value).__name__} {value!r}"
            )
        try:
            value = float(value)
        except OverflowError:  # an int (or Fraction) beyond float's range
            raise ValueError(f"factor {self.name!r} got a number too large for a float, far outside "
                             f"its bounds [{self.low}, {self.high}] ({self.unit})") from None
        if not math.isfinite(value):
            raise ValueError(f"factor {self.name!r} must be finite, got {value}")
        if not self.low <= value <= self.high:
            raise ValueError(
                f"factor {self.name!r} = {value} is outside its bounds [{self.low}, {self.high}] ({self.unit})"
            )
        return value


def check_action(action: object) -> np.ndarray:
    """``action`` as a float64 array, or ``ValueError`` if any entry is NaN or infinite.

    Simulators do not refuse such actions: MuJoCo restarts the episode with a warning, pybullet
    carries the NaN into every later state, even across resets. The envs refuse them before
    anything changes.
    """
    try:
        values = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"an action must be an array of numbers, got {type(action).__name__}: {err}") from None
    finite = np.isfinite(values)
    if not finite.all():
        raise ValueError(f"an action must be finite, got {values.tolist()} (NaN or infinity at flat "
                         f"index {np.flatnonzero(~finite).tolist()}); the env was not stepped")
    return values


def env_factor_specs(env_id: str) -> Mapping[str, FactorSpec]:
    """The ``factor_specs`` of a registered env's class (imports the class, builds no env).

    Raises ``gymnasium.error.Error`` if the id is not registered, ``ImportError`` (or Gymnasium's
    ``DependencyNotInstalled``) if its module cannot be imported (an optional simulator missing),
    and ``ValueError`` if the class has no causal factors.
    """
    entry = gym.spec(env_id).entry_point
    cls = gym.envs.registration.load_env_creator(entry) if isinstance(entry, str) else entry
    specs = getattr(cls, "factor_specs", None)
    if specs is None:
        raise ValueError(f"{env_id}: its class {getattr(cls, '__name__', cls)} has no factor_specs")
    return specs


def specs_by_name(*specs: FactorSpec) -> Mapping[str, FactorSpec]:
    """An immutable name -> spec mapping, in the given order."""
    return MappingProxyType({spec.name: spec for spec in specs})


def factor_table(specs: Mapping[str, FactorSpec], fields: bool = False) -> str:
    """The specifications as a Markdown table (used in docstrings, docs and ``galilai envs``).

    Args:
        specs: name -> specification, in the order the rows should have.
        fields: add a column with the simulator field each factor writes (``FactorSpec.field``).
    """
    header, rule = "| factor | nominal | bounds | unit | what it changes |", "|---|---|---|---|---|"
    if fields:
        header, rule = header + " simulator field |", rule + "---|"
    rows = [header, rule]
    for s in specs.values():
        row = f"| `{s.name}` | {s.nominal:g} | [{s.low:g}, {s.high:g}] | {s.unit} | {s.description} |"
        rows.append(row + f" {s.field} |" if fields else row)
    return "\n".join(rows)


def intervention_table(env_id: str, construct: str, reset: str, randomize: str) -> str:
    """The Markdown table of the intervention API for an env's docstring, with example factors.

    ``construct``, ``reset`` and ``randomize`` are the example arguments shown, e.g.
    ``'"gravity": -19.6'``.
    """
    rows = [
        ("how", "effect"), ("---", "---"),
        (f'`gym.make("{env_id}", do={{{construct}}})`', "set at construction"),
        (f'`env.reset(options={{"do": {{{reset}}}}})`', "set; stays in force across later resets without options"),
        ('`env.reset(options={"undo": True})`', "restore nominal values (before a `do` in the same call)"),
        (f"`gym.make(..., randomize={{{randomize}}})`", "draw uniformly at every reset from the env's seeded generator"),
        ("`env.unwrapped.causal_factors`", "values in force (a fresh dict)"),
        ('`info["causal_factors"]` on reset', "values read back from the simulator"),
        (f"`env.unwrapped.intervene({{{reset}}})`",
         "set now, mid-episode; in force until the next reset or `intervene(undo=True)`, "
         'reported in `info["intervention"]`'),
    ]
    return "\n".join(f"| {a} | {b} |" for a, b in rows)


class CausalFactorsMixin:
    """Adds ``do`` / ``undo`` / ``randomize`` interventions to a Gymnasium env.

    Put it before the base env class in the bases and call :meth:`_init_factors` at the end of
    ``__init__``. It gives the env its ``reset``, which applies the interventions, starts the
    episode with :meth:`_reset_episode` and adds ``info["causal_factors"]``. Semantics:

    * ``reset(options={"do": {...}})`` sets factors that stay in force across later resets
      without options (vector-env autoreset calls ``reset()`` with none);
    * ``reset(options={"undo": True})`` restores every factor to nominal (applied before a ``do``
      given in the same call);
    * factors named in ``randomize`` are drawn uniformly from their ranges at every reset, from
      the env's own generator, so ``reset(seed=s)`` reproduces the draws;
    * :meth:`intervene` changes factors in the middle of an episode, validated as ``reset``'s
      ``do`` is; they stay in force until the next reset or ``intervene(undo=True)``, and every
      step's ``info["intervention"]`` reports them while they are;
    * bad input raises ``ValueError`` before anything changes;
    * ``step`` refuses an action holding NaN or infinity (:func:`check_action`) before the base
      env's ``step`` sees it; an env with a ``step`` of its own calls :func:`check_action` itself.
    """

    #: Specifications of the factors this env exposes, by name. Set by each env class.
    factor_specs: ClassVar[Mapping[str, FactorSpec]] = MappingProxyType({})

    _sticky: dict[str, float]
    _in_force: dict[str, float]
    _randomize: dict[str, tuple[float, float]]
    #: Factors changed mid-episode (:meth:`intervene`), and the values the episode started with.
    _intervention: dict[str, float]
    _episode_factors: dict[str, float]

    # -- hooks for the simulator-specific class ------------------------------------------------
    def _write_factors(self, values: Mapping[str, float]) -> None:
        """Write the complete set of factor values into the simulator."""
        raise NotImplementedError

    def _read_factors(self) -> dict[str, float]:
        """Read the values in force back from the simulator."""
        raise NotImplementedError

    def _write_factors_mid_episode(self, values: Mapping[str, float]) -> None:
        """Write ``values`` without disturbing the episode's state. The default keeps the
        simulator's state around the write (MuJoCo's ``mj_setConst`` uses the data as scratch);
        an env whose writes leave its state alone may write directly."""
        state = self._get_sim_state()
        self._write_factors(values)
        if state is not None:
            self._set_sim_state(state)

    def _reset_episode(self) -> tuple[Any, dict[str, Any]]:
        """Start a new episode once the factors are written; return its first observation and info.

        Initial-state noise must come from ``self.np_random``, which ``reset`` has already seeded.
        The default is the base env's own ``reset`` (the next class in the MRO), unseeded so that
        the factor draws and that noise come from one stream; an env that owns its simulation
        (no base env to reset) overrides it, as Gymnasium's ``MujocoEnv`` has ``reset_model``.
        """
        return super().reset(seed=None)  # type: ignore[misc]  # seeded by reset

    # -- validation (pure: never changes the env) -----------------------------------------------
    def _spec(self, name: object) -> FactorSpec:
        if not isinstance(name, str) or name not in self.factor_specs:
            raise ValueError(f"unknown causal factor {name!r}; valid factors: {sorted(self.factor_specs)}")
        return self.factor_specs[name]

    def _check_do(self, do: object) -> dict[str, float]:
        if do is None:
            return {}
        if not isinstance(do, Mapping):
            raise ValueError(f"'do' must be a mapping of factor name to value, got {type(do).__name__}")
        return {name: self._spec(name).check(value) for name, value in do.items()}

    def _check_randomize(self, randomize: object) -> dict[str, tuple[float, float]]:
        if randomize is None:
            return {}
        if not isinstance(randomize, Mapping):
            raise ValueError("'randomize' must be a mapping of factor name to a (low, high) range, "
                             f"got {type(randomize).__name__}")
        ranges = {}
        for name, bounds in randomize.items():
            spec = self._spec(name)
            if isinstance(bounds, np.ndarray):
                bounds = bounds.tolist()
            # Only an ordered pair: a set has no order, a {0: lo, 1: hi} dict only looks like one.
            if isinstance(bounds, (str, bytes)) or not isinstance(bounds, Sequence) or len(bounds) != 2:
                raise ValueError(f"randomize[{name!r}] must be a (low, high) pair, a tuple or list of two "
                                 f"numbers; got {type(bounds).__name__} {bounds!r}")
            low, high = spec.check(bounds[0]), spec.check(bounds[1])
            if low > high:
                raise ValueError(f"randomize[{name!r}]: low {low} is above high {high}")
            ranges[name] = (low, high)
        return ranges

    def _check_options(self, options: object) -> tuple[bool, dict[str, float]]:
        if options is None:
            return False, {}
        if not isinstance(options, Mapping):
            raise ValueError(f"options must be a dict, got {type(options).__name__}")
        unknown = set(options) - set(RESET_OPTION_KEYS)
        if unknown:
            raise ValueError(f"unknown reset option(s) {sorted(map(str, unknown))}; valid: {list(RESET_OPTION_KEYS)}")
        undo = options.get("undo", False)
        if not isinstance(undo, bool):
            raise ValueError(f"'undo' must be True or False, got {undo!r}")
        do = self._check_do(options.get("do"))
        clash = sorted(set(do) & set(self._randomize))
        if clash:
            raise ValueError(f"factor(s) {clash} are randomized at every reset and cannot be set with 'do' (build "
                             "the env without randomizing them; to set them for the rest of one episode, "
                             "intervene(..., override_randomized=True))")
        return undo, do

    # -- state ---------------------------------------------------------------------------------
    def _init_factors(self, do: Mapping[str, float] | None, randomize: Mapping[str, Any] | None) -> None:
        """Validate construction-time interventions and write them into the simulator.

        Call it after ``EzPickle.__init__``: the constructor arguments that pickles and deep copies
        rebuild from become a snapshot of the validated ``do`` and ``randomize``, so changing the
        caller's dicts afterwards changes no copy.
        """
        self._randomize = self._check_randomize(randomize)
        self._sticky = {}
        self._in_force = {}
        _, sticky = self._check_options({"do": do})  # the same check as reset's: None or a mapping
        self._sticky = sticky
        self._set_in_force(self._nominal_with(sticky))
        kwargs = getattr(self, "_ezpickle_kwargs", None)
        if kwargs is not None:
            kwargs["do"] = None if do is None else dict(sticky)
            kwargs["randomize"] = None if randomize is None else dict(self._randomize)

    def _nominal_with(self, overrides: Mapping[str, float]) -> dict[str, float]:
        return {name: overrides.get(name, spec.nominal) for name, spec in self.factor_specs.items()}

    def _set_in_force(self, values: dict[str, float]) -> None:
        self._write_factors(values)
        self._in_force = values
        self._episode_factors = dict(values)
        self._intervention = {}

    @property
    def causal_factors(self) -> dict[str, float]:
        """The factor values in force (a fresh dict; changing it changes nothing)."""
        return dict(self._in_force)

    @property
    def randomized_factors(self) -> dict[str, tuple[float, float]]:
        """The ranges drawn from at every reset (a fresh dict)."""
        return dict(self._randomize)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        """Reset the episode, applying interventions from ``options`` (see the class docstring).

        Args:
            seed: Seeds the env's generator, from which both the ``randomize`` draws and the
                episode's initial state come.
            options: ``{"do": {...}}`` and/or ``{"undo": True}``; ``None`` keeps what is in force.

        Returns:
            The first observation, and the info of the base env (or of :meth:`_reset_episode`)
            with ``"causal_factors"``: the values read back from the simulator.

        Raises:
            ValueError: ``options`` is malformed; nothing has changed then.
        """
        self._intervene_at_reset(seed, options)
        obs, info = self._reset_episode()
        info["causal_factors"] = self._read_factors()
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        """The base env's step, after :func:`check_action`: a NaN or infinite action raises
        ``ValueError`` and leaves the env as it was. ``info["intervention"]`` holds the factors
        :meth:`intervene` changed, while any are in force."""
        check_action(action)
        obs, reward, terminated, truncated, info = super().step(action)  # type: ignore[misc]
        return obs, reward, terminated, truncated, self._report_intervention(info)

    def _report_intervention(self, info: dict[str, Any]) -> dict[str, Any]:
        if self._intervention:
            info["intervention"] = dict(self._intervention)
        return info

    # -- mid-episode interventions --------------------------------------------------------------
    def check_reset_options(self, options: object) -> None:
        """Raise the ``ValueError`` that ``reset(options=options)`` would raise; change nothing.

        :class:`~galilai_envs.wrappers.CheckedReset`, outermost on every registered env, calls it
        so that a refused reset is refused before Gymnasium's wrappers count it as a reset."""
        self._check_options(options)

    def check_intervention(self, do: object, *, override_randomized: bool = False) -> dict[str, float]:
        """``do`` validated as :meth:`intervene` validates it: the values as floats, or the same
        ``ValueError``. Changes nothing."""
        if not isinstance(override_randomized, bool):
            raise ValueError(f"'override_randomized' must be True or False, got {override_randomized!r}")
        checked = self._check_do(do)
        clash = sorted(set(checked) & set(self._randomize))
        if clash and not override_randomized:
            raise ValueError(f"factor(s) {clash} are randomized at every reset (randomize={self._randomize}): "
                             "intervene(..., override_randomized=True) sets them for the rest of this episode, "
                             "within their bounds and beyond the randomized range if need be (the next reset "
                             "draws them again)")
        return checked

    def intervene(self, do: Mapping[str, float] | None = None, *, undo: bool = False,
                  override_randomized: bool = False) -> dict[str, float]:
        """Change causal factors now, in the middle of an episode; return the values in force.

        The episode goes on from its current state under the new values: the next ``step`` is
        the first to feel them. They stay in force until the next ``reset`` (which applies the
        interventions of ``reset`` as always) or ``intervene(undo=True)``, which restores the
        values the episode started with (before a ``do`` given in the same call). Every ``step``
        reports them in ``info["intervention"]`` while any are in force.

        A factor the env draws at every reset (``randomize=``, the seen factor of a training
        distribution) is refused unless ``override_randomized=True``: then it takes the given
        value for the rest of the episode, beyond the randomized range if need be (its bounds
        still hold), and the next reset draws it again. That is how to push the seen factor
        beyond the range a policy was trained on in the middle of an episode.

        Args:
            do: factor name -> value, checked exactly as ``reset(options={"do": ...})`` checks it
                (except for randomized factors, see above).
            undo: first restore the values the episode started with.
            override_randomized: allow factors that are randomized at every reset.

        Raises:
            ValueError: ``do``, ``undo`` or ``override_randomized`` is malformed, a value is out of
                bounds, or a factor is randomized at every reset and ``override_randomized`` is
                false; nothing has changed then.
        """
        if not isinstance(undo, bool):
            raise ValueError(f"'undo' must be True or False, got {undo!r}")
        checked = self.check_intervention(do, override_randomized=override_randomized)  # raises before any change
        intervention = {} if undo else dict(self._intervention)
        intervention.update(checked)
        values = {**self._episode_factors, **intervention}
        self._write_factors_mid_episode(values)
        self._in_force = values
        self._intervention = intervention
        return dict(values)

    def _intervene_at_reset(self, seed: int | None, options: object) -> None:
        """Validate ``options``, seed the generator, draw and write the factors of this episode."""
        undo, do = self._check_options(options)  # raises before any change
        gym.Env.reset(self, seed=seed)  # type: ignore[arg-type]  # seeds self.np_random only
        sticky = {} if undo else dict(self._sticky)
        sticky.update(do)
        values = self._nominal_with(sticky)
        for name, (low, high) in self._randomize.items():
            values[name] = float(self.np_random.uniform(low, high))  # type: ignore[attr-defined]
        self._sticky = sticky
        self._set_in_force(values)

    # -- pickling and deep copies: rebuild from the constructor, then restore what changed -----
    def _get_sim_state(self) -> Any:
        """The simulator's full state, for pickling (``None`` if the simulator cannot give it)."""
        return None

    def _set_sim_state(self, state: Any) -> None:
        """Restore a state from :meth:`_get_sim_state`."""

    def __getstate__(self) -> dict[str, Any]:
        # EzPickle's state is the constructor arguments; add the interventions and the episode.
        state: dict[str, Any] = gym.utils.EzPickle.__getstate__(self)  # type: ignore[arg-type]
        rng = getattr(self, "_np_random", None)
        state["_galilai"] = {
            "sticky": dict(self._sticky),
            "in_force": dict(self._in_force),
            "rng": None if rng is None else rng.bit_generator.state,
            "sim": self._get_sim_state(),
            "episode": dict(self._episode_factors),
            "intervention": dict(self._intervention),
        }
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        extra = state.pop("_galilai")
        gym.utils.EzPickle.__setstate__(self, state)  # type: ignore[arg-type]
        self._sticky = extra["sticky"]
        self._set_in_force(extra["in_force"])
        self._episode_factors, self._intervention = extra["episode"], extra["intervention"]
        if extra["rng"] is not None:
            gym.Env.reset(self, seed=0)  # type: ignore[arg-type]  # creates the generator
            self.np_random.bit_generator.state = extra["rng"]  # type: ignore[attr-defined]
        if extra["sim"] is not None:
            self._set_sim_state(extra["sim"])
