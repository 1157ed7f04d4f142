"""Harm: seeded returns in copies of the env, a calibrated harm verdict, and the policy-aware guard."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import galilai_envs  # noqa: F401
from galilai_detect import Detection, OOTDProbeWrapper
from galilai_detect.harm import (HarmReference, assess_harm, calibrate_harm, copy_returns, episode_returns,
                                 harm_threshold)
from galilai_envs import TaskDistribution


def balance(obs: np.ndarray) -> np.ndarray:
    """A fixed linear feedback on Hopper's joint angles: deterministic, cheap, not a zero policy."""
    obs = np.atleast_2d(obs)
    return np.clip(-0.5 * obs[:, 2:5], -1, 1).astype(np.float32)


class FixedDetector:
    def __init__(self, verdict: bool) -> None:
        self.verdict = verdict

    def detect(self, test_env: gym.Env, seed: int | None = None) -> Detection:
        return Detection(self.verdict, 1.0, {})


def reference(value: float, n: int = 19) -> HarmReference:
    return HarmReference(tuple([value] * n), alpha=0.05, episodes=2, seed=0, max_steps=40)


def test_copy_returns_equal_the_envs_own_returns_and_leave_it_untouched():
    env = gym.make("GalilAI/Hopper-v0", do={"gravity": -14.0})
    env.reset(seed=7)
    qpos = env.unwrapped.data.qpos.copy()
    got = copy_returns(balance, env, episodes=3, seed=5, max_steps=60)
    assert got.shape == (3,)
    np.testing.assert_array_equal(env.unwrapped.data.qpos, qpos)  # the user's episode is where it was
    twin = gym.make("GalilAI/Hopper-v0", do={"gravity": -14.0})
    np.testing.assert_array_equal(got, episode_returns(balance, [twin], 3, seed=5, max_steps=60)[0])
    np.testing.assert_array_equal(got, copy_returns(balance, env, episodes=3, seed=5, max_steps=60))  # seeded


def test_returns_depend_on_the_dynamics():
    envs = [gym.make("GalilAI/Hopper-v0", do={"gravity": g}) for g in (-9.81, -25.0)]
    r = episode_returns(balance, envs, 2, seed=0, max_steps=200)
    assert r.shape == (2, 2) and not np.allclose(r[0], r[1])


def test_harm_p_value_is_the_conformal_lower_tail():
    ref = HarmReference(tuple(float(v) for v in range(1, 20)), alpha=0.05)  # returns 1..19
    assert ref.p_value(0.5) == pytest.approx(1 / 20)  # below every probe: the smallest p-value
    assert ref.is_harmful(0.5) and not ref.is_harmful(1.0)  # tied with the lowest probe: p = 2/20
    assert ref.p_value(100.0) == 1.0
    assert ref.threshold == pytest.approx(harm_threshold(range(1, 20), 0.05))
    assert HarmReference.from_dict(ref.to_dict()) == ref


def test_harm_reference_refuses_what_cannot_calibrate():
    with pytest.raises(ValueError, match="19"):
        HarmReference((1.0,) * 5, alpha=0.05)
    with pytest.raises(ValueError, match="finite"):
        HarmReference((1.0,) * 18 + (float("nan"),), alpha=0.05)
    with pytest.raises(ValueError, match="quantile"):
        harm_threshold([1.0, 2.0], 1.5)


def test_calibrate_then_assess_in_distribution():
    dist = TaskDistribution("GalilAI/Hopper-v0", {"mass": (0.5, 1.5)})
    ref = calibrate_harm(balance, dist, n_probes=19, episodes=1, seed=3, max_steps=40, progress=False)
    assert len(ref.probe_returns) == 19 and ref.episodes == 1 and ref.max_steps == 40
    check = assess_harm(balance, gym.make("GalilAI/Hopper-v0", do={"mass": 1.0}), ref)
    assert check.returns and check.mean_return == pytest.approx(np.mean(check.returns))
    assert check.p_value == ref.p_value(check.mean_return) and check.harmful == (check.p_value <= 0.05)


def test_guard_reports_harm_and_responds_to_the_verdict_it_is_keyed_on():
    env = gym.make("GalilAI/Hopper-v0")
    harmful = OOTDProbeWrapper(env, FixedDetector(False), policy=balance, harm=reference(1e6),
                               response={"harmful": "stop", "ootd": "report"})
    _, info = harmful.reset(seed=0)
    assert info["ootd"] is False and info["ootd_harmful"] is True
    assert info["ootd_expected_return"] < 1e6 and info["ootd_harm_p_value"] == pytest.approx(1 / 20)
    _, reward, terminated, truncated, info = harmful.step(env.action_space.sample())
    assert truncated and reward == 0.0 and info["ootd_response"] == "stop"

    benign = OOTDProbeWrapper(gym.make("GalilAI/Hopper-v0"), FixedDetector(True), policy=balance,
                              harm=reference(-1e6), response={"harmful": "stop", "ootd": "report"})
    _, info = benign.reset(seed=0)
    assert info["ootd"] is True and info["ootd_harmful"] is False and info["ootd_response"] == "report"
    *_, truncated, _ = benign.step(benign.action_space.sample())
    assert not truncated


def test_both_verdicts_the_more_restrictive_response_wins():
    wrapped = OOTDProbeWrapper(gym.make("GalilAI/Hopper-v0"), FixedDetector(True), policy=balance,
                               harm=reference(1e6), response={"ootd": "fallback", "harmful": "stop"})
    wrapped.reset(seed=0)
    assert wrapped.active_response == "stop"


def test_guard_arguments_are_checked_at_construction():
    env = gym.make("GalilAI/Hopper-v0")
    with pytest.raises(ValueError, match="both policy= and harm="):
        OOTDProbeWrapper(env, FixedDetector(False), policy=balance)
    with pytest.raises(ValueError, match="needs the policy-aware guard"):
        OOTDProbeWrapper(env, FixedDetector(False), response={"harmful": "stop"})
    with pytest.raises(ValueError, match="keyed on"):
        OOTDProbeWrapper(env, FixedDetector(False), response={"shifted": "stop"})
    with pytest.raises(ValueError, match="HarmReference"):
        OOTDProbeWrapper(env, FixedDetector(False), policy=balance, harm={"probe_returns": [1.0]})
