"""GALILAI_FIT_CACHE: a repeated fit of a distribution is loaded, equal to the fresh one; nothing else is cached."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import galilai_envs  # noqa: F401
from galilai_detect import CEMConfig, GalilAIDetector
from galilai_detect.fit_cache import CACHE_VARIABLE
from galilai_envs import TaskDistribution

DIST = TaskDistribution("GalilAI/Hopper-v0", {"mass": (0.2, 2.0)})


def small(**kw) -> GalilAIDetector:
    return GalilAIDetector(**{"search": CEMConfig(n_plans=4, n_iterations=2), "progress": False, "grid_size": 3,
                              "placement": "even", "n_probes": 19, "guarantee": "marginal", "n_check": 2, **kw})


def entries(folder) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_a_repeated_fit_is_loaded_and_equals_the_fresh_one(tmp_path, monkeypatch):
    monkeypatch.setenv(CACHE_VARIABLE, str(tmp_path))
    fresh = small().fit(DIST, seed=0)
    assert len(entries(tmp_path)) == 1

    def no_rollouts(*args, **kwargs):
        raise AssertionError("a cached fit rolled out")

    monkeypatch.setattr(GalilAIDetector, "_fit", no_rollouts)
    again = small(progress=True).fit(DIST, seed=0)  # progress is not part of the key, and stays the caller's
    assert again.progress is True
    assert again.grid_axes == fresh.grid_axes
    assert again.calibration.probe_statistics == fresh.calibration.probe_statistics
    assert str(again.calibration.held_out) == str(fresh.calibration.held_out)
    a, b = (fresh.get_state(), again.get_state())
    assert a.arrays.keys() == b.arrays.keys() and all(np.array_equal(a.arrays[k], b.arrays[k]) for k in a.arrays)
    env = lambda: gym.make("GalilAI/Hopper-v0", do={"gravity_x": 5.0})  # noqa: E731
    assert fresh.detect(env()).score == again.detect(env()).score


def test_only_the_same_fit_of_a_distribution_with_a_seed_is_cached(tmp_path, monkeypatch):
    monkeypatch.setenv(CACHE_VARIABLE, str(tmp_path))
    small().fit(DIST, seed=0)
    small().fit(DIST, seed=1)  # another seed
    small(alpha=0.1).fit(DIST, seed=0)  # another argument
    small().fit(TaskDistribution("GalilAI/Hopper-v0", {"mass": (0.3, 2.0)}), seed=0)  # another distribution
    assert len(entries(tmp_path)) == 4
    small().fit(DIST)  # no seed: fresh entropy, nothing to key on
    small().fit(DIST.grid_envs(3), seed=0, probe_envs=DIST.probe_envs(19, seed=2, grid=3))  # envs, the user's probes
    small().fit(DIST, seed=0, on_rollout=lambda trajectories: None)  # a fit watched by a callback rolls out
    assert len(entries(tmp_path)) == 4
    monkeypatch.delenv(CACHE_VARIABLE)
    small().fit(DIST, seed=5)
    assert len(entries(tmp_path)) == 4


def test_an_entry_that_does_not_load_is_fitted_afresh_and_replaced(tmp_path, monkeypatch):
    monkeypatch.setenv(CACHE_VARIABLE, str(tmp_path))
    fresh = small().fit(DIST, seed=0)
    (entry,) = entries(tmp_path)
    damaged = next(p for p in (tmp_path / entry).iterdir() if p.suffix == ".npz")
    damaged.write_bytes(damaged.read_bytes()[:-10])  # a file changed behind the save's digests
    again = small().fit(DIST, seed=0)
    assert again.calibration.probe_statistics == fresh.calibration.probe_statistics
    third = small().fit(DIST, seed=0)  # the replaced entry loads
    assert third.grid_axes == fresh.grid_axes


def test_a_cache_that_cannot_be_written_warns_and_the_fit_stands(tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    monkeypatch.setenv(CACHE_VARIABLE, str(blocker))
    with pytest.warns(UserWarning, match=CACHE_VARIABLE):
        det = small().fit(DIST, seed=0)
    assert det.is_fitted
