"""Detectors by name."""

from __future__ import annotations

import pytest

from galilai_detect import GalilAIDetector, make_detector
from galilai_detect.registry import accepted_settings, detector_params, resolve_detector_class


class _NoSeed:
    def fit(self, train_envs, seed=None):
        return self

    def detect(self, test_env):
        raise AssertionError("not called")


class _Settings:
    def __init__(self, threshold=1.0, *, n_threads=None):
        self.threshold, self.n_threads = threshold, n_threads

    def fit(self, train_envs, seed=None):
        return self

    def detect(self, test_env, seed=None):
        raise AssertionError("not called")


class _AnyKwargs(_Settings):
    def __init__(self, **kwargs):
        super().__init__(**kwargs)

    def get_params(self):
        return {"threshold": self.threshold}


def test_builtin_and_dotted_names():
    assert resolve_detector_class("galilai") is GalilAIDetector
    assert resolve_detector_class("galilai_detect.galilai:GalilAIDetector") is GalilAIDetector
    det = make_detector("galilai", k=4, progress=False)
    assert isinstance(det, GalilAIDetector) and det.k == 4


@pytest.mark.parametrize("name,message", [
    ("nearest", "unknown detector"),
    ("", "non-empty"),
    ("no_such_module_xyz:Thing", "cannot import"),
    ("galilai_detect.galilai:Nope", "no attribute"),
    ("galilai_detect.detection:Detection", "not a detector"),
    ("test_registry:_NoSeed", "must take a seed"),
])
def test_bad_names(name, message):
    with pytest.raises(ValueError, match=message):
        resolve_detector_class(name)


def test_execution_settings_only_where_named():
    execution = {"n_threads": 1, "progress": False}
    assert accepted_settings(_Settings, execution) == {"n_threads": 1}
    assert accepted_settings(_AnyKwargs, execution) == {}  # **kwargs alone names nothing
    det = make_detector(_Settings, {"threshold": 2.0}, execution=execution)
    assert (det.threshold, det.n_threads) == (2.0, 1)
    det = make_detector("test_registry:_Settings", {"n_threads": 4}, execution=execution, threshold=3.0)
    assert (det.threshold, det.n_threads) == (3.0, 4)  # the caller's arguments win
    assert make_detector(_AnyKwargs, execution=execution).n_threads is None


def test_detector_params():
    assert detector_params(_AnyKwargs(threshold=2.0), {"x": 1}) == {"threshold": 2.0}
    assert detector_params(_Settings(), {"x": 1}) == {"x": 1}
