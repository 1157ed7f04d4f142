"""PNNDetector: the paper's baseline on Hopper, the shared Detector interface, persistence, errors."""

from __future__ import annotations

import copy
import dataclasses
import gc
import json
import weakref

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
    assert det.grid_axes is None and PNNDetector.load(tmp_path / "pnn").grid_axes is None  # fitted on a list
    state = det.get_state()
    axes = {"mass": [0.2, 1.1, 2.0]}  # what a fit(dist) records, kept by a save
    assert PNNDetector.from_state(dataclasses.replace(state, meta={**state.meta, "grid_axes": axes})).grid_axes == axes
    with pytest.raises(ValueError, match="grid_axes"):
        PNNDetector.from_state(dataclasses.replace(state, meta={**state.meta, "grid_axes": {"mass": [0.2]}}))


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


# -- cost options and devices ------------------------------------------------------------------------
TINY = {"search": CEMConfig(n_plans=6, n_iterations=2), "ensemble_size": 3, "hidden_sizes": (16, 16), "epochs": 2,
        "progress": False, "alpha": 0.1}


@pytest.fixture(scope="module")
def tiny_envs():
    return [hopper(mass=m) for m in (0.4, 1.0, 1.6)], [hopper(mass=float(m)) for m in np.linspace(0.45, 1.55, 9)]


@pytest.fixture(scope="module")
def tiny(tiny_envs) -> PNNDetector:
    train, probes = tiny_envs
    return PNNDetector(**TINY).fit(train, seed=0, probe_envs=probes)


def test_a_calibration_copies_its_probes_one_at_a_time(monkeypatch, tiny_envs):
    # a pybullet TriFinger copy holds a physics server of its own (about 50 MB): every probe copied
    # before the first was rolled out cost gigabytes on a fit of a distribution
    from galilai_detect.backends import MujocoBackend

    train, probes = tiny_envs
    made: list[weakref.ref] = []
    most, copy_env = [0], MujocoBackend.copy_env

    def counted(env: gym.Env):
        c = copy_env(env)
        gc.collect()
        made.append(weakref.ref(c))
        most[0] = max(most[0], sum(r() is not None for r in made))
        return c

    monkeypatch.setattr(MujocoBackend, "copy_env", staticmethod(counted))
    det = PNNDetector(**TINY).fit(train, seed=0, probe_envs=probes)
    assert len(det.calibration_scores) == len(probes)
    assert most[0] <= len(train) + 2, most  # the training copies, and a probe's (the next one made as it is dropped); 12 before


def test_a_stacked_calibration_gives_the_same_scores(tiny, tiny_envs):
    # the calibration's test models trained as one stack: per member the same updates, so the same
    # models and scores to float roundoff (elementwise kernels may round a row differently when it
    # falls elsewhere in a larger tensor)
    train, probes = tiny_envs
    assert not tiny.stacks  # the CPU's default: one model after another
    stacked = copy.deepcopy(tiny)
    stacked.stack = True
    assert stacked.stacks
    assert stacked.calibrate(probes).calibration_scores == pytest.approx(tiny.calibration_scores, rel=1e-6)
    paper = PNNDetector(**{**TINY, "verdict": "paper", "calibration_envs": 2}, threshold=1.0).fit(train, seed=1)
    many = copy.deepcopy(paper)
    many.stack = True
    want = paper.calibrate(probes, seeds=2).calibration_scores
    assert many.calibrate(probes, seeds=2).calibration_scores == pytest.approx(want, rel=1e-6)
    assert len(many.calibration_scores) == 4 and many.threshold == pytest.approx(paper.threshold, rel=1e-6)
    with pytest.raises(ValueError, match="stack"):
        PNNDetector(stack="yes")


