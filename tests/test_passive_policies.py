"""Scripted policies for passive monitoring, one-row scoring (score_step) and the monitor's use of it."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch

import galilai_envs  # noqa: F401
from galilai_detect.passive import OODMonitorWrapper, Transitions, auroc, collect_transitions
from galilai_detect.passive.policies import POLICIES, PDPosePolicy, make_policy, standing_policy
from galilai_detect.registry import make_passive_detector
from galilai_envs import ScheduledIntervention

STEPS = 60


def hopper(**kwargs):
    return gym.make("GalilAI/Hopper-v0", terminate_when_unhealthy=False, max_episode_steps=STEPS, **kwargs)


@pytest.fixture(scope="module")
def standing_data():
    env = hopper()
    return collect_transitions(env, standing_policy(env, seed=0), n_episodes=4, seed=0)


@pytest.fixture(scope="module")
def fitted(standing_data):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        tiny = {"ensemble_size": 3, "hidden_sizes": (32, 32), "epochs": 2}
        params = {"pedm": tiny, "pedm error": {**tiny, "score": "error"}, "gaussian": {}, "knn": {}, "linear": {}}
        return {name: make_passive_detector(name.split()[0], p).fit(standing_data) for name, p in params.items()}
    finally:
        torch.set_num_threads(threads)


# ------------------------------------------------------------------------------- policies


def test_standing_keeps_hopper_upright_where_random_actions_make_it_fall(standing_data):
    z, pitch = standing_data.obs[:, 0], standing_data.obs[:, 1]
    assert z.min() > 1.1 and np.abs(pitch).max() < 0.2  # healthy all along: Hopper's own bounds are 0.7 and 0.2
    env = hopper()
    fallen = collect_transitions(env, make_policy("random", env, seed=0), n_episodes=4, seed=0)
    assert fallen.obs[:, 0].min() < 1.0 or np.abs(fallen.obs[:, 1]).max() > 0.2


def test_under_the_standing_policy_pedm_sees_a_gravity_shift_that_random_actions_hide():
    # The measured claim of the docs at a small scale: 30 training episodes of 100 steps, gravity x1.5
    # from step 50 (after the landing transient of the first ~20 steps); defaults otherwise.
    def env(**kwargs):
        return gym.make("GalilAI/Hopper-v0", terminate_when_unhealthy=False, max_episode_steps=100, **kwargs)

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        quality = {}
        for name in ("standing", "random"):
            train = collect_transitions(env(), make_policy(name, env(), seed=0), n_episodes=30, seed=0)
            shifted = ScheduledIntervention(env(), {"gravity": 1.5 * -9.81}, at_step=50)
            test = collect_transitions(shifted, make_policy(name, env(), seed=1), n_episodes=4, seed=1)
            detector = make_passive_detector("pedm", score="error").fit(train)
            quality[name] = auroc(detector.score(test), test.shifted)
    finally:
        torch.set_num_threads(threads)
    assert quality["standing"] > 0.9 and quality["random"] < 0.7, quality


def test_a_linear_dynamics_model_sees_a_mass_shift_that_the_joint_gaussian_misses():
    # The docs' claim at a small scale: standing, 30 training episodes of 100 steps, mass x1.5 from
    # step 50. The joint Gaussian scores the landing transient highest; the linear model's residual
    # does not care where the robot is.
    def env(**kwargs):
        return gym.make("GalilAI/Hopper-v0", terminate_when_unhealthy=False, max_episode_steps=100, **kwargs)

    train = collect_transitions(env(), make_policy("standing", env(), seed=0), n_episodes=30, seed=0)
    shifted = ScheduledIntervention(env(), {"mass": 1.5}, at_step=50)
    test = collect_transitions(shifted, make_policy("standing", env(), seed=10), n_episodes=4, seed=10)
    quality = {name: auroc(make_passive_detector(name).fit(train).score(test), test.shifted)
               for name in ("linear", "gaussian")}
    assert quality["linear"] > 0.85 and quality["gaussian"] < 0.6, quality


def test_policies_are_seeded():
    env = hopper()
    a = collect_transitions(env, make_policy("standing", env, seed=3), n_episodes=1, seed=0)
    b = collect_transitions(env, make_policy("standing", env, seed=3), n_episodes=1, seed=0)
    c = collect_transitions(env, make_policy("standing", env, seed=4), n_episodes=1, seed=0)
    np.testing.assert_array_equal(a.actions, b.actions)
    assert not np.allclose(a.actions, c.actions)


@pytest.mark.parametrize("env_id, kwargs, pos, vel", [
    ("GalilAI/Hopper-v0", {}, 2, 8),
    ("GalilAI/HalfCheetah-v0", {}, 2, 11),
    ("GalilAI/Hopper-v0", {"exclude_current_positions_from_observation": False}, 3, 9),
])
def test_pd_law_reads_the_actuated_joints_from_the_observation(env_id, kwargs, pos, vel):
    env = gym.make(env_id, **kwargs)
    policy = PDPosePolicy(env, kp=2.0, kd=0.5, noise=0.0)
    obs = np.zeros(env.observation_space.shape)
    obs[pos], obs[vel] = 0.1, -0.4  # the first actuated joint's angle and angular velocity
    action = policy(obs)
    assert action.dtype == env.action_space.dtype
    np.testing.assert_allclose(action, [2.0 * -0.1 + 0.5 * 0.4] + [0.0] * (len(action) - 1), atol=1e-6)
    obs[pos] = 10.0
    assert policy(obs)[0] == env.action_space.low[0]  # clipped to the action space
    posed = PDPosePolicy(env, pose=np.full(len(action), 0.3), kp=1.0, kd=0.0, noise=0.0)
    np.testing.assert_allclose(posed(np.zeros(env.observation_space.shape)), 0.3, atol=1e-6)


def test_make_policy_by_name_and_by_factory_spec():
    env = hopper()
    by_name = make_policy("standing", env, seed=1)
    by_spec = make_policy("galilai_detect.passive.policies:standing_policy", env, seed=1)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(by_name(obs), by_spec(obs))
    assert set(POLICIES) >= {"standing", "random"}
    assert make_policy("random", env)(obs).shape == (3,)
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("hop", env)
    with pytest.raises(ValueError, match="cannot import"):
        make_policy("galilai_detect.passive.policies:nothing", env)
    with pytest.raises(ValueError, match="not a callable"):
        make_policy("builtins:id", env)  # id(env) is a number
    with pytest.raises(ValueError, match="non-empty"):
        make_policy("", env)


def test_pd_policy_rejects_what_it_cannot_control():
    with pytest.raises(ValueError, match="MuJoCo"):
        PDPosePolicy(gym.make("Pendulum-v1"))
    env = hopper()
    for kwargs, message in (({"kp": -1.0}, "kp"), ({"noise": float("nan")}, "noise"), ({"pose": [0.0]}, "pose")):
        with pytest.raises(ValueError, match=message):
            PDPosePolicy(env, **kwargs)


# ------------------------------------------------------------------------------ score_step


@pytest.mark.parametrize("name", ["pedm", "pedm error", "gaussian", "knn", "linear"])
def test_score_step_is_the_one_row_score(name, fitted, standing_data):
    det = fitted[name]
    rows = standing_data.select(slice(0, 30))
    batch = det.score(rows)
    one = np.array([det.score_step(rows.obs[i], rows.actions[i], rows.next_obs[i]) for i in range(len(rows))])
    np.testing.assert_allclose(one, batch, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="widths"):
        det.score_step(rows.obs[0][:-1], rows.actions[0], rows.next_obs[0])
    with pytest.raises(ValueError, match="NaN"):
        det.score_step(rows.obs[0], np.full(3, np.nan), rows.next_obs[0])
    with pytest.raises(ValueError, match="not fitted"):
        type(det)().score_step(rows.obs[0], rows.actions[0], rows.next_obs[0])
    # far outside the training data (activations of -1e4): finite, no overflow warning, still the batch's number
    far = Transitions(rows.obs[:1] * 1e4, rows.actions[:1], rows.next_obs[:1])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        one = det.score_step(far.obs[0], far.actions[0], far.next_obs[0])
    assert np.isfinite(one)
    np.testing.assert_allclose(one, det.score(far)[0], rtol=1e-4)


def test_pedm_error_score_is_the_normalised_squared_error(fitted, standing_data):
    det = fitted["pedm error"]
    rows = standing_data.select(slice(0, 50))
    m = det.model
    with torch.no_grad():
        x = (torch.tensor(np.c_[rows.obs, rows.actions], dtype=torch.float32) - m.input_mean) / m.input_std
        y = (torch.tensor(rows.next_obs - rows.obs, dtype=torch.float32) - m.delta_mean) / m.delta_std
        mean, logvar = m(x)
        mu = mean.mean(0)
        var = logvar.exp().mean(0) + mean.var(0, unbiased=False)
    np.testing.assert_allclose(det.score(rows), ((y - mu) ** 2 / var).sum(-1).numpy(), rtol=1e-4)
    assert not np.allclose(fitted["pedm"].score(rows), det.score(rows))  # the NLL is another score
    assert det.get_params()["score"] == "error"
    with pytest.raises(ValueError, match="score must be"):
        make_passive_detector("pedm", score="likelihood")


def test_monitor_scores_through_score_step_or_any_fit_score_detector(fitted):
    class ScoreOnly:  # fit and score only: the monitor falls back to a one-row batch
        is_fitted = True

        def score(self, transitions: Transitions) -> np.ndarray:
            return np.abs(transitions.next_obs - transitions.obs).sum(axis=1)

    for det in (fitted["pedm"], ScoreOnly()):
        env = OODMonitorWrapper(hopper(), det, 1e300)
        policy = standing_policy(env, seed=0)
        obs, _ = env.reset(seed=0)
        rows, online = [], []
        for _ in range(10):
            action = policy(obs)
            next_obs, *_, info = env.step(action)
            rows.append((obs, action, next_obs))
            online.append(info["ootd_score"])
            obs = next_obs
        batch = det.score(Transitions(*(np.array(c) for c in zip(*rows, strict=True))))
        np.testing.assert_allclose(online, batch, rtol=1e-5, atol=1e-5)


def test_the_reference_policy_walks_with_seeded_noise():
    pytest.importorskip("stable_baselines3")
    env = gym.make("GalilAI/Hopper-v0")
    obs, _ = env.reset(seed=0)
    a, b = make_policy("reference", env, seed=3), make_policy("reference", env, seed=3)
    np.testing.assert_array_equal(a(obs), b(obs))  # the same seed, the same noise
    assert env.action_space.contains(a(obs))
    quiet = make_policy("reference", env, noise=0.0)
    from galilai_detect import policies

    np.testing.assert_array_equal(quiet(obs), policies.load("GalilAI/Hopper-v0").predict(obs)[0])
    with pytest.raises(ValueError, match="no reference policy"):
        make_policy("reference", gym.make("GalilAI/TriFingerPush-v0", engine="mujoco"))
