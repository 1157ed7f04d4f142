"""``OOTDProbeWrapper``: probe the wrapped test env with a detector, report the verdict, respond to it."""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from galilai_detect.detection import Detection, Detector
from galilai_detect.harm import HarmCheck, HarmReference, assess_harm
from galilai_envs.wrappers import ForwardsInterventions

__all__ = ["OOTDProbeWrapper", "ResponseMixin", "SafeStop", "StaleVerdictWarning", "PROBE_WHEN", "ON_CHANGE",
           "RESPONSES", "VERDICTS"]

PROBE_WHEN = ("first_reset", "every_reset", "manual")
#: What a reset that changes the interventions in force does to the verdict of an earlier probe.
ON_CHANGE = ("reprobe", "warn", "ignore")
#: Responses, from the least to the most restrictive: when both verdicts trigger, the more restrictive wins.
RESPONSES = ("report", "handler", "fallback", "stop")
#: What a response can be keyed on: the OOTD verdict, and the harm verdict of a policy-aware guard.
VERDICTS = ("ootd", "harmful")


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


class StaleVerdictWarning(UserWarning):
    """A reset changed the interventions in force since the verdict was probed (``on_change="warn"``)."""


def _check_responses(response: object, verdicts: tuple[str, ...] = VERDICTS) -> dict[str, str]:
    """``response=`` as a mapping verdict -> response (a string answers the OOTD verdict)."""
    mapping = {"ootd": response} if isinstance(response, str) else response
    if not isinstance(mapping, Mapping) or not mapping:
        raise ValueError(f"response must be one of {list(RESPONSES)} or a mapping from {list(verdicts)} to one, "
                         f"got {response!r}")
    for verdict, r in mapping.items():
        if verdict not in verdicts:
            raise ValueError(f"a response can be keyed on {list(verdicts)}, got {verdict!r}")
        if r not in RESPONSES:
            raise ValueError(f"response must be one of {list(RESPONSES)}, got {r!r}")
    return dict(mapping)


class ResponseMixin:
    """What a guard does about its verdict: the ``response=``, ``fallback=`` and ``on_ootd=`` choices
    shared by :class:`OOTDProbeWrapper` (active) and
    :class:`~galilai_detect.passive.OODMonitorWrapper` (passive).

    Mix it into a ``gym.Wrapper``: :meth:`_init_responses` checks the choices (before the env is
    touched), :meth:`_respond` steps the env under the response in force and :meth:`_handle`
    calls the handler.
    """

    env: gym.Env
    response: str | Mapping[str, str]
    responses: dict[str, str]
    fallback: Callable[[Any], Any]
    on_ootd: Callable[[Detection, Any], None] | None
    _last_obs: Any

    def _init_responses(self, env: gym.Env, response: object, fallback: Any, on_ootd: Any,
                        verdicts: tuple[str, ...] = VERDICTS) -> None:
        """Check and keep the choices; ``ValueError`` before anything is set."""
        responses = _check_responses(response, verdicts)
        if "handler" in responses.values() and on_ootd is None:
            raise ValueError("response='handler' needs an on_ootd(detection, wrapper) handler")
        if on_ootd is not None and not callable(on_ootd):
            raise ValueError(f"on_ootd must be callable (detection, wrapper), got {type(on_ootd).__name__}")
        policy = _as_policy(fallback if fallback is not None else SafeStop(env.action_space))
        self.response, self.responses, self.fallback, self.on_ootd = response, responses, policy, on_ootd  # type: ignore[assignment]
        self._last_obs = None

    def _handle(self, detection: Detection) -> None:
        """Call the handler, if any, on a verdict that triggered."""
        if self.on_ootd is not None:
            self.on_ootd(detection, self)

    def _respond(self, action: Any, response: str | None) -> tuple[Any, tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]] | None:
        """Step the env under ``response``: ``None`` for ``"stop"`` (the caller ends the episode
        without acting), else ``(the action used, the env's step)``, the fallback's action under
        ``"fallback"``."""
        if response == "stop":
            return None
        if response == "fallback":
            action = self.fallback(self._last_obs)
        out = self.env.step(action)
        self._last_obs = out[0]
        return action, out


