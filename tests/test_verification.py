"""The active verification's objective and search on hand-made trajectories."""

from __future__ import annotations

import numpy as np
import pytest

from galilai_detect.galilai.planner import CEMConfig, cem_search
from galilai_detect.galilai.verification import departure, departures, nearest_by_views

FRAMES = 6


def line(values: np.ndarray, curve: float = 0.0) -> np.ndarray:
    """Training trajectories along a seen factor: a line in observation space, bent by ``curve``."""
    t = np.linspace(0, 1, FRAMES)[:, None]
    return np.stack([np.concatenate([v * t, curve * v**2 * t], axis=1) for v in values])  # (n, frames, 2)


def test_an_env_between_two_training_envs_departs_less_than_one_moved_off_their_line():
    train = line(np.arange(6.0))
    between = line(np.array([2.5]))[0]
    off = between.copy()
    off[:, 1] += 0.8
    assert departure(train, off) > departure(train, between) + 2.0


def test_the_departure_is_relative_to_how_well_training_envs_interpolate_each_other_there():
    """The same offset counts less where the seen factor bends the outcome (in-distribution envs
    interpolate badly there too) than where it is straight."""
    values = np.arange(6.0)
    offset = np.zeros((FRAMES, 2))
    offset[:, 1] = 0.3
    straight = departure(line(values), line(np.array([2.5]))[0] + offset)
    bent = departure(line(values, curve=2.0), line(np.array([2.5]), curve=2.0)[0] + offset)
    assert straight > bent + 1.0


def test_a_diverged_test_env_is_infinite_and_a_diverged_training_env_no_evidence():
    train = np.stack([line(np.arange(6.0))] * 3)
    test = np.stack([line(np.array([2.5]))[0]] * 3)
    test[1] = np.nan
    valid = np.ones((3, 6), dtype=bool)
    valid[2, 4] = False
    d = departures(train, test, valid)
    assert np.isfinite(d[0]) and d[1] == np.inf and d[2] == -np.inf


def test_the_nearest_training_envs_over_the_views_skip_views_where_the_test_env_diverged():
    train = np.stack([line(np.arange(6.0))] * 2)
    test = np.stack([line(np.array([4.2]))[0], np.full((FRAMES, 2), np.nan)])
    assert nearest_by_views(train, test, 3).tolist() == [4, 5, 3]


def test_a_search_started_from_given_plans_samples_around_them_first():
    config = CEMConfig(n_plans=10, n_iterations=1, n_actions=2, widen=0.05)
    start = np.array([[[0.5], [-0.5]], [[0.6], [-0.4]]])
    seen = []
    cem_search(lambda p: seen.append(p) or -np.abs(p).sum(axis=(1, 2)), np.array([-1.0]), np.array([1.0]), config,
               np.random.default_rng(0), start=start)
    first = seen[0]
    assert first[:, 0, 0].min() >= 0.4 - 1e-9 and first[:, 0, 0].max() <= 0.7 + 1e-9  # 0.5-0.6, widened by 0.1
    with pytest.raises(ValueError, match="start"):
        cem_search(lambda p: p.sum(axis=(1, 2)), np.array([-1.0]), np.array([1.0]), config,
                   np.random.default_rng(0), start=np.zeros((2, 3, 1)))
