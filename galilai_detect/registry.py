"""Detectors by name, so tools (the benchmark, the CLI) can load any detector without code changes.

Names: ``"galilai"``, ``"pnn"``, or ``"package.module:ClassName"`` for a user's own detector (any
class with ``fit(train_envs, seed=...)`` and ``detect(test_env) -> Detection``).
"""

from __future__ import annotations

import importlib
from typing import Any

from galilai_detect.detection import Detector

__all__ = ["DETECTORS", "make_detector", "resolve_detector_class"]

#: Built-in detectors: name -> "module:Class" (imported lazily: the PNN needs torch).
DETECTORS: dict[str, str] = {
    "galilai": "galilai_detect.galilai.detector:GalilAIDetector",
    "pnn": "galilai_detect.pnn.detector:PNNDetector",
}


def resolve_detector_class(name: str) -> type:
    """The detector class called ``name`` (a built-in name or ``"module:Class"``)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"a detector name must be a non-empty string, got {name!r}")
    target = DETECTORS.get(name, name)
    if ":" not in target:
        raise ValueError(f"unknown detector {name!r}; use one of {sorted(DETECTORS)} or 'package.module:ClassName'")
    module_name, _, attr = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError as e:
        raise ValueError(f"cannot import module {module_name!r} of detector {name!r}: {e}") from e
    cls = getattr(module, attr, None)
    if cls is None:
        raise ValueError(f"module {module_name!r} has no attribute {attr!r}")
    if not (callable(getattr(cls, "fit", None)) and callable(getattr(cls, "detect", None))):
        raise ValueError(f"{target} is not a detector: it needs fit(train_envs, seed=...) and detect(test_env)")
    return cls


def make_detector(name: str, **kwargs: Any) -> Detector:
    """Instantiate the detector called ``name`` with ``kwargs``."""
    return resolve_detector_class(name)(**kwargs)
