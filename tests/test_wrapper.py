"""OOTDProbeWrapper: probes a copy, never the user's episode; reports in info; fits the ecosystems."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import galilai_envs  # noqa: F401
from galilai_detect import CEMConfig, Detection, GalilAIDetector, OOTDProbeWrapper
from galilai_detect.wrapper import StaleVerdictWarning


class CountingDetector:
    """A stand-in detector: flags envs whose first observation is far from the origin."""

    def __init__(self, verdict: bool = True) -> None:
        self.calls = 0
        self.verdict = verdict

    def fit(self, train_envs, seed=None):
        return self

    def detect(self, test_env: gym.Env, seed: int | None = None) -> Detection:
        self.calls += 1
        return Detection(self.verdict, 1.5 if self.verdict else -1.0, {})


@pytest.fixture(scope="module")
def detector() -> GalilAIDetector:
    train = [gym.make("GalilAI/Hopper-v0", do={"mass": m}) for m in (0.3, 0.8, 1.3, 1.8)]
    return GalilAIDetector(search=CEMConfig(n_plans=6, n_iterations=2), progress=False, verdict="paper").fit(train, seed=0)


def test_probe_does_not_consume_the_users_episode(detector):
    wrapped = OOTDProbeWrapper(gym.make("GalilAI/Hopper-v0", do={"gravity_x": 10.0}), detector, when="manual")
    twin = gym.make("GalilAI/Hopper-v0", do={"gravity_x": 10.0})
    o1, _ = wrapped.reset(seed=3)
    o2, _ = twin.reset(seed=3)
    rng = np.random.default_rng(0)
    for t in range(30):
        if t == 10:
            wrapped.probe()
        a = rng.uniform(-1, 1, 3).astype(np.float32)
        r1, r2 = wrapped.step(a), twin.step(a)
        np.testing.assert_array_equal(r1[0], r2[0])
        assert r1[1] == r2[1]
    assert wrapped.detection is not None


def test_info_reports_the_verdict_on_reset_and_step(detector):
    wrapped = OOTDProbeWrapper(gym.make("GalilAI/Hopper-v0", do={"gravity": -19.6}), detector)
    _, info = wrapped.reset(seed=0)
    assert info["ootd"] is True and info["ootd_score"] == wrapped.detection.score
    _, _, _, _, info = wrapped.step(wrapped.action_space.sample())
    assert info["ootd"] is True and isinstance(info["ootd_score"], float)
    assert info["ootd_p_value"] is None  # the paper's verdict states none


def test_info_reports_a_calibrated_verdicts_p_value():
    class Calibrated(CountingDetector):
        def detect(self, test_env, seed=None):
            return Detection(True, 2.0, {"p_value": 0.05})

    _, info = OOTDProbeWrapper(gym.make("GalilAI/Hopper-v0"), Calibrated(True)).reset(seed=0)
    assert info["ootd"] is True and info["ootd_p_value"] == 0.05


@pytest.mark.parametrize("when,expected_calls", [("first_reset", 1), ("every_reset", 3), ("manual", 0)])
def test_when_to_probe(when, expected_calls):
    det = CountingDetector()
    wrapped = OOTDProbeWrapper(gym.make("GalilAI/Hopper-v0"), det, when=when)
    for _ in range(3):
        _, info = wrapped.reset()
    assert det.calls == expected_calls
    assert info["ootd"] is (None if when == "manual" else True)


def test_on_ootd_callback_fires_only_when_flagged():
    seen = []
    flagged = OOTDProbeWrapper(gym.make("GalilAI/Hopper-v0"), CountingDetector(True), on_ootd=lambda d, w: seen.append(d))
    flagged.reset()
    calm = OOTDProbeWrapper(gym.make("GalilAI/Hopper-v0"), CountingDetector(False), on_ootd=lambda d, w: seen.append(d))
    calm.reset()
    assert len(seen) == 1 and seen[0].is_ootd


def test_wrapped_env_passes_gymnasium_check_env(detector):
    check_env(OOTDProbeWrapper(gym.make("GalilAI/Hopper-v0"), detector), skip_render_check=True)


def test_works_inside_sb3_make_vec_env():
    from stable_baselines3.common.env_util import make_vec_env
    det = CountingDetector()
    venv = make_vec_env("GalilAI/Hopper-v0", n_envs=2, wrapper_class=OOTDProbeWrapper,
                        wrapper_kwargs={"detector": det})
    venv.reset()
    _, _, _, infos = venv.step(np.zeros((2, 3), dtype=np.float32))
    assert det.calls == 2 and all(i["ootd"] is True for i in infos)


def test_bad_arguments():
    with pytest.raises(ValueError, match="when"):
        OOTDProbeWrapper(gym.make("GalilAI/Hopper-v0"), CountingDetector(), when="sometimes")
    with pytest.raises(ValueError, match="not fitted"):
        OOTDProbeWrapper(gym.make("GalilAI/Hopper-v0"), GalilAIDetector())
    with pytest.raises(ValueError, match="detect"):
        OOTDProbeWrapper(gym.make("GalilAI/Hopper-v0"), object())


# -- a reset that changes the env: the verdict is of the env as it was probed -----------------------
class FactorReadingDetector(CountingDetector):
    """Flags a Hopper whose horizontal gravity is not nominal (a stand-in: a real detector never
    reads the factors; this one makes a stale verdict visible)."""

    def detect(self, test_env, seed=None):
        self.calls += 1
        flagged = test_env.unwrapped.causal_factors["gravity_x"] != 0.0
        return Detection(flagged, 1.0 if flagged else -1.0, {})


def test_a_reset_that_changes_the_interventions_reprobes_by_default():
    det = FactorReadingDetector()
    wrapped = OOTDProbeWrapper(gym.make("GalilAI/Hopper-v0"), det)
    assert wrapped.reset(seed=0)[1]["ootd"] is False
    _, info = wrapped.reset(options={"do": {"gravity_x": 10.0}})
    assert info["ootd"] is True and det.calls == 2 and not wrapped.stale
    wrapped.reset()  # the do stays in force: nothing changed, no probe
    wrapped.reset(options={"do": {"gravity_x": 10.0}})  # the same value again: no change either
    assert det.calls == 2
    _, info = wrapped.reset(options={"undo": True})
    assert info["ootd"] is False and det.calls == 3


def test_a_mid_episode_intervention_ends_at_reset_and_a_new_draw_is_no_change():
    det = FactorReadingDetector()
    wrapped = OOTDProbeWrapper(gym.make("GalilAI/Hopper-v0", randomize={"mass": (0.5, 1.5)}), det)
    wrapped.reset(seed=0)
    wrapped.env.unwrapped.intervene({"gravity_x": 5.0})
    wrapped.step(wrapped.action_space.sample())
    for seed in (1, 2):  # the intervention ended; each reset draws another mass from the same range
        wrapped.reset(seed=seed)
    assert det.calls == 1 and not wrapped.stale


def test_on_change_warn_keeps_the_verdict_and_says_it_is_stale():
    det = FactorReadingDetector()
    wrapped = OOTDProbeWrapper(gym.make("GalilAI/Hopper-v0"), det, on_change="warn")
    wrapped.reset(seed=0)
    with pytest.warns(StaleVerdictWarning, match="probe"):
        _, info = wrapped.reset(options={"do": {"gravity_x": 10.0}})
    assert info["ootd"] is False and wrapped.stale and det.calls == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        wrapped.reset()  # still stale, but no new change: no second warning
    assert wrapped.stale and wrapped.probe().is_ootd and not wrapped.stale


def test_on_change_ignore_and_manual_probing():
    det = FactorReadingDetector()
    ignoring = OOTDProbeWrapper(gym.make("GalilAI/Hopper-v0"), det, on_change="ignore")
    ignoring.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert ignoring.reset(options={"do": {"gravity_x": 10.0}})[1]["ootd"] is False
    assert det.calls == 1 and ignoring.stale
    manual = OOTDProbeWrapper(gym.make("GalilAI/Hopper-v0"), det, when="manual")
    assert manual.on_change == "warn"  # the wrapper never probes by itself unless asked to
    manual.reset(options={"do": {"gravity_x": 10.0}})  # nothing probed yet: nothing stale
    manual.probe()
    with pytest.warns(StaleVerdictWarning):
        manual.reset(options={"undo": True})
    asked = OOTDProbeWrapper(gym.make("GalilAI/Hopper-v0"), FactorReadingDetector(), when="manual", on_change="reprobe")
    asked.reset(seed=0)
    asked.probe()
    assert asked.reset(options={"do": {"gravity_x": 10.0}})[1]["ootd"] is True
    with pytest.raises(ValueError, match="on_change"):
        OOTDProbeWrapper(gym.make("GalilAI/Hopper-v0"), det, on_change="sometimes")


def test_an_env_without_causal_factors_counts_a_reset_with_options_as_a_change():
    det = CountingDetector()
    wrapped = OOTDProbeWrapper(gym.make("Pendulum-v1"), det)
    wrapped.reset(seed=0)
    wrapped.reset()
    assert det.calls == 1
    wrapped.reset(options={"x_init": 0.5, "y_init": 0.5})  # the user changed how the env starts
    assert det.calls == 2


def test_the_wrapper_forwards_intervene_to_the_env():
    wrapped = OOTDProbeWrapper(gym.make("GalilAI/Hopper-v0"), CountingDetector())
    wrapped.reset(seed=0)
    assert wrapped.intervene({"gravity": -15.0})["gravity"] == -15.0
    assert wrapped.step(wrapped.action_space.sample())[4]["intervention"] == {"gravity": -15.0}
    with pytest.raises(ValueError, match="no causal factors"):
        OOTDProbeWrapper(gym.make("Pendulum-v1"), CountingDetector()).intervene({"gravity": 1.0})
