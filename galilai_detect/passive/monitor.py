"""``OODMonitorWrapper``: score every transition while the policy acts, alarm through a threshold."""

from __future__ import annotations

import numbers
from collections.abc import Callable, Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from galilai_detect.detection import Detection
from galilai_detect.passive.aggregates import Aggregate, Raw
from galilai_detect.passive.base import PassiveDetector
from galilai_detect.passive.calibration import AlarmThreshold
from galilai_detect.passive.transitions import Transitions
from galilai_detect.wrapper import ResponseMixin
from galilai_envs.wrappers import ForwardsInterventions

__all__ = ["OODMonitorWrapper"]


#: The spaces whose elements the monitor reads as one flat vector of numbers (a ``Discrete`` one as one number).
_VECTOR_SPACES = (spaces.Box, spaces.Discrete, spaces.MultiDiscrete, spaces.MultiBinary)


def _env_name(env: gym.Env) -> str:
    spec = getattr(env, "spec", None)
    return spec.id if spec is not None and getattr(spec, "id", None) else type(env.unwrapped).__name__


def _width(env: gym.Env, space: gym.Space, what: str) -> int:
    """How many numbers one of ``env``'s ``what`` (observations or actions) is, read flat;
    ``ValueError`` for a space that is not a vector of numbers (a ``Dict``, a ``Tuple``...)."""
    if not isinstance(space, _VECTOR_SPACES):
        fix = ("wrap the env in gymnasium.wrappers.FlattenObservation and fit the detector on transitions of the "
               "wrapped env" if what == "observations" else "wrap the env so that its actions are a Box")
        raise ValueError(f"OODMonitorWrapper needs an env whose {what} are vectors of numbers (a Box space), as the "
                         f"detector's transitions are; {_env_name(env)}'s {what} are {space}: {fix}")
    return 1 if isinstance(space, spaces.Discrete) else int(np.prod(space.shape, dtype=np.int64))