def test_test_epochs_and_warm_start_are_named_departures(tiny, tiny_envs, monkeypatch, tmp_path):
    from galilai_detect.pnn import ProbabilisticEnsemble

    train, probes = tiny_envs
    fits = []
    original = ProbabilisticEnsemble.fit

    def spy(self, *args, **kwargs):
        fits.append((kwargs["epochs"], kwargs.get("init")))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(ProbabilisticEnsemble, "fit", spy)
    det = PNNDetector(**{**TINY, "epochs": 3}, test_epochs=1, warm_start=True).fit(train, seed=0, probe_envs=probes)
    d = det.detect(hopper(gravity=-19.6))
    # the training model: 3 epochs from fresh weights; every test model (9 probes, 1 cell): 1 epoch from it
    assert fits[0] == (3, None) and len(fits) == 11
    assert all(epochs == 1 and init is det.model for epochs, init in fits[1:])
    assert np.isfinite(d.score) and d.info["p_value"] == det.calibration.p_value(d.score)
    params = det.get_params()
    assert (params["test_epochs"], params["warm_start"]) == (1, True)
    assert tiny.get_params()["test_epochs"] is None and tiny.get_params()["warm_start"] is False
    det.save(tmp_path / "cheap")
    loaded = PNNDetector.load(tmp_path / "cheap")
    assert (loaded.test_epochs, loaded.warm_start) == (1, True)
    assert loaded.detect(hopper(gravity=-19.6)).score == d.score
    for bad in ({"test_epochs": 0}, {"warm_start": None}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            PNNDetector(**bad)


def test_models_live_on_the_given_device(tiny, tiny_envs, tmp_path):
    train, probes = tiny_envs
    env = hopper(gravity=-19.6)
    assert PNNDetector(device="cpu").device == torch.device("cpu")
    det = PNNDetector(**TINY, device=torch.device("cpu")).fit(train, seed=0, probe_envs=probes)
    assert det.device == torch.device("cpu") and det.get_params()["device"] == "cpu"
    assert all(t.device.type == "cpu" for t in det.model.state_dict().values())
    assert det.calibration_scores == tiny.calibration_scores and det.detect(env).score == tiny.detect(env).score
    tiny.save(tmp_path / "pnn")
    for device in (None, "cpu", torch.device("cpu")):
        loaded = PNNDetector.load(tmp_path / "pnn", device=device)
        assert loaded.device == torch.device("cpu") and loaded.detect(env).score == tiny.detect(env).score
    with pytest.raises(ValueError, match="not a torch device"):
        PNNDetector.load(tmp_path / "pnn", device="gpu0")
    from galilai_detect.persistence import _device_param

    with pytest.raises(ValueError, match="takes no device"):
        _device_param(GalilAIDetector, "cpu")


def test_a_bad_device_is_refused_before_anything_runs(tiny):
    for bad, message in (("gpu0", "not a torch device"), (3, "device must be"), (None, "device must be")):
        with pytest.raises(ValueError, match=message):
            PNNDetector(device=bad)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="'cuda' is not available on this machine"):
            PNNDetector(device="cuda")
        # a state saved on a GPU: refused here unless loaded onto a device this machine has
        state = tiny.get_state()
        gpu = dataclasses.replace(state, params={**state.params, "device": "cuda"})
        with pytest.raises(ValueError, match="not available"):
            PNNDetector.from_state(gpu)
        cpu = PNNDetector.from_state(dataclasses.replace(gpu, params={**gpu.params, "device": "cpu"}))
        assert cpu.calibration_scores == tiny.calibration_scores


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_a_gpu_gives_the_cpus_scores_to_float_tolerance(tiny, tiny_envs):
    train, probes = tiny_envs
    gpu = PNNDetector(**TINY, device="cuda").fit(train, seed=0, probe_envs=probes)
    assert gpu.stacks and gpu.model.max_logvar.device.type == "cuda"
    np.testing.assert_allclose(gpu.calibration_scores, tiny.calibration_scores, rtol=1e-3)


def test_detect_many_equals_detect_and_the_harness_batches_a_stacking_pnns_cells(tiny, monkeypatch):
    from bench_fakes import tiny_sweep

    from galilai_detect.bench import DetectorSpec
    from galilai_detect.bench import work as work_mod
    from galilai_detect.bench.protocols import protocol_of

    envs = [hopper(gravity=-19.6), hopper(mass=1.2)]
    one = [tiny.detect(e, seed=s) for e, s in zip(envs, (3, None), strict=True)]
    stacked = copy.deepcopy(tiny)
    stacked.stack = True
    many = stacked.detect_many(envs, [3, None])
    assert [d.score for d in many] == pytest.approx([d.score for d in one], rel=1e-6)
    assert [(d.is_ootd, d.info.keys()) for d in many] == [(d.is_ootd, d.info.keys()) for d in one]
    assert tiny.detect_many([]) == [] and not tiny.batches_detections and stacked.batches_detections
    with pytest.raises(ValueError, match="one seed"):
        tiny.detect_many(envs, [0])

    params = {"search": {"n_plans": 6, "n_iterations": 2}, "ensemble_size": 3, "hidden_sizes": [16, 16], "epochs": 2,
              "verdict": "paper", "threshold": 1.0}
    sweep = tiny_sweep(name="stacked", seeds=1, detectors=[DetectorSpec("pnn", params, label="one"),
                                                            DetectorSpec("pnn", {**params, "stack": True}, label="all")])
    units = [protocol_of(sweep).unit(sweep, spec, 0, tuple(sweep.cells), sweep.identity(), k)
             for k, spec in enumerate(sweep.detectors)]
    batches = []
    original = PNNDetector.detect_many

    def spy(self, test_envs, seeds=None):
        batches.append(len(test_envs))
        return original(self, test_envs, seeds)

    monkeypatch.setattr(PNNDetector, "detect_many", spy)
    alone, together = ([(r.status.value, r.score, r.is_ootd) for r in work_mod.run_unit(u)] for u in units)
    assert batches == [4] and all(status == "ok" for status, _, _ in alone + together)
    assert [s for _, s, _ in together] == pytest.approx([s for _, s, _ in alone], rel=1e-6)

    def broken(self, test_envs, seeds=None):
        raise RuntimeError("a batch that fails")

    monkeypatch.setattr(PNNDetector, "detect_many", broken)  # detected again cell by cell: one model at a time
    assert [(r.status.value, r.score, r.is_ootd) for r in work_mod.run_unit(units[1])] == alone
