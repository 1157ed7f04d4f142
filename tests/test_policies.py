"""The shipped reference policies: load in one line with no download, act, and are the trained ones."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import galilai_envs  # noqa: F401
from galilai_detect import policies
from galilai_detect.harm import episode_returns

pytest.importorskip("stable_baselines3")

ROBOTS = ["GalilAI/Hopper-v0", "GalilAI/Walker2d-v0", "GalilAI/HalfCheetah-v0"]


def test_every_locomotion_robot_ships_a_policy():
    assert policies.available() == ROBOTS


@pytest.mark.parametrize("env_id", ROBOTS)
def test_a_policy_loads_and_acts_on_raw_observations(env_id):
    policy = policies.load(env_id)
    assert policy.env_id == env_id and dict(policy.distribution.seen) == {"mass": (0.2, 2.0)}
    env = gym.make(env_id)
    obs, _ = env.reset(seed=0)
    action, _ = policy.predict(obs)
    assert env.action_space.contains(action)
    np.testing.assert_array_equal(policy(obs[None])[0], action)  # batch or one, the same action
    # The normaliser applied here is SB3's VecNormalize with the stored statistics.
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = policy.vec_normalize(DummyVecEnv([lambda: gym.make(env_id)]))
    np.testing.assert_allclose(venv.normalize_obs(obs[None].astype(np.float64))[0], policy.normalize(obs),
                               rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("env_id", ROBOTS)
def test_the_shipped_policy_earns_its_recorded_nominal_return(env_id):
    policy = policies.load(env_id)
    last = policy.training["learning_curve"][-1]
    returns = episode_returns(policy, [gym.make(env_id)], 5, seed=10_000)[0]
    assert returns.mean() == pytest.approx(last["eval_mean"], rel=1e-9)


def test_loads_are_independent_copies():
    a, b = policies.load("GalilAI/Hopper-v0"), policies.load("GalilAI/Hopper-v0")
    next(a.model.policy.parameters()).data.zero_()
    assert next(b.model.policy.parameters()).abs().sum() > 0


def test_unknown_robot_names_the_available_ones():
    with pytest.raises(ValueError, match="GalilAI/Hopper-v0"):
        policies.load("GalilAI/TriFinger-v0")