class OODMonitorWrapper(ResponseMixin, ForwardsInterventions, gym.Wrapper):
    """Watch an env's transitions with a fitted passive detector; raise a sticky alarm; respond to it.

    Every ``step`` scores the transition it just made, ``(previous obs, action, new obs)``, feeds the
    score to the aggregate's running state and compares the statistic with the threshold. The
    step's ``info`` gets:

    * ``"ootd_score"``: the detector's score of this transition;
    * ``"ootd_statistic"``: the aggregate's value after it;
    * ``"ootd_alarm"``: True from the first step whose statistic exceeded the threshold to the end
      of the episode (sticky);
    * ``"ootd_alarm_step"``: that step's index in the episode (from 0, as
      :class:`galilai_envs.ScheduledIntervention` counts), or None before any alarm;
    * ``"ootd_response"``: ``"none"`` (the policy has control) or the response in force.

    ``reset`` clears the aggregate, the alarm, the response and the step count. The response to
    the alarm is chosen as for :class:`~galilai_detect.wrapper.OOTDProbeWrapper` (the same
    machinery), from the step after the alarm to the end of the episode:

    | response | effect |
    |---|---|
    | `"report"` | only report (default): the wrapper only observes, the env's observations, rewards and episodes are unchanged |
    | `"stop"` | the next step ends the episode (`truncated=True`, reward 0) without acting; its info has `ootd_score` None (no transition was made) |
    | `"fallback"` | actions passed to `step` are replaced by `fallback(obs)` (default: :class:`~galilai_detect.wrapper.SafeStop`); the monitor scores the transitions the fallback makes |
    | `"handler"` | only `on_ootd` is called |

    ``on_ootd(detection, wrapper)`` is called once per episode, at the alarm, whatever the
    response, with a :class:`~galilai_detect.detection.Detection`: ``is_ootd`` True, ``score`` the
    statistic, and ``info`` with ``alarm_step``, ``threshold`` and the step's ``score``. Each step
    costs one call of the detector's ``score_step`` (its cheap one-row path), or of ``score`` on a
    one-row batch for a detector without one.

    Args:
        env: An env with flat vector observations and actions of the shapes the detector was fitted on.
        detector: A fitted :class:`~galilai_detect.passive.PassiveDetector`.
        threshold: An :class:`~galilai_detect.passive.AlarmThreshold` (its threshold and aggregate
            are used, as :func:`~galilai_detect.passive.calibrate` set them) or a threshold as a number.
        aggregate: The aggregate for a numeric threshold (default :class:`Raw`); with an
            :class:`~galilai_detect.passive.AlarmThreshold` it must be None or the threshold's own.
        response: ``"report"`` (default), ``"stop"``, ``"fallback"`` or ``"handler"``, or a
            mapping ``{"ootd": ...}`` (the monitor has no harm verdict).
        fallback: for ``"fallback"``: a callable ``obs -> action`` or a model with
            ``predict(obs, deterministic=True)`` (any Stable-Baselines3 model).
        on_ootd: called as ``on_ootd(detection, wrapper)`` at the alarm.

    Raises:
        ValueError: The detector is not fitted, the env's observations or actions are not vectors
            of numbers (a ``Dict`` observation space, say) or not of the widths the detector was
            fitted on (an env of another robot), the threshold is not a finite number, the
            aggregate disagrees with the threshold's, or the response choices are malformed
            (``"handler"`` without ``on_ootd``, say); all before the env is touched.
    """

    def __init__(self, env: gym.Env, detector: PassiveDetector, threshold: AlarmThreshold | float,
                 aggregate: Aggregate | None = None, response: str | Mapping[str, str] = "report",
                 fallback: Any = None, on_ootd: Callable[[Detection, "OODMonitorWrapper"], None] | None = None) -> None:
        if not getattr(detector, "is_fitted", False):
            raise ValueError("the detector must be fitted before it monitors an env")
        widths = (_width(env, env.observation_space, "observations"), _width(env, env.action_space, "actions"))
        fitted = (getattr(detector, "obs_dim", None), getattr(detector, "action_dim", None))
        if None not in fitted and widths != fitted:
            raise ValueError(f"{_env_name(env)} has observations of {widths[0]} and actions of {widths[1]} numbers; "
                             f"the {type(detector).__name__} was fitted on transitions of observations of {fitted[0]} "
                             f"and actions of {fitted[1]}: monitor an env like the one the detector's transitions "
                             "came from")
        if isinstance(threshold, AlarmThreshold):
            if aggregate is not None and aggregate != threshold.aggregate:
                raise ValueError(f"aggregate {aggregate!r} differs from the threshold's "
                                 f"{threshold.aggregate!r}: the threshold holds only for the latter")
            threshold, aggregate = threshold.threshold, threshold.aggregate
        elif isinstance(threshold, numbers.Real) and not isinstance(threshold, bool) and np.isfinite(threshold):
            threshold, aggregate = float(threshold), Raw() if aggregate is None else aggregate
        else:
            raise ValueError(f"threshold must be an AlarmThreshold or a finite number, got {threshold!r}")
        if not callable(getattr(aggregate, "online", None)):
            raise ValueError(f"aggregate must have online(), got {aggregate!r}")
        self._init_responses(env, response, fallback, on_ootd, verdicts=("ootd",))
        gym.Wrapper.__init__(self, env)
        self.detector, self.threshold, self.aggregate = detector, threshold, aggregate
        self._state = aggregate.online()
        self._obs: np.ndarray | None = None
        self._t = 0
        self._alarm_step: int | None = None
        self._statistic: float | None = None

    @property
    def alarm_step(self) -> int | None:
        """The step of this episode's alarm, or None."""
        return self._alarm_step

    @property
    def active_response(self) -> str | None:
        """The response in force: the chosen one once this episode's alarm is raised, else ``None``."""
        return self.responses["ootd"] if self._alarm_step is not None else None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._state.reset()
        self._obs = np.asarray(obs, dtype=np.float64).reshape(-1)
        self._last_obs = obs
        self._t, self._alarm_step, self._statistic = 0, None, None
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        if self._obs is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        stepped = self._respond(action, self.active_response)
        if stepped is None:  # "stop": no transition to score
            return self._last_obs, 0.0, False, True, self._report({}, None)
        action, (obs, reward, terminated, truncated, info) = stepped
        next_obs = np.asarray(obs, dtype=np.float64).reshape(-1)
        score_step = getattr(self.detector, "score_step", None)
        if callable(score_step):  # one row without a Transitions, and a detector's cheap path for it
            score = float(score_step(self._obs, action, next_obs))
        else:  # any detector with fit and score
            row = Transitions(self._obs[None], np.asarray(action, dtype=np.float64).reshape(1, -1), next_obs[None])
            score = float(self.detector.score(row)[0])
        self._statistic = statistic = self._state.update(score)
        raised = self._alarm_step is None and statistic > self.threshold
        if raised:
            self._alarm_step = self._t
        self._obs, self._t = next_obs, self._t + 1
        info = self._report(info, score)
        if raised:
            self._handle(Detection(True, float(statistic), {"alarm_step": self._alarm_step, "threshold": self.threshold,
                                                            "score": score}))
        return obs, reward, terminated, truncated, info

    def _report(self, info: dict[str, Any], score: float | None) -> dict[str, Any]:
        info["ootd_score"] = score
        info["ootd_statistic"] = self._statistic
        info["ootd_alarm"] = self._alarm_step is not None
        info["ootd_alarm_step"] = self._alarm_step
        info["ootd_response"] = self.active_response or "none"
        return info
