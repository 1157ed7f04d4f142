"""Passive OOD detectors: they watch the policy's own transitions while it acts.

Where GalilAI and the PNN probe a test env *before* the policy acts, these score every transition
``(obs, action, next_obs)`` of a deployment and raise an alarm once an aggregated score crosses a
calibrated threshold:

* :class:`Transitions`, :func:`collect_transitions`: the data (from an env and a policy);
* :class:`PassiveDetector`: the protocol, ``fit(transitions) -> self``, ``score(transitions)``;
* :class:`PEDMDetector` (``"pedm"``), :class:`GaussianDetector` (``"gaussian"``),
  :class:`KNNDetector` (``"knn"``), :class:`LinearGaussianDetector` (``"linear"``), by name through
  :func:`galilai_detect.registry.make_passive_detector`;
* :class:`Raw`, :class:`WindowMean`, :class:`CUSUM`: streaming aggregates;
* :func:`calibrate`: an :class:`AlarmThreshold` at a false-alarm rate ``alpha`` per step or per episode
  (the split-conformal test of :mod:`galilai_detect.conformal`);
* :class:`OODMonitorWrapper`: the online monitor; :func:`auroc`: per-step quality;
* :func:`make_policy`, :func:`standing_policy`, :class:`PDPosePolicy`: scripted policies that keep
  a robot in states where a shift shows (:mod:`.policies`).

:class:`PEDMDetector` needs torch; it is imported on first use.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from galilai_detect.passive.aggregates import CUSUM, Raw, WindowMean, cusum, window_mean
from galilai_detect.passive.base import PassiveDetector
from galilai_detect.passive.calibration import AlarmThreshold, calibrate, calibrate_scores, first_alarms
from galilai_detect.passive.classical import GaussianDetector, KNNDetector, LinearGaussianDetector
from galilai_detect.passive.metrics import auroc
from galilai_detect.passive.monitor import OODMonitorWrapper
from galilai_detect.passive.policies import POLICIES, PDPosePolicy, make_policy, random_policy, standing_policy
from galilai_detect.passive.transitions import RandomPolicy, Transitions, collect_transitions

if TYPE_CHECKING:
    from galilai_detect.passive.pedm import PEDMDetector

__all__ = ["Transitions", "RandomPolicy", "collect_transitions", "PassiveDetector", "PEDMDetector",
           "GaussianDetector", "KNNDetector", "LinearGaussianDetector", "Raw", "WindowMean", "CUSUM", "window_mean", "cusum",
           "AlarmThreshold", "calibrate", "calibrate_scores", "first_alarms", "OODMonitorWrapper", "auroc",
           "POLICIES", "PDPosePolicy", "make_policy", "standing_policy", "random_policy"]


def __getattr__(name: str) -> Any:
    if name == "PEDMDetector":  # torch takes a second or two to import
        from galilai_detect.passive.pedm import PEDMDetector

        return PEDMDetector
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
