"""Out-of-task-distribution detectors that experiment actively in a test environment.

* :class:`GalilAIDetector`: causal curiosity + belief verification (the paper's method,
  :mod:`galilai_detect.galilai`);
* :class:`PNNDetector`: the paper's probabilistic-ensemble baseline (:mod:`galilai_detect.pnn`;
  imported on first use, since it needs torch);
* :class:`OOTDProbeWrapper`: a ``gymnasium.Wrapper`` that probes the env it wraps;
* :class:`Detection`, :class:`Detector`: the result and the interface every detector shares;
  :func:`make_detector`: detectors by name;
* :func:`fit_envs`: a :class:`~galilai_envs.TaskDistribution`'s training and probe envs, for a
  ``fit`` of your own.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from galilai_detect.detection import CalibratedDetector, Detection, Detector
from galilai_detect.fit_envs import FitEnvs, fit_envs
from galilai_detect.galilai import CEMConfig, Experiment, GalilAIDetector
from galilai_detect.registry import make_detector
from galilai_detect.wrapper import OOTDProbeWrapper

if TYPE_CHECKING:
    from galilai_detect.pnn.detector import PNNDetector

__all__ = ["Detection", "Detector", "CalibratedDetector", "GalilAIDetector", "PNNDetector", "Experiment",
           "CEMConfig", "OOTDProbeWrapper", "make_detector", "fit_envs", "FitEnvs"]
__version__ = "0.1.0"


def __getattr__(name: str) -> Any:
    if name == "PNNDetector":  # imported when asked for: torch takes a second or two to import
        from galilai_detect.pnn.detector import PNNDetector

        return PNNDetector
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
