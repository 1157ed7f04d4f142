"""The multi-experiment statistics on hand-made examinations: what the mean and the median over views do."""

from __future__ import annotations

import numpy as np
import pytest

from galilai_detect.galilai.statistics import (
    Examination,
    multi_experiment,
    multi_experiment_median,
    resolve_statistic,
    view_terms,
)

VIEWS, TRAIN, FRAMES = 9, 6, 5


def examination(test_offset: np.ndarray) -> Examination:
    """Training envs on a straight line in every view (the seen factor's effect), the test env
    halfway between two of them, moved off the line by ``test_offset[v]`` in view ``v``."""
    rng = np.random.default_rng(0)
    direction = rng.normal(size=(VIEWS, 1, FRAMES, 2))
    base = rng.normal(size=(VIEWS, 1, FRAMES, 2))
    grid = np.arange(TRAIN, dtype=float)[None, :, None, None]
    train = base + grid * direction  # (views, train, frames, obs)
    normal = np.stack([-direction[..., 1], direction[..., 0]], axis=-1)[:, 0]  # off the line
    test = base[:, 0] + 2.5 * direction[:, 0] + test_offset[:, None, None] * normal
    n = TRAIN + 1
    return Examination(train_trajectories=train[0], test_trajectory=test[0], distances=np.zeros((n, n)),
                       belief=np.arange(3), isolation=np.empty((0, 4)), labels=np.empty((0, 4), dtype=np.int8),
                       rewards=np.empty(0), plans=np.empty((0, 2, 1)), view_train=train, view_test=test)


def test_one_outlying_view_moves_the_mean_and_not_the_median():
    quiet = examination(np.full(VIEWS, 0.05))
    one_off = examination(np.r_[np.full(VIEWS - 1, 0.05), 50.0])
    assert multi_experiment(one_off) > multi_experiment(quiet) + 0.4
    assert multi_experiment_median(one_off) == pytest.approx(multi_experiment_median(quiet), abs=0.05)


def test_a_shift_seen_in_most_views_moves_both():
    quiet = examination(np.full(VIEWS, 0.05))
    shifted = examination(np.r_[np.full(VIEWS - 2, 2.0), 0.05, 0.05])
    for statistic in (multi_experiment, multi_experiment_median):
        assert statistic(shifted) > statistic(quiet) + 1.0


def test_divergence_under_a_view_is_infinite_for_both():
    ex = examination(np.full(VIEWS, 0.05))
    view_test = ex.view_test.copy()
    view_test[3] = np.nan
    diverged = Examination(**{**ex.__dict__, "view_test": view_test})
    assert multi_experiment(diverged) == np.inf == multi_experiment_median(diverged)
    assert view_terms(diverged).shape == (VIEWS, 2)


def test_the_median_statistic_is_known_by_name():
    assert resolve_statistic("multi_experiment_median") is multi_experiment_median


def noisy_examination(test_offset: np.ndarray) -> Examination:
    """:func:`examination` with the training envs off their line by a little noise, so that they
    interpolate each other only so well (a departure needs a local spread to compare with)."""
    ex = examination(test_offset)
    train = ex.view_train + 0.05 * np.random.default_rng(1).normal(size=ex.view_train.shape)
    return Examination(**{**ex.__dict__, "view_train": train})


def test_the_robust_departure_statistics_ignore_a_few_outlying_views_and_see_a_broad_shift():
    from galilai_detect.galilai.statistics import available, local_views, local_views_iqm, local_views_median

    quiet = noisy_examination(np.full(VIEWS, 0.05))
    two_off = noisy_examination(np.r_[np.full(VIEWS - 2, 0.05), 1e4, 1e4])  # two views jump (a contact, say)
    shifted = noisy_examination(np.r_[np.full(VIEWS - 2, 3.0), 0.05, 0.05])
    assert local_views(two_off) > local_views(quiet) + 1.0  # the mean follows the two views
    for statistic in (local_views_iqm, local_views_median):
        assert statistic(two_off) == pytest.approx(statistic(quiet), abs=0.3)
        assert statistic(shifted) > statistic(quiet) + 2.0
    # available() computes the departures once and gives the same values as each function alone
    stats = available(two_off)
    for name, fn in (("local_views", local_views), ("local_views_iqm", local_views_iqm),
                     ("local_views_median", local_views_median)):
        assert stats[name] == fn(two_off)


def test_a_divergence_is_never_trimmed_away():
    from galilai_detect.galilai.statistics import interquartile_mean, local_views_iqm, local_views_median

    ex = noisy_examination(np.full(VIEWS, 0.05))
    view_test = ex.view_test.copy()
    view_test[3] = np.nan
    diverged = Examination(**{**ex.__dict__, "view_test": view_test})
    assert local_views_iqm(diverged) == np.inf == local_views_median(diverged)
    assert interquartile_mean(np.array([5.0, 1.0, 2.0, 3.0, -7.0, 4.0, 100.0, 0.0])) == pytest.approx(2.5)
    assert interquartile_mean(np.array([1.0, 3.0])) == 2.0
