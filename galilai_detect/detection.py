"""The result every detector returns, and the interface every detector implements."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym
import numpy as np

__all__ = ["Detection", "Detector", "CalibratedDetector", "uses_calibration", "UNSTABLE_REASON", "unstable_detection", "describe_env",
           "check_stable"]

#: Why a detection flags a test env whose simulation diverged (``info["reason"]``).
UNSTABLE_REASON = "the experiment made the test env's simulation diverge, which it did in no training env"


@dataclass(frozen=True)
class Detection:
    """A detector's verdict on one test environment.

    Attributes:
        is_ootd: Whether the test env is out of the task distribution the detector was fitted on.
        score: Continuous evidence; higher means more OOTD. In the units of the detector's
            statistic (a calibrated detector names it in ``info["statistic"]`` and flags scores
            above ``calibration.threshold``), so comparable across test envs for one fitted
            detector (used for AUROC and friends), not across detectors.
        info: Detector-specific diagnostics (belief set, clusters, rewards, ...). A calibrated
            detector's ``info["p_value"]`` is conformal: never below ``1 / (n + 1)`` with ``n``
            probes (``calibration.p_value_floor``), reached by any score above every probe's.
    """

    is_ootd: bool
    score: float
    info: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Detector(Protocol):
    """What the benchmark and the wrappers need of a detector.

    A detector never reads the test env's causal factor values: it may copy the simulator as a
    black box and act in it, and it sees only observations. The same seeds give the same
    verdicts and scores on every run.
    """

    def fit(self, train_envs: Sequence[gym.Env], seed: int | None = None) -> "Detector":
        """Learn what the training distribution looks like; return ``self``."""
        ...

    def detect(self, test_env: gym.Env, seed: int | None = None) -> Detection:
        """Decide whether ``test_env`` is out of the task distribution seen in ``fit``.

        ``seed`` seeds whatever randomness the detection uses (``None``: one derived from the fit,
        so a fitted detector answers the same way every time).
        """
        ...


@runtime_checkable
class CalibratedDetector(Detector, Protocol):
    """A detector that can set its threshold from in-distribution probe envs the caller gives.

    The benchmark gives probes to every detector of a sweep that has ``calibrate``, except one
    whose ``uses_calibration`` attribute is false (:func:`uses_calibration`): a verdict that
    reads no calibration (GalilAI's ``verdict="paper"``) is not made to pay for one.
    """

    def calibrate(self, envs: Sequence[gym.Env]) -> "CalibratedDetector":
        """Calibrate the fitted detector on in-distribution ``envs``; return ``self``."""
        ...


def uses_calibration(detector: Any) -> bool:
    """Whether ``detector`` has ``calibrate`` and its verdict reads the calibration: its
    ``uses_calibration`` attribute, true when it has none (a detector with ``calibrate`` is taken
    to need it unless it says otherwise)."""
    return isinstance(detector, CalibratedDetector) and bool(getattr(detector, "uses_calibration", True))


def unstable_detection(statistic: str, p_value: float | None, **info: Any) -> Detection:
    """The verdict of every detector on a test env that diverged under an experiment no training
    env diverged under: OOTD, score ``inf`` (more extreme than any stable env's), and ``info`` with
    ``unstable=True``, ``p_value`` (that of ``inf`` among the probes, or ``None`` uncalibrated),
    ``statistic``, ``reason`` and whatever else the detector adds."""
    return Detection(True, float("inf"), {**info, "unstable": True, "p_value": p_value, "statistic": statistic,
                                          "reason": UNSTABLE_REASON})


def describe_env(env: gym.Env, index: int, what: str = "training env") -> str:
    """``"training env #1 (GalilAI/Hopper-v0; mass=2, gravity=-9.81)"``: an env named for an error.

    Lists the causal factors in force, for the envs a user handed over as samples of the
    distribution (training and probe envs); a detector never calls it on a test env.
    """
    base = env.unwrapped
    name = env.spec.id if env.spec is not None else type(base).__name__
    try:
        factors = dict(getattr(base, "causal_factors", {}))
    except Exception:  # an env whose factors cannot be read is still named by its index
        factors = {}
    if not factors:
        return f"{what} #{index} ({name})"
    return f"{what} #{index} ({name}; " + ", ".join(f"{k}={v:g}" for k, v in factors.items()) + ")"


def check_stable(valid: np.ndarray, envs: Sequence[gym.Env], what: str, experiments: str) -> None:
    """``ValueError`` naming the env that diverged most often unless every env ran stably.

    Args:
        valid: ``(plans, envs)``, whether each env ran stably under each experiment.
        envs: the envs, in the order of ``valid``'s columns (named in the message).
        what: what the envs are (``"training env"``, ``"probe env"``).
        experiments: what the plans are, for the message (``"the learned experiments"``).
    """
    valid = np.asarray(valid, dtype=bool)
    diverged = (~valid).sum(axis=0)
    if not diverged.any():
        return
    i = int(np.argmax(diverged))
    others = int(np.count_nonzero(diverged)) - 1
    also = f" (and {others} more {what}s)" if others else ""
    raise ValueError(f"{describe_env(envs[i], i, what)}{also} diverged numerically in {int(diverged[i])} of "
                     f"{valid.shape[0]} rollouts of {experiments}: its simulation is unstable; fix or leave out "
                     "that env")
