"""A detector of your own, end to end: registered by entry point, benchmarked, its errors shown, saved."""

from __future__ import annotations

import os
import textwrap

import gymnasium as gym
import numpy as np
import pytest
from bench_fakes import FAKE, tiny_sweep

import galilai_envs  # noqa: F401
from galilai_detect import Detection, fit_envs, make_detector
from galilai_detect.bench import DetectorSpec, run_sweep
from galilai_detect.cli import main
from galilai_detect.passive import GaussianDetector, KNNDetector, LinearGaussianDetector, Transitions
from galilai_detect.persistence import CorruptDetectorError, load_detector, save_detector
from galilai_detect.registry import (
    registered_detectors,
    resolve_detector_class,
    resolve_passive_detector_class,
)
from galilai_envs import TaskDistribution

DETECTORS_MODULE = '''
import os

from galilai_detect import Detection
from galilai_detect.passive import GaussianDetector


class PidDetector:
    """Flags everything; its info names the process that ran it."""

    def fit(self, train_envs, seed=None):
        return self

    def detect(self, test_env, seed=None):
        return Detection(True, 1.0, {"pid": os.getpid()})


class MyPassive(GaussianDetector):
    pass
'''


def _install(root, dist, entry_points, module="gx_custom_detectors"):
    """A package ``module`` and its metadata, as `pip install` would leave them, in ``root``."""
    (root / f"{module}.py").write_text(DETECTORS_MODULE)
    info = root / f"{dist.replace('-', '_')}-0.1.dist-info"  # escaped as pip names it
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(textwrap.dedent(entry_points))


@pytest.fixture
def installed(tmp_path, monkeypatch):
    """A package registering ``pid-detector`` (active) and ``my-passive`` (passive) on ``sys.path``,
    and a current directory in which it is not."""
    site = tmp_path / "site"
    site.mkdir()
    _install(site, "gx-custom", """
        [galilai_detect.detectors]
        pid-detector = gx_custom_detectors:PidDetector
        galilai = gx_custom_detectors:PidDetector

        [galilai_detect.passive_detectors]
        my-passive = gx_custom_detectors:MyPassive
        """)
    monkeypatch.syspath_prepend(str(site))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    return site


def test_an_installed_package_registers_detectors_by_short_name(installed):
    assert registered_detectors()["pid-detector"] == "gx_custom_detectors:PidDetector"
    cls = resolve_detector_class("pid-detector")
    assert cls.__name__ == "PidDetector" and isinstance(make_detector("pid-detector"), cls)
    assert resolve_detector_class("galilai").__name__ == "GalilAIDetector"  # a built-in name is never taken
    assert resolve_passive_detector_class("my-passive").__name__ == "MyPassive"
    with pytest.raises(ValueError, match=r"unknown detector 'pid-detectr'; use one of \['galilai', 'pnn', 'pid-detector'\]"):
        resolve_detector_class("pid-detectr")
    with pytest.raises(ValueError, match="unknown passive detector"):
        resolve_passive_detector_class("pid-detector")  # the registries stay apart


def test_two_packages_registering_one_name_is_an_error(installed):
    other = installed.parent / "other"
    other.mkdir()
    _install(other, "gx-other", "[galilai_detect.detectors]\npid-detector = gx_other:Thing\n", module="gx_other")
    import sys

    sys.path.insert(0, str(other))
    try:
        with pytest.raises(ValueError, match="'pid-detector'.*registered twice.*by gx-(custom|other) and .* by gx-(custom|other)"):
            resolve_detector_class("pid-detector")
    finally:
        sys.path.remove(str(other))


