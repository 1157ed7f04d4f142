"""PNNDetector: the paper's baseline on Hopper, the shared Detector interface, persistence, errors."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

import galilai_envs  # noqa: F401
from galilai_detect import CEMConfig, Detector, GalilAIDetector, PNNDetector, make_detector
from galilai_detect.persistence import load_detector

SMALL = {"search": CEMConfig(n_plans=20, n_iterations=2), "ensemble_size": 5, "hidden_sizes": (64, 64),
         "epochs": 30, "calibration_seeds": 1, "calibration_envs": 2, "progress": False, "verdict": "paper"}
SEEDS = (0, 1, 2)


def hopper(**do) -> gym.Env:
    return gym.make("GalilAI/Hopper-v0", do=do)


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # small models: a second thread only adds contention
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def fitted() -> dict[int, PNNDetector]:
    train = [hopper(mass=float(m)) for m in np.linspace(0.2, 2.0, 5)]
    return {s: PNNDetector(**SMALL).fit(train, seed=s) for s in SEEDS}


def test_strong_gravity_scores_above_an_in_distribution_env_for_most_seeds(fitted):
    above = [fitted[s].detect(hopper(gravity=-19.6)).score > fitted[s].detect(hopper(mass=1.3)).score for s in SEEDS]
    assert sum(above) >= 2, above


def test_threshold_is_the_mean_calibration_score(fitted):
    det = fitted[0]
    assert len(det.calibration_scores) == SMALL["calibration_envs"] * SMALL["calibration_seeds"]
    assert det.threshold == pytest.approx(np.mean(det.calibration_scores))
    d = det.detect(hopper(gravity=-19.6))
    assert d.is_ootd == (d.score > det.threshold) and d.info["threshold"] == det.threshold
    assert det.calibrate([hopper(mass=1.1), hopper(mass=0.7)], seeds=1) is det
    assert len(det.calibration_scores) == 2 and det.threshold == pytest.approx(np.mean(det.calibration_scores))


def test_same_seed_same_score(fitted):
    a = fitted[1].detect(hopper(gravity_x=5.0))
    b = fitted[1].detect(hopper(gravity_x=5.0))
    assert a.score == b.score and a.is_ootd == b.is_ootd


def test_saves_and_loads_like_galilai_without_pickle(fitted, tmp_path):
    det = fitted[2]
    det.save(tmp_path / "pnn")
    meta = json.loads((tmp_path / "pnn" / "detector.json").read_text())
    assert meta["format"] == "galilai-detector" and meta["detector"] == "pnn"
    with np.load(tmp_path / "pnn" / "arrays.npz", allow_pickle=False) as z:  # the ensemble's tensors included
        assert any(k.startswith("model.") for k in z.files)
    env = hopper(gravity=-2.0)
    for loaded in (PNNDetector.load(tmp_path / "pnn"), load_detector(tmp_path / "pnn")):
        assert isinstance(loaded, PNNDetector)
        assert loaded.detect(env).score == det.detect(env).score and loaded.threshold == det.threshold
    with pytest.raises(ValueError, match="not a GalilAIDetector"):
        GalilAIDetector.load(tmp_path / "pnn")


def test_both_detectors_share_the_interface_and_are_nameable():
    assert isinstance(make_detector("pnn", **SMALL), Detector)
    assert isinstance(GalilAIDetector(), Detector)
    assert isinstance(make_detector("pnn", epochs=3), PNNDetector)


def test_calibrated_verdict_on_held_out_probes(tmp_path):
    quick = {**SMALL, "verdict": "calibrated", "alpha": 0.1, "epochs": 5}
    train = [hopper(mass=m) for m in (0.4, 0.9, 1.4, 1.9)]
    probes = [hopper(mass=m) for m in np.linspace(0.45, 1.85, 9)]
    uncalibrated = PNNDetector(**quick).fit(train, seed=0)
    with pytest.raises(RuntimeError, match="calibrate"):
        uncalibrated.detect(hopper())
    with pytest.raises(ValueError, match="at least 9"):
        uncalibrated.calibrate(probes[:5])
    det = PNNDetector(**quick).fit(train, seed=0, probe_envs=probes)
    assert det.calibration is not None and len(det.calibration.probe_statistics) == 9
    d = det.detect(hopper(gravity=-19.6))
    assert d.info["p_value"] == det.calibration.p_value(d.score) and d.is_ootd == (d.info["p_value"] <= 0.1)
    det.save(tmp_path / "pnn")
    assert PNNDetector.load(tmp_path / "pnn").detect(hopper(gravity=-19.6)).info["p_value"] == d.info["p_value"]


def test_bad_input(fitted, tmp_path, monkeypatch):
    with pytest.raises(RuntimeError, match="fit"):
        PNNDetector().detect(hopper())
    with pytest.raises(ValueError, match="spaces differ"):
        fitted[0].detect(gym.make("GalilAI/Walker2d-v0"))
    monkeypatch.chdir(tmp_path)  # MuJoCo logs the divergence to MUJOCO_LOG.TXT in the cwd
    diverging = hopper()
    diverging.unwrapped.model.opt.timestep = 0.5  # every rollout blows up: flagged, as GalilAI flags it
    d = fitted[0].detect(diverging)
    assert d.is_ootd and d.score == float("inf") and d.info["unstable"]
    with pytest.raises(ValueError, match="calibration"):
        PNNDetector(calibration_seeds=0)
