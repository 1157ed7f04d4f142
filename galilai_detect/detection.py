"""The result every detector returns, and the interface every detector implements."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import gymnasium as gym

__all__ = ["Detection", "Detector", "CalibratedDetector"]


@dataclass(frozen=True)
class Detection:
    """A detector's verdict on one test environment.

    Attributes:
        is_ootd: Whether the test env is out of the task distribution the detector was fitted on.
        score: Continuous evidence; higher means more OOTD. Comparable across test envs for one
            fitted detector (used for AUROC and friends), not across detectors.
        info: Detector-specific diagnostics (belief set, clusters, rewards, ...).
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

    The benchmark gives probes to every detector of a sweep that has ``calibrate``.
    """

    def calibrate(self, envs: Sequence[gym.Env]) -> "CalibratedDetector":
        """Calibrate the fitted detector on in-distribution ``envs``; return ``self``."""
        ...