class OOTDProbeWrapper(ResponseMixin, ForwardsInterventions, gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Runs a fitted detector on the wrapped env and reports whether it is out of the task distribution.

    The detector experiments in a copy of the wrapped simulator, so the user's episode is not
    consumed: after a probe the env is in exactly the state it was. Every ``reset`` and ``step``
    info carries the latest verdict and what the wrapper did about it:

    | key | value |
    |---|---|
    | `info["ootd"]` | `True`/`False`, or `None` before the first probe |
    | `info["ootd_score"]` | the detector's score (higher = more OOTD, in its statistic's units: flagged above `calibration.threshold`), or `None` |
    | `info["ootd_p_value"]` | the calibrated verdict's p-value (flagged when at most the calibration's `level`; never below `calibration.p_value_floor`, `1 / (n + 1)` with `n` probes), or `None` |
    | `info["ootd_response"]` | `"none"` (the policy has control), `"report"`, `"stop"`, `"fallback"` or `"handler"` |
    | `info["ootd_harmful"]` | policy-aware guard only: `True`/`False`, or `None` |
    | `info["ootd_expected_return"]` | policy-aware guard only: the policy's mean return in copies of the env, or `None` |
    | `info["ootd_harm_p_value"]` | policy-aware guard only: that return's harm p-value, or `None` |

    Responses (``response=``), to the OOTD verdict when given as a string, or keyed on either
    verdict when given as a mapping, e.g. ``{"harmful": "stop", "ootd": "report"}``:

    | response | effect |
    |---|---|
    | `"report"` | only report (default) |
    | `"stop"` | the next step ends the episode (`truncated=True`, reward 0) without acting |
    | `"fallback"` | actions passed to `step` are replaced by `fallback(obs)` (default: :class:`SafeStop`) |
    | `"handler"` | `on_ootd(detection, wrapper)` is called ("hand over to an operator") |

    ``on_ootd`` is called on every OOTD (or, keyed so, harmful) verdict whatever the response; when
    both verdicts trigger, the more restrictive response wins (``stop`` > ``fallback`` > ``handler`` >
    ``report``).

    **When the env changes.** A verdict is of the env as it was probed. When a later reset changes
    the interventions in force (``reset(options={"do": ...})`` or ``{"undo": True}``), ``on_change``
    says what happens to it: ``"reprobe"`` probes again after that reset (the default; under
    ``when="manual"`` the default is ``"warn"``, since the wrapper then never probes by itself),
    ``"warn"`` keeps the verdict and warns once per change (:class:`StaleVerdictWarning`;
    :attr:`stale` is true until the next probe), ``"ignore"`` keeps it silently. A change is read from what the env
    reports of itself, ``env.unwrapped.causal_factors`` (the values of the factors it does not
    draw at every reset) and ``randomized_factors`` (the ranges of those it does), compared with
    what they were at the probe; it only decides *when* to probe, never the verdict, which the
    detector reaches from observations alone. A new draw of a ``randomize=`` factor from an
    unchanged range is not a change (``when="every_reset"`` probes every draw), and an
    intervention mid-episode (``wrapper.intervene(...)``, forwarded to the env) leaves the verdict
    as it was: it ends at the next reset (a monitor, :class:`~galilai_detect.passive.OODMonitorWrapper`,
    watches for shifts within an episode). On an env that reports no causal
    factors, a reset with non-empty ``options`` counts as a change.

    **Policy-aware guard.** Given the user's ``policy`` and a :class:`~galilai_detect.harm.HarmReference`
    (the same policy's returns on in-distribution probes, :func:`~galilai_detect.harm.calibrate_harm`),
    every probe also rolls the policy out for a few seeded episodes in copies of the test env and
    reports the expected return with a calibrated harm p-value
    (:func:`~galilai_detect.harm.assess_harm`), so a user can respond to "out of distribution", to
    "harmful", or to both. The copies are of the simulator, so the user's episode is not consumed.

    Args:
        env: the test environment.
        detector: a fitted detector (:class:`~galilai_detect.detection.Detector`).
        when: ``"first_reset"`` (default), ``"every_reset"`` or ``"manual"`` (only :meth:`probe`).
        response: one of the responses above, or a mapping from :data:`VERDICTS` to responses.
        fallback: for ``"fallback"``: a callable ``obs -> action`` or a model with
            ``predict(obs, deterministic=True)`` (any Stable-Baselines3 model).
        on_ootd: called as ``on_ootd(detection, wrapper)`` whenever a probe flags the env.
        on_change: ``"reprobe"``, ``"warn"`` or ``"ignore"`` (see above); ``None``: ``"reprobe"``,
            or ``"warn"`` under ``when="manual"``.
        policy: for the policy-aware guard: the user's policy (SB3 model, or callable ``obs -> action``).
        harm: for the policy-aware guard: the policy's :class:`~galilai_detect.harm.HarmReference`.

    Works inside Stable-Baselines3's ``make_vec_env(..., wrapper_class=OOTDProbeWrapper,
    wrapper_kwargs={"detector": detector})``.
    """

    def __init__(
        self,
        env: gym.Env,
        detector: Detector,
        when: str = "first_reset",
        response: str | Mapping[str, str] = "report",
        fallback: Any = None,
        on_ootd: Callable[[Detection, "OOTDProbeWrapper"], None] | None = None,
        policy: Any = None,
        harm: HarmReference | None = None,
        on_change: str | None = None,
    ) -> None:
        if when not in PROBE_WHEN:
            raise ValueError(f"when must be one of {list(PROBE_WHEN)}, got {when!r}")
        if on_change is not None and on_change not in ON_CHANGE:
            raise ValueError(f"on_change must be one of {list(ON_CHANGE)} or None, got {on_change!r}")
        responses = _check_responses(response)
        if (policy is None) != (harm is None):
            raise ValueError("the policy-aware guard needs both policy= and harm= (a HarmReference from "
                             "galilai_detect.harm.calibrate_harm); give both or neither")
        if harm is not None and not isinstance(harm, HarmReference):
            raise ValueError(f"harm must be a HarmReference, got {type(harm).__name__}")
        if policy is not None and not (callable(getattr(policy, "predict", None)) or callable(policy)):
            raise ValueError(f"policy must have predict(obs) or be callable obs -> action, got {type(policy).__name__}")
        if "harmful" in responses and harm is None:
            raise ValueError("a response keyed on 'harmful' needs the policy-aware guard: give policy= and harm=")
        if not callable(getattr(detector, "detect", None)):
            raise ValueError(f"detector must have a detect(env) method, got {type(detector).__name__}")
        if getattr(detector, "is_fitted", True) is False:
            raise ValueError("the detector is not fitted: call detector.fit(train_envs) first")
        self._init_responses(env, response, fallback, on_ootd)
        gym.utils.RecordConstructorArgs.__init__(self, detector=detector, when=when, response=response,
                                                 fallback=fallback, on_ootd=on_ootd, policy=policy, harm=harm,
                                                 on_change=on_change)
        gym.Wrapper.__init__(self, env)
        self.detector = detector
        self.when = when
        self.on_change = on_change if on_change is not None else ("warn" if when == "manual" else "reprobe")
        self.policy = policy
        self.harm = harm
        self.harm_check: HarmCheck | None = None
        self.detection: Detection | None = None
        self._probed_once = False
        #: What the env reported of its interventions at the latest probe, and at the latest reset.
        self._probed_key: Any = None
        self._seen_key: Any = None
        self._resets_with_options = 0

    @property
    def flagged(self) -> bool:
        """Whether the latest probe found the env out of the task distribution."""
        return self.detection is not None and bool(self.detection.is_ootd)

    @property
    def harmful(self) -> bool:
        """Whether the latest policy-aware probe found the env harmful to the policy."""
        return self.harm_check is not None and self.harm_check.harmful

    @property
    def stale(self) -> bool:
        """Whether a reset changed the interventions in force since the latest probe (the verdict
        is then of the env as it was; ``on_change="reprobe"`` never leaves it so)."""
        return self._probed_once and self._seen_key != self._probed_key

    @property
    def active_response(self) -> str | None:
        """The response in force: the most restrictive one among the verdicts that triggered, or ``None``."""
        triggered = [r for verdict, r in self.responses.items()
                     if (verdict == "ootd" and self.flagged) or (verdict == "harmful" and self.harmful)]
        return max(triggered, key=RESPONSES.index) if triggered else None

    def probe(self) -> Detection:
        """Run the detector on (a copy of) the wrapped env now, and the policy-aware guard's rollouts
        if it has one; return and remember the verdict."""
        detection = self.detector.detect(self.env)
        harm_check = assess_harm(self.policy, self.env, self.harm) if self.harm is not None else None
        self.detection, self.harm_check = detection, harm_check
        self._probed_once = True
        self._probed_key = self._seen_key = self._interventions()
        if detection.is_ootd or ("harmful" in self.responses and self.harmful):
            self._handle(detection)
        return detection

    def _interventions(self) -> Any:
        """What the env reports of the interventions in force, to compare across resets: the values
        of the factors it does not draw at every reset and the ranges of those it does; for an env
        without causal factors, how many resets had options."""
        env = self.env.unwrapped
        values, ranges = getattr(env, "causal_factors", None), getattr(env, "randomized_factors", None)
        if not isinstance(values, Mapping):
            return self._resets_with_options
        ranges = dict(ranges) if isinstance(ranges, Mapping) else {}
        return (tuple(sorted((k, v) for k, v in values.items() if k not in ranges)), tuple(sorted(ranges.items())))

    def _report(self, info: dict[str, Any]) -> dict[str, Any]:
        info["ootd"] = None if self.detection is None else bool(self.detection.is_ootd)
        info["ootd_score"] = None if self.detection is None else float(self.detection.score)
        p = None if self.detection is None else self.detection.info.get("p_value")
        info["ootd_p_value"] = None if p is None else float(p)
        info["ootd_response"] = self.active_response or "none"
        if self.harm is not None:
            check = self.harm_check
            info["ootd_harmful"] = None if check is None else bool(check.harmful)
            info["ootd_expected_return"] = None if check is None else check.mean_return
            info["ootd_harm_p_value"] = None if check is None else check.p_value
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self._last_obs = obs
        self._resets_with_options += bool(options)  # the key of an env that reports no causal factors
        key, previous = self._interventions(), self._seen_key
        changed, self._seen_key = self._probed_once and key != self._probed_key, key
        if self.when == "every_reset" or (self.when == "first_reset" and not self._probed_once):
            self.probe()  # after the reset: the interventions of this episode are in force
        elif changed and self.on_change == "reprobe":
            self.probe()
        elif changed and self.on_change == "warn" and key != previous:  # once per change, not every reset
            warnings.warn(StaleVerdictWarning(
                "this reset changed the interventions in force since the env was probed: the verdict "
                f"(ootd={self.flagged}) is of the env as it was; call probe(), or wrap with on_change='reprobe'"),
                stacklevel=2)
        return obs, self._report(info)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        stepped = self._respond(action, self.active_response)
        if stepped is None:  # "stop"
            return self._last_obs, 0.0, False, True, self._report({})
        obs, reward, terminated, truncated, info = stepped[1]
        return obs, reward, terminated, truncated, self._report(info)
