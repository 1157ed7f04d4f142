"""``OOTDProbeWrapper``: probe the wrapped test env with a detector, report the verdict, respond to it."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from galilai_detect.detection import Detection, Detector

__all__ = ["OOTDProbeWrapper", "SafeStop", "PROBE_WHEN", "RESPONSES"]

PROBE_WHEN = ("first_reset", "every_reset", "manual")
RESPONSES = ("report", "stop", "fallback", "handler")


class SafeStop:
    """A fallback policy that commands zero actuation (the middle of each action's range)."""

    def __init__(self, action_space: gym.spaces.Box) -> None:
        self.action = ((action_space.low + action_space.high) / 2).astype(action_space.dtype)

    def __call__(self, obs: Any) -> np.ndarray:
        return self.action.copy()


def _as_policy(fallback: Any) -> Callable[[Any], Any]:
    """A callable ``obs -> action`` from a callable or an SB3-style model with ``predict``."""
    if hasattr(fallback, "predict"):
        return lambda obs: fallback.predict(obs, deterministic=True)[0]
    if callable(fallback):
        return fallback
    raise ValueError(f"fallback must be callable obs -> action or have predict(obs), got {type(fallback).__name__}")


class OOTDProbeWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Runs a fitted detector on the wrapped env and reports whether it is out of the task distribution.

    The detector experiments in a copy of the wrapped simulator, so the user's episode is not
    consumed: after a probe the env is in exactly the state it was. Every ``reset`` and ``step``
    info carries the latest verdict and what the wrapper did about it:

    | key | value |
    |---|---|
    | `info["ootd"]` | `True`/`False`, or `None` before the first probe |
    | `info["ootd_score"]` | the detector's score (higher = more OOTD), or `None` |
    | `info["ootd_p_value"]` | the calibrated verdict's p-value (flagged when at most its `alpha`), or `None` |
    | `info["ootd_response"]` | `"none"` (the policy has control), `"report"`, `"stop"`, `"fallback"` or `"handler"` |

    Responses to an OOTD verdict (``response=``):

    | response | effect |
    |---|---|
    | `"report"` | only report (default) |
    | `"stop"` | the next step ends the episode (`truncated=True`, reward 0) without acting |
    | `"fallback"` | actions passed to `step` are replaced by `fallback(obs)` (default: :class:`SafeStop`) |
    | `"handler"` | `on_ootd(detection, wrapper)` is called ("hand over to an operator") |

    ``on_ootd`` is called on every OOTD verdict whatever the response.

    Args:
        env: the test environment.
        detector: a fitted detector (:class:`~galilai_detect.detection.Detector`).
        when: ``"first_reset"`` (default), ``"every_reset"`` or ``"manual"`` (only :meth:`probe`).
        response: one of the responses above.
        fallback: for ``"fallback"``: a callable ``obs -> action`` or a model with
            ``predict(obs, deterministic=True)`` (any Stable-Baselines3 model).
        on_ootd: called as ``on_ootd(detection, wrapper)`` whenever a probe flags the env.

    Works inside Stable-Baselines3's ``make_vec_env(..., wrapper_class=OOTDProbeWrapper,
    wrapper_kwargs={"detector": detector})``.
    """

    def __init__(
        self,
        env: gym.Env,
        detector: Detector,
        when: str = "first_reset",
        response: str = "report",
        fallback: Any = None,
        on_ootd: Callable[[Detection, "OOTDProbeWrapper"], None] | None = None,
    ) -> None:
        if when not in PROBE_WHEN:
            raise ValueError(f"when must be one of {list(PROBE_WHEN)}, got {when!r}")
        if response not in RESPONSES:
            raise ValueError(f"response must be one of {list(RESPONSES)}, got {response!r}")
        if response == "handler" and on_ootd is None:
            raise ValueError("response='handler' needs an on_ootd(detection, wrapper) handler")
        if not callable(getattr(detector, "detect", None)):
            raise ValueError(f"detector must have a detect(env) method, got {type(detector).__name__}")
        if getattr(detector, "is_fitted", True) is False:
            raise ValueError("the detector is not fitted: call detector.fit(train_envs) first")
        gym.utils.RecordConstructorArgs.__init__(self, detector=detector, when=when, response=response,
                                                 fallback=fallback, on_ootd=on_ootd)
        gym.Wrapper.__init__(self, env)
        self.detector = detector
        self.when = when
        self.response = response
        self.fallback = _as_policy(fallback if fallback is not None else SafeStop(env.action_space))
        self.on_ootd = on_ootd
        self.detection: Detection | None = None
        self._probed_once = False
        self._last_obs: Any = None

    @property
    def flagged(self) -> bool:
        """Whether the latest probe found the env out of the task distribution."""
        return self.detection is not None and bool(self.detection.is_ootd)

    def probe(self) -> Detection:
        """Run the detector on (a copy of) the wrapped env now; return and remember its verdict."""
        detection = self.detector.detect(self.env)
        self.detection = detection
        self._probed_once = True
        if detection.is_ootd and self.on_ootd is not None:
            self.on_ootd(detection, self)
        return detection

    def _report(self, info: dict[str, Any]) -> dict[str, Any]:
        info["ootd"] = None if self.detection is None else bool(self.detection.is_ootd)
        info["ootd_score"] = None if self.detection is None else float(self.detection.score)
        p = None if self.detection is None else self.detection.info.get("p_value")
        info["ootd_p_value"] = None if p is None else float(p)
        info["ootd_response"] = self.response if self.flagged else "none"
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        if self.when == "every_reset" or (self.when == "first_reset" and not self._probed_once):
            self.probe()  # after the reset: the interventions of this episode are in force
        self._last_obs = obs
        return obs, self._report(info)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self.flagged and self.response == "stop":
            return self._last_obs, 0.0, False, True, self._report({})
        if self.flagged and self.response == "fallback":
            action = self.fallback(self._last_obs)
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._last_obs = obs
        return obs, reward, terminated, truncated, self._report(info)
