"""The causal-curiosity objective and the trajectory distances."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from galilai_detect.galilai.curiosity import (
    EXACT_MAX_ENVS,
    all_bipartitions,
    best_bipartitions,
    bipartition_rewards,
    candidate_bipartitions,
)
from galilai_detect.galilai.distances import euclidean, resolve_distance, standardized_euclidean
from galilai_detect.galilai.curiosity import isolation_masks
from galilai_detect.galilai.verdict import is_alone


def paper_reward(d: np.ndarray, c1: list[int], c2: list[int]) -> float:
    """The paper's equation, written out literally."""
    inter = min(d[i, j] for i in c1 for j in c2)
    diam1 = max(d[i, j] for i in c1 for j in c1)
    diam2 = max(d[i, j] for i in c2 for j in c2)
    return inter - diam1 - diam2


def random_distances(rng: np.random.Generator, plans: int, n: int) -> np.ndarray:
    pts = rng.normal(size=(plans, n, 3))
    return np.linalg.norm(pts[:, :, None] - pts[:, None], axis=-1)


@pytest.mark.parametrize("n", [2, 3, 5, 9])
def test_all_bipartitions_enumerates_each_split_once(n):
    masks = all_bipartitions(n)
    assert masks.shape == (2 ** (n - 1) - 1, n)
    assert not masks[:, 0].any() and masks.any(axis=1).all()  # canonical, both sides non-empty
    assert len({m.tobytes() for m in masks}) == len(masks)


def test_rewards_match_the_papers_equation_and_best_is_the_exhaustive_maximum():
    rng = np.random.default_rng(0)
    d = random_distances(rng, plans=4, n=6)
    masks = all_bipartitions(6)
    r = bipartition_rewards(d, masks)
    for p in range(4):
        brute = {}
        for k, m in enumerate(masks):
            c1, c2 = list(np.flatnonzero(~m)), list(np.flatnonzero(m))
            brute[k] = paper_reward(d[p], c1, c2)
            assert r[p, k] == pytest.approx(brute[k])
        best = best_bipartitions(d)
        assert best.reward[p] == pytest.approx(max(brute.values()))


def test_well_separated_clusters_are_recovered_with_the_expected_reward():
    x = np.array([0.0, 0.1, 0.2, 10.0, 10.3])
    d = np.abs(x[:, None] - x[None])[None]
    best = best_bipartitions(d)
    assert best.labels[0].tolist() == [0, 0, 0, 1, 1]
    assert best.reward[0] == pytest.approx((10.0 - 0.2) - 0.2 - 0.3)


def test_unstable_plans_score_worst():
    d = random_distances(np.random.default_rng(1), plans=3, n=4)
    valid = np.ones((3, 4), dtype=bool)
    valid[1, 2] = False
    best = best_bipartitions(d, valid)
    assert best.reward[1] == -np.inf and np.isfinite(best.reward[[0, 2]]).all()
    d[2, 0, 1] = d[2, 1, 0] = np.nan
    assert best_bipartitions(d).reward[2] == -np.inf


def test_heuristic_beyond_the_exact_limit_finds_separated_clusters():
    rng = np.random.default_rng(2)
    n = EXACT_MAX_ENVS + 4
    x = np.concatenate([rng.normal(0, 0.1, (12, 2)), rng.normal(5, 0.1, (n - 12, 2))])
    rng.shuffle(x)
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)[None]
    best = best_bipartitions(d)
    truth = (np.linalg.norm(x - 5, axis=1) < 1).astype(np.int8)
    assert best.labels[0].tolist() in (truth.tolist(), (1 - truth).tolist())


def test_heuristic_candidates_agree_with_exact_search_on_separated_data():
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.normal(0, 0.2, (5, 2)), rng.normal(3, 0.2, (5, 2))])
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    exact = best_bipartitions(d[None])
    cands = candidate_bipartitions(d)
    assert bipartition_rewards(d[None], cands).max() == pytest.approx(exact.reward[0])


def test_verdict_is_alone():
    assert is_alone(np.array([0, 0, 0, 1]), 3)
    assert not is_alone(np.array([0, 1, 0, 1]), 3)
    assert not is_alone(np.array([0, 0, 1, 0]), 3)
    assert isolation_masks(4)[3].tolist() == [False, False, False, True]
    assert isolation_masks(3)[0].tolist() == [False, True, True]


def test_euclidean_distance_matches_a_direct_computation():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(2, 4, 7, 3))
    d = euclidean(x)
    for p, i, j in itertools.product(range(2), range(4), range(4)):
        assert d[p, i, j] == pytest.approx(np.sqrt(((x[p, i] - x[p, j]) ** 2).sum() / 7))


def test_standardized_distance_ignores_units_and_constant_dimensions():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(1, 5, 6, 3))
    scaled = x.copy()
    scaled[..., 1] *= 1000.0  # a dimension in other units
    np.testing.assert_allclose(standardized_euclidean(x), standardized_euclidean(scaled), rtol=1e-9)
    padded = np.concatenate([x, np.full((1, 5, 6, 1), 3.0)], axis=-1)  # a dimension nobody moves
    np.testing.assert_allclose(standardized_euclidean(padded), standardized_euclidean(x), rtol=1e-9)


def test_resolve_distance_rejects_unknown_names():
    assert resolve_distance("euclidean") is euclidean
    with pytest.raises(ValueError, match="unknown distance"):
        resolve_distance("manhattan")