def test_worker_processes_resolve_a_registered_name_whatever_the_directory(installed, tmp_path):
    sweep = tiny_sweep(name="registered", seeds=1, detectors=[DetectorSpec("pid-detector")])
    summary = run_sweep(sweep, tmp_path / "out", executor="local", workers=1, progress=False)
    assert (summary.ok, summary.errors) == (4, 0)
    from galilai_detect.bench import ResultStore
    from galilai_detect.bench.runner import DB_NAME

    with ResultStore(tmp_path / "out" / DB_NAME) as store:
        pids = {r["info"]["pid"] for r in store.rows(sweep)}
    assert len(pids) == 1 and os.getpid() not in pids  # computed in a worker process


def test_an_unavailable_detector_is_an_error_unless_skipped(tmp_path, capsys):
    sweep = tiny_sweep(name="ghostly", seeds=1,
                       detectors=[DetectorSpec(FAKE), DetectorSpec("no_such_module_xyz:Det", label="ghost")])
    path = sweep.save(tmp_path / "ghostly.toml")
    out = tmp_path / "out"
    assert main(["bench", "run", str(path), "--out", str(out), "--executor", "inline", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "'ghost': cannot import module 'no_such_module_xyz'" in err and "--skip-unavailable" in err
    assert not (out / "results.db").exists()  # refused before any work
    assert main(["bench", "run", str(path), "--out", str(out), "--executor", "inline", "--no-progress",
                 "--skip-unavailable"]) == 0
    captured = capsys.readouterr()
    assert "4 ok, 0 errors" in captured.out and "skipping detector 'ghost'" in captured.err


def test_bench_errors_shows_the_tracebacks_of_error_rows(tmp_path, capsys):
    sweep = tiny_sweep(name="failing", seeds=1, detectors=[DetectorSpec(FAKE, {"fail_at": 1.4}, label="fails"),
                                                           DetectorSpec(FAKE, label="fine")])
    out = tmp_path / "out"
    run_sweep(sweep, out, executor="inline", progress=False)
    assert main(["bench", "errors", str(out)]) == 0
    text = capsys.readouterr().out
    assert text.count("failing: detector 'fails'") == 2 and "'fine'" not in text
    assert "seen_value=1.4" in text and "RuntimeError: fake failure at mass 1.4" in text
    assert "Traceback (most recent call last)" in text and 'bench_fakes.py", line' in text
    assert text.rstrip().endswith("2 error rows (a rerun of the same `galilai bench run` retries them)")
    assert main(["bench", "errors", str(out), "--no-traceback"]) == 0
    assert "Traceback" not in capsys.readouterr().out
    assert main(["bench", "errors", str(out), "--detector", "fine"]) == 0
    assert capsys.readouterr().out.strip() == "no error rows"
    assert main(["bench", "errors", str(tmp_path / "nothing")]) == 2
    assert "no results.db" in capsys.readouterr().err and not (tmp_path / "nothing").exists()


def test_fit_envs_turns_a_distribution_into_training_and_probe_envs():
    dist = TaskDistribution("GalilAI/Hopper-v0", {"mass": (0.6, 1.4)})
    envs = fit_envs(dist, seed=3, grid=5)
    masses = [e.unwrapped.causal_factors["mass"] for e in envs.train]
    assert masses == pytest.approx([0.6, 0.8, 1.0, 1.2, 1.4]) and envs.source == "distribution"
    probes = [e.unwrapped.causal_factors["mass"] for e in envs.probes]
    assert len(probes) == 19 and all(0.6 < m < 1.4 and min(abs(m - t) for t in masses) > 1e-4 for m in probes)
    again = fit_envs(dist, seed=3, grid=5, n_probes=19)
    assert [e.unwrapped.causal_factors["mass"] for e in again.probes] == probes  # seeded
    assert fit_envs(dist, seed=3, grid=5, n_probes=0).probes is None
    assert len(fit_envs(dist, seed=3, alpha=0.1).probes) == 9 and len(fit_envs(dist, seed=3).train) == 9
    mine = [gym.make("GalilAI/Hopper-v0")]
    given = fit_envs(envs.train, probe_envs=mine, seed=1)
    assert given.train == envs.train and given.probes == mine and given.source == "user"
    assert fit_envs(envs.train).probes is None and isinstance(fit_envs(envs.train).seed, int)
    for bad in ({"n_probes": -1}, {"grid": 1}, {"alpha": 1.5}):
        with pytest.raises(ValueError):
            fit_envs(dist, **bad)
    with pytest.raises(ValueError, match="at least one training env"):
        fit_envs([])


class _Unsavable:
    def fit(self, train_envs, seed=None):
        return self

    def detect(self, test_env, seed=None):
        return Detection(False, 0.0, {})


def test_saving_a_detector_without_get_state_says_what_to_implement(tmp_path):
    with pytest.raises(TypeError, match=r"_Unsavable: it has no get_state\(\) and no from_state\(state\).*"
                                        r"implement get_state\(\) -> galilai_detect.persistence.DetectorState"):
        save_detector(_Unsavable(), tmp_path / "d")
    assert not (tmp_path / "d").exists()


def _transitions(n, seed, shift=0.0):
    rng = np.random.default_rng(seed)
    obs, actions = rng.normal(size=(n, 4)), rng.normal(size=(n, 2))
    return Transitions(obs, actions, obs + 0.1 * actions[:, :1] + shift + 0.05 * rng.normal(size=(n, 4)))


PASSIVE = [("pedm", {"ensemble_size": 2, "hidden_sizes": (16,), "epochs": 2}), ("gaussian", {}),
           ("knn", {"k": 3}), ("linear", {})]


@pytest.mark.parametrize("name,params", PASSIVE, ids=[n for n, _ in PASSIVE])
def test_passive_detectors_save_and_load_like_the_active_ones(tmp_path, name, params):
    from galilai_detect.registry import make_passive_detector

    det = make_passive_detector(name, params).fit(_transitions(200, 0))
    test = _transitions(50, 1, shift=0.3)
    path = det.save(tmp_path / name)
    loaded = load_detector(path)
    assert type(loaded) is type(det) and loaded.get_params() == det.get_params()
    np.testing.assert_array_equal(loaded.score(test), det.score(test))
    row = (test.obs[0], test.actions[0], test.next_obs[0])
    assert loaded.score_step(*row) == det.score_step(*row)
    assert type(det).load(path).is_fitted
    with pytest.raises(ValueError, match="not a GalilAIDetector"):
        __import__("galilai_detect").GalilAIDetector.load(path)


def test_a_passive_save_is_checked_like_the_active_ones(tmp_path):
    import json

    from galilai_detect.persistence import META_FILE, meta_digest

    path = GaussianDetector().fit(_transitions(100, 0)).save(tmp_path / "g")
    meta = json.loads((path / META_FILE).read_text())
    assert meta["kind"] == "passive" and meta["detector"] == "gaussian"
    meta["meta"]["obs_dim"] = 5  # widths the arrays do not have, hashes recomputed
    meta["manifest"]["detector.json"] = meta_digest(meta)
    (path / META_FILE).write_text(json.dumps(meta))
    with pytest.raises(CorruptDetectorError, match="mean has shape"):
        load_detector(path)
    with pytest.raises(ValueError, match="not fitted yet"):
        LinearGaussianDetector().save(tmp_path / "unfitted")
    assert not (tmp_path / "unfitted").exists()
    with pytest.raises(ValueError, match="train holds 100 rows"):
        state = KNNDetector(k=3).fit(_transitions(100, 0)).get_state()
        KNNDetector.from_state(type(state)(state.detector, {**state.params, "max_train": 50}, state.meta,
                                           state.arrays, kind="passive"))


def test_a_registered_passive_detector_saves_by_its_short_name(installed, tmp_path):
    cls = resolve_passive_detector_class("my-passive")
    det = cls().fit(_transitions(100, 0))
    assert det.get_state().detector == "my-passive"
    loaded = load_detector(det.save(tmp_path / "mine"))
    assert type(loaded) is cls
