"""The CEM planner."""

from __future__ import annotations

import numpy as np
import pytest

from galilai_detect.galilai.planner import CEMConfig, cem_search, expand_plan

LOW, HIGH = -np.ones(2), np.ones(2)
TARGET = np.array([[0.5, -0.3]] * 3)


def reward(plans: np.ndarray) -> np.ndarray:
    return -np.abs(plans - TARGET).sum(axis=(1, 2))


def test_cem_improves_over_its_first_iteration_and_respects_bounds():
    cfg = CEMConfig(n_plans=20, n_iterations=15, n_actions=3, elite_fraction=0.1)
    res = cem_search(reward, LOW, HIGH, cfg, np.random.default_rng(0))
    assert res.best_rewards[-1] > res.best_rewards[0]
    assert res.best_reward > -0.6  # random search over 400 plans gets about -2
    assert np.all(res.plans >= -1) and np.all(res.plans <= 1)
    assert res.plans.shape == (15, 20, 3, 2) and res.best_plan.shape == (3, 2)


def test_cem_is_reproducible_by_seed():
    cfg = CEMConfig(n_plans=8, n_iterations=4, n_actions=3)
    a = cem_search(reward, LOW, HIGH, cfg, np.random.default_rng(7))
    b = cem_search(reward, LOW, HIGH, cfg, np.random.default_rng(7))
    c = cem_search(reward, LOW, HIGH, cfg, np.random.default_rng(8))
    np.testing.assert_array_equal(a.plans, b.plans)
    assert not np.array_equal(a.plans, c.plans)


def test_nan_rewards_rank_worst():
    cfg = CEMConfig(n_plans=4, n_iterations=1, n_actions=3)

    def nan_first(plans: np.ndarray) -> np.ndarray:
        r = reward(plans)
        r[0] = np.nan
        return r
    res = cem_search(nan_first, LOW, HIGH, cfg, np.random.default_rng(0))
    assert res.rewards[0, 0] == -np.inf and not np.array_equal(res.best_plan, res.plans[0, 0])


def test_paper_defaults_and_validation():
    cfg = CEMConfig()
    assert (cfg.n_plans, cfg.n_iterations, cfg.n_elites, cfg.n_actions) == (20, 20, 2, 6)
    for bad in ({"n_plans": 0}, {"elite_fraction": 0.0}, {"hold": 0}, {"widen": -1.0}):
        with pytest.raises(ValueError):
            CEMConfig(**bad)


def test_expand_plan_holds_each_action():
    plan = np.arange(6.0).reshape(3, 2)
    out = expand_plan(plan, 4)
    assert out.shape == (12, 2)
    np.testing.assert_array_equal(out[4:8], np.tile(plan[1], (4, 1)))
