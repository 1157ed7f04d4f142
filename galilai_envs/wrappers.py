"""Wrappers that act on an env's causal factors during an episode."""

from __future__ import annotations

import numbers
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["CheckedReset", "ScheduledIntervention", "ForwardsInterventions"]


#: The largest step ``at_step`` may name: a range's step is drawn as a 64-bit integer.
MAX_STEP = 2**63 - 1


def _check_step(at_step: object) -> tuple[int, int]:
    """``at_step`` as an inclusive ``(low, high)`` range of steps, each in ``[0, MAX_STEP]``."""
    def is_step(v: object) -> bool:
        return isinstance(v, numbers.Integral) and not isinstance(v, bool) and 0 <= int(v) <= MAX_STEP

    if is_step(at_step):
        return int(at_step), int(at_step)  # type: ignore[call-overload]
    if (isinstance(at_step, (tuple, list)) and len(at_step) == 2 and all(is_step(v) for v in at_step)
            and at_step[0] <= at_step[1]):
        return int(at_step[0]), int(at_step[1])
    raise ValueError(f"at_step must be a step number from 0 to {MAX_STEP} (2**63 - 1) or a (low, high) range of "
                     f"them, low <= high; got {at_step!r}")


class ForwardsInterventions:
    """Gives a wrapper the intervention methods of the env inside it.

    Gymnasium's wrappers forward no attributes (``env.intervene`` on a ``gym.make`` env would be an
    ``AttributeError``), so the GalilAI wrappers forward these two to ``env.unwrapped``:
    :meth:`~galilai_envs.CausalFactorsMixin.intervene` and
    :meth:`~galilai_envs.CausalFactorsMixin.check_intervention`. Inside wrappers of other
    libraries, ``env.unwrapped.intervene`` reaches it all the same.
    """

    env: gym.Env

    def _causal_method(self, name: str) -> Any:
        method = getattr(self.env.unwrapped, name, None)
        if not callable(method):
            raise ValueError(f"{type(self.env.unwrapped).__name__} has no causal factors to intervene on")
        return method

    def intervene(self, do: Mapping[str, float] | None = None, *, undo: bool = False,
                  override_randomized: bool = False) -> dict[str, float]:
        """``env.unwrapped.intervene(...)``: change causal factors now, mid-episode; the values in force."""
        result: dict[str, float] = self._causal_method("intervene")(do, undo=undo,
                                                                    override_randomized=override_randomized)
        return result

    def check_intervention(self, do: object, *, override_randomized: bool = False) -> dict[str, float]:
        """``env.unwrapped.check_intervention(...)``: ``do`` validated as :meth:`intervene` would; changes nothing."""
        result: dict[str, float] = self._causal_method("check_intervention")(do, override_randomized=override_randomized)
        return result


class CheckedReset(ForwardsInterventions, gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Checks ``reset``'s options before any inner wrapper sees the reset.

    ``gym.make`` puts ``TimeLimit``, ``OrderEnforcing`` and the passive env checker around an env,
    and each records a reset (zeroes its step count, marks the env reset, spends its one check of
    the first reset) before passing it on. An env that then refuses the reset's options would
    leave them counting a reset that never happened: the episode truncated at the wrong step, or
    ``step`` allowed after a refused first reset. Every ``GalilAI/*`` id is registered with this
    wrapper outermost: it asks the env (``check_reset_options``, a pure check) first, so a refused
    reset raises the env's own ``ValueError`` and leaves every layer as it was.
    """

    def __init__(self, env: gym.Env) -> None:
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)
        if not callable(getattr(env.unwrapped, "check_reset_options", None)):
            raise ValueError(f"{type(env.unwrapped).__name__} has no causal factors whose reset options to check")

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        self.env.unwrapped.check_reset_options(options)  # type: ignore[attr-defined]  # raises before any layer changes
        return self.env.reset(seed=seed, options=options)


class ScheduledIntervention(ForwardsInterventions, gym.Wrapper):
    """Intervene on causal factors at one step of every episode: a shift that starts mid-episode.

    Before the action of step ``k`` (counted from 0 after each reset) the wrapper calls
    ``env.unwrapped.intervene(do)``, so the observation that step returns is the first under the
    new factors; they hold until the episode ends (the next reset restores the episode's own).
    ``k`` is ``at_step``, or drawn uniformly from the inclusive range ``at_step = (low, high)`` at
    every reset, from a generator of the wrapper's own (seeded by ``reset(seed=...)``), so the
    env's own random stream, and with it its episodes, are those of the unwrapped env.

    Every ``info`` (of ``reset`` and ``step``) carries ``"intervention_step"`` (``k``) and every
    step's ``"shifted"``: whether the factors of that step's transition were the intervened ones
    (the per-step label of a mid-episode protocol). An episode shorter than ``k`` steps has no
    shift.

    Args:
        env: an env with causal factors (any GalilAI env).
        do: factor name -> value, checked now as ``reset(options={"do": ...})`` checks it.
        at_step: the step of the intervention, or a ``(low, high)`` range to draw it from (steps
            from 0 to :data:`MAX_STEP`).
        override_randomized: allow factors the env draws at every reset (``randomize=``): the
            shift then sets them beyond their randomized range if need be, as
            ``intervene(..., override_randomized=True)`` does.

    Raises:
        ValueError: ``do`` or ``at_step`` is malformed (a step beyond :data:`MAX_STEP` too, which
            no reset could draw); no env is changed.
    """

    def __init__(self, env: gym.Env, do: Mapping[str, float], at_step: int | tuple[int, int],
                 override_randomized: bool = False) -> None:
        check = getattr(env.unwrapped, "check_intervention", None)
        if check is None:
            raise ValueError(f"{type(env.unwrapped).__name__} has no causal factors to intervene on")
        self.do = check(do, override_randomized=override_randomized)
        self.override_randomized = override_randomized
        super().__init__(env)
        self.at_step = _check_step(at_step)
        self._rng = np.random.default_rng()
        self._t = 0
        self._k = self.at_step[0]

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        if seed is not None:
            self._rng = np.random.default_rng([seed, 0x5C4ED])  # apart from the env's stream
        low, high = self.at_step
        self._k = low if low == high else int(self._rng.integers(low, high + 1))
        self._t = 0
        info["intervention_step"] = self._k
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        if self._t == self._k:
            self.env.unwrapped.intervene(self.do, override_randomized=self.override_randomized)  # type: ignore[attr-defined]
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["intervention_step"] = self._k
        info["shifted"] = self._t >= self._k
        self._t += 1
        return obs, reward, terminated, truncated, info
