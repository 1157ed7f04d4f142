"""Passive detectors: fit on in-distribution transitions, score each step, calibrate, monitor online."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import galilai_envs  # noqa: F401
from galilai_detect.passive import (
    CUSUM,
    GaussianDetector,
    KNNDetector,
    OODMonitorWrapper,
    PEDMDetector,
    RandomPolicy,
    Raw,
    Transitions,
    WindowMean,
    auroc,
    calibrate,
    calibrate_scores,
    collect_transitions,
    cusum,
    first_alarms,
    window_mean,
)
from galilai_detect.conformal import threshold as conformal_threshold
from galilai_detect.registry import (
    DETECTORS,
    PASSIVE_DETECTORS,
    make_passive_detector,
    resolve_detector_class,
)
from galilai_envs import ScheduledIntervention

STEPS = 40
SHIFT = {"gravity_x": 15.0}  # a strong push along +x: the paper's "wind" at 1.5 g
TINY = {"pedm": {"ensemble_size": 3, "hidden_sizes": (64, 64), "epochs": 30}, "gaussian": {}, "knn": {}, "linear": {}}


def hopper(**kwargs):
    # No early termination: every episode lasts STEPS steps, so a shift mid-episode is always inside it.
    return gym.make("GalilAI/Hopper-v0", terminate_when_unhealthy=False, max_episode_steps=STEPS, **kwargs)


@pytest.fixture(scope="module")
def data():
    return {"train": collect_transitions(hopper(), n_episodes=20, seed=0),
            "held_out": collect_transitions(hopper(), n_episodes=20, seed=1),
            "fresh": collect_transitions(hopper(), n_episodes=10, seed=2),
            "shifted": collect_transitions(hopper(do=SHIFT), n_episodes=5, seed=2)}


@pytest.fixture(scope="module")
def fitted(data):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a small model on a shared machine trains faster on one thread
    try:
        return {name: make_passive_detector(name, params).fit(data["train"]) for name, params in TINY.items()}
    finally:
        torch.set_num_threads(threads)


# ----------------------------------------------------------------------------- transitions


def test_collect_transitions_is_seeded_and_labels_a_scheduled_shift():
    a = collect_transitions(hopper(), n_episodes=2, seed=3)
    b = collect_transitions(hopper(), n_episodes=2, seed=3)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.next_obs, b.next_obs)
    assert a.shifted is None and len(a) == 2 * STEPS
    assert a.episode.tolist() == [0] * STEPS + [1] * STEPS and a.step[:3].tolist() == [0, 1, 2]
    np.testing.assert_array_equal(a.obs[1:STEPS], a.next_obs[:STEPS - 1])  # rows chain in time
    env = ScheduledIntervention(hopper(), SHIFT, at_step=7)
    s = collect_transitions(env, n_episodes=2, seed=3)
    assert s.shifted.tolist() == ([False] * 7 + [True] * (STEPS - 7)) * 2


def test_collect_transitions_takes_a_callable_or_an_sb3_style_model():
    zero = collect_transitions(hopper(), lambda obs: np.zeros(3), n_episodes=1, max_steps=5)
    assert len(zero) == 5 and not zero.actions.any()

    class Model:  # SB3's predict(obs, deterministic) -> (action, state)
        def predict(self, obs, deterministic=False):
            assert deterministic
            return np.full(3, 0.5), None

    assert (collect_transitions(hopper(), Model(), n_episodes=1, max_steps=3).actions == 0.5).all()
    with pytest.raises(ValueError, match="policy"):
        collect_transitions(hopper(), policy=3, n_episodes=1)
    with pytest.raises(ValueError, match="n_episodes"):
        collect_transitions(hopper(), n_episodes=0)
    with pytest.raises(ValueError, match="Box"):
        RandomPolicy(gym.spaces.Discrete(3))


@pytest.mark.parametrize("kwargs, message", [
    ({"obs": np.zeros(3)}, "shape"),
    ({"next_obs": np.zeros((4, 3))}, "width"),
    ({"actions": np.zeros((5, 1))}, "same length"),
    ({"obs": np.full((4, 2), np.nan)}, "NaN"),
    ({"episode": np.zeros(3, dtype=int)}, "episode"),
    ({"shifted": np.zeros(4)}, "booleans"),
])
def test_transitions_reject_bad_arrays(kwargs, message):
    good = {"obs": np.zeros((4, 2)), "actions": np.zeros((4, 1)), "next_obs": np.zeros((4, 2))}
    with pytest.raises(ValueError, match=message):
        Transitions(**{**good, **kwargs})


# ------------------------------------------------------------------------------- detectors


@pytest.mark.parametrize("name", TINY)
def test_each_detector_separates_a_severe_shift(name, fitted, data):
    det = fitted[name]
    scores = np.r_[det.score(data["fresh"]), det.score(data["shifted"])]
    labels = np.r_[np.zeros(len(data["fresh"]), bool), np.ones(len(data["shifted"]), bool)]
    assert auroc(scores, labels) > 0.75


@pytest.mark.parametrize("name", TINY)
def test_batched_scores_equal_row_by_row(name, fitted, data):
    rows = data["fresh"].select(slice(0, 25))
    batch = fitted[name].score(rows)
    one_by_one = np.array([fitted[name].score(rows.select([i]))[0] for i in range(len(rows))])
    assert batch.shape == (25,) and batch.dtype == np.float64
    np.testing.assert_allclose(batch, one_by_one, rtol=1e-4, atol=1e-5)


def test_the_same_seed_gives_the_same_scores(data):
    small = data["train"].select(slice(0, 200))
    a = make_passive_detector("pedm", TINY["pedm"], epochs=3, seed=4).fit(small).score(data["fresh"])
    b = make_passive_detector("pedm", TINY["pedm"], epochs=3, seed=4).fit(small).score(data["fresh"])
    c = make_passive_detector("pedm", TINY["pedm"], epochs=3, seed=5).fit(small).score(data["fresh"])
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    k1 = KNNDetector(max_train=100, seed=1).fit(small).score(data["fresh"])
    assert np.array_equal(k1, KNNDetector(max_train=100, seed=1).fit(small).score(data["fresh"]))
    assert not np.array_equal(k1, KNNDetector(max_train=100, seed=2).fit(small).score(data["fresh"]))


def test_pedm_runs_on_the_given_device_and_loads_onto_one(data, tmp_path):
    small = data["train"].select(slice(0, 200))
    ref = make_passive_detector("pedm", TINY["pedm"], epochs=2, seed=4).fit(small)
    want = ref.score(data["fresh"])
    for device in ("cpu", torch.device("cpu")):
        det = make_passive_detector("pedm", TINY["pedm"], epochs=2, seed=4, device=device).fit(small)
        assert det.get_params()["device"] == "cpu" and det.model.max_logvar.device == torch.device("cpu")
        np.testing.assert_array_equal(det.score(data["fresh"]), want)
    ref.save(tmp_path / "pedm")
    loaded = PEDMDetector.load(tmp_path / "pedm", device=torch.device("cpu"))
    assert loaded.device == torch.device("cpu")
    np.testing.assert_array_equal(loaded.score(data["fresh"]), want)
    for bad, message in (("gpu0", "not a torch device"), (0, "device must be")):
        with pytest.raises(ValueError, match=message):
            make_passive_detector("pedm", TINY["pedm"], device=bad)
        with pytest.raises(ValueError):
            PEDMDetector.load(tmp_path / "pedm", device=bad)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="not available on this machine"):
            make_passive_detector("pedm", TINY["pedm"], device="cuda")
    else:  # the GPU's scores are the CPU's to float32 roundoff
        gpu = make_passive_detector("pedm", TINY["pedm"], epochs=2, seed=4, device="cuda").fit(small)
        np.testing.assert_allclose(gpu.score(data["fresh"]), want, rtol=1e-3, atol=1e-3)
    with pytest.raises(ValueError, match="takes no device"):
        fitted_knn = KNNDetector(max_train=50, seed=1).fit(small)
        fitted_knn.save(tmp_path / "knn")
        KNNDetector.load(tmp_path / "knn", device="cpu")


@pytest.mark.parametrize("name", TINY)
def test_bad_input_raises_and_leaves_the_detector_as_it_was(name, fitted, data):
    fresh = make_passive_detector(name, TINY[name])
    with pytest.raises(ValueError, match="not fitted"):
        fresh.score(data["fresh"])
    det = fitted[name]
    before = det.score(data["fresh"])
    narrow = Transitions(data["fresh"].obs[:, :5], data["fresh"].actions, data["fresh"].next_obs[:, :5])
    with pytest.raises(ValueError, match="fitted on"):
        det.score(narrow)
    with pytest.raises(ValueError, match="Transitions"):
        det.score(data["fresh"].obs)
    with pytest.raises(ValueError, match="Transitions"):
        det.fit(data["fresh"].obs)
    with pytest.raises(ValueError, match="at least"):
        det.fit(data["train"].select(slice(0, 1)))
    np.testing.assert_array_equal(det.score(data["fresh"]), before)


def test_bad_constructor_arguments():
    for name, kwargs in [("knn", {"k": 0}), ("knn", {"k": 10, "max_train": 5}), ("gaussian", {"shrinkage": 2.0}),
                         ("linear", {"ridge": -1.0}), ("linear", {"ridge": float("nan")}),
                         ("pedm", {"hidden_sizes": (0,)}), ("pedm", {"epochs": 0}), ("pedm", {"seed": -1})]:
        with pytest.raises(ValueError):
            make_passive_detector(name, kwargs)


def test_passive_registry_is_separate_from_the_active_one():
    assert set(PASSIVE_DETECTORS) == {"pedm", "gaussian", "knn", "linear"} and set(DETECTORS) == {"galilai", "pnn"}
    assert isinstance(make_passive_detector("knn", k=3), KNNDetector)
    assert isinstance(make_passive_detector("galilai_detect.passive.classical:GaussianDetector"), GaussianDetector)
    with pytest.raises(ValueError, match="unknown passive detector"):
        make_passive_detector("galilai")
    with pytest.raises(ValueError, match="not a passive detector"):
        make_passive_detector("galilai_detect.galilai.detector:GalilAIDetector")
    with pytest.raises(ValueError, match="unknown detector"):
        resolve_detector_class("knn")


# ------------------------------------------------------------------------------ aggregates


def test_window_mean_and_cusum_on_hand_made_sequences():
    np.testing.assert_allclose(window_mean([1, 2, 3, 4, 10], 2), [1, 1.5, 2.5, 3.5, 7])
    np.testing.assert_allclose(window_mean([3, 1], 5), [3, 2])
    np.testing.assert_allclose(cusum([0, 2, 2, 0, 0, 3], drift=1), [0, 1, 2, 1, 0, 2])
    # a step up from 0 to 2 after 5 quiet steps: CUSUM with drift 1 climbs by 1 a step from there
    s = cusum([0.5] * 5 + [2.0] * 4, drift=1.0)
    assert s[:5].tolist() == [0] * 5 and s[5:].tolist() == [1, 2, 3, 4]
    x = np.random.default_rng(0).normal(size=50)
    for agg in (Raw(), WindowMean(7), CUSUM(0.3)):
        state = agg.online()
        online = [state.update(v) for v in x]
        np.testing.assert_allclose(online, agg.apply(x), rtol=1e-12, atol=1e-12)
        state.reset()
        assert state.update(x[0]) == pytest.approx(agg.apply(x[:1])[0])
    for bad in (lambda: WindowMean(0), lambda: CUSUM(float("nan")), lambda: window_mean([1, np.nan], 2),
                lambda: cusum([[1.0]], 0.0)):
        with pytest.raises(ValueError):
            bad()


# ----------------------------------------------------------------------------- calibration


def test_conformal_threshold_bounds_the_false_alarm_rate():
    rng = np.random.default_rng(0)
    rates = []
    for _ in range(200):  # exchangeable values: a new one exceeds the threshold at most alpha of the time
        values = rng.exponential(size=100)
        rates.append(np.mean(rng.exponential(size=200) > conformal_threshold(values, 0.1)))
    assert 0.07 <= np.mean(rates) <= 0.1
    assert conformal_threshold(np.arange(99.0), 0.01) == 98.0  # the largest of 99 values
    with pytest.raises(ValueError, match="at least 99"):
        conformal_threshold(np.arange(98.0), 0.01)
    with pytest.raises(ValueError, match="alpha"):
        conformal_threshold(np.arange(10.0), 1.5)


def test_per_step_calibration_gives_its_false_alarm_rate_on_fresh_in_distribution_episodes(fitted, data):
    det = fitted["gaussian"]
    cal = calibrate(det, data["held_out"], alpha=0.1, per="step")
    assert cal.per == "step" and cal.n == len(data["held_out"])
    rate = np.mean(det.score(data["fresh"]) > cal.threshold)
    assert 0.04 <= rate <= 0.18  # 400 correlated steps around 0.1


def test_per_episode_calibration_thresholds_each_episodes_maximum(fitted, data):
    det = fitted["knn"]
    agg = WindowMean(5)
    cal = calibrate(det, data["held_out"], alpha=0.1, per="episode", aggregate=agg)
    scores = det.score(data["held_out"])
    maxima = sorted(window_mean(scores[s], 5).max() for s in data["held_out"].episode_slices())
    assert cal.n == 20 and cal.threshold == maxima[18]  # ceil(21 * 0.9) = 19th smallest of 20
    alarms = first_alarms(scores, data["held_out"], cal)
    assert (alarms >= 0).sum() == 1  # only the episode with the largest maximum
    with pytest.raises(ValueError, match="episode ids"):
        calibrate(det, Transitions(data["held_out"].obs, data["held_out"].actions, data["held_out"].next_obs))
    with pytest.raises(ValueError, match="at least 9"):
        calibrate(det, data["held_out"].select(slice(0, 5 * STEPS)), alpha=0.1)
    with pytest.raises(ValueError, match="per"):
        calibrate_scores(scores, data["held_out"], per="run")


def test_a_training_conditional_threshold_holds_its_rate_for_nine_draws_in_ten():
    """delta: the rate holds for this calibration's threshold with probability 1 - delta, where the
    marginal threshold's holds only on average (one draw's rate is often above alpha)."""
    n_episodes, steps, alpha, delta = 199, 3, 0.05, 0.1
    ids = np.repeat(np.arange(n_episodes), steps)
    z = np.zeros((len(ids), 1))
    episodes = Transitions(z, z, z, ids, np.tile(np.arange(steps), n_episodes))
    rng = np.random.default_rng(0)
    above = {None: 0, delta: 0}
    for _ in range(400):
        scores = rng.random(len(ids))  # an episode's maximum of 3 uniforms: its rate above t is 1 - t**3
        for d in above:
            cal = calibrate_scores(scores, episodes, alpha=alpha, delta=d)
            above[d] += 1 - cal.threshold**3 > alpha
    assert above[delta] / 400 <= delta + 0.03  # exactly: P(rate > alpha) = 0.064 at rank 194 of 199
    assert above[None] / 400 > 0.35  # the marginal one: P = 0.46 (its rate is alpha on average)
    maxima = np.sort(scores.reshape(n_episodes, steps).max(axis=1))
    cal = calibrate_scores(scores, episodes, alpha=alpha, delta=delta)
    assert cal.delta == delta and cal.threshold == maxima[193]  # conditional_threshold_rank(199, 0.05, 0.1) = 194
    assert calibrate_scores(scores, episodes, alpha=alpha).threshold == maxima[189]  # ceil(200 * 0.95) = 190
    with pytest.raises(ValueError, match="at least 45"):
        calibrate_scores(scores[: 40 * steps], episodes.select(slice(0, 40 * steps)), alpha=alpha, delta=delta)
    with pytest.raises(ValueError, match="delta"):
        calibrate_scores(scores, episodes, alpha=alpha, delta=1.5)


def test_auroc_matches_the_pairwise_definition():
    assert auroc([0.1, 0.4, 0.35, 0.8], np.array([False, False, True, True])) == 0.75
    assert auroc([1.0, 1.0], np.array([False, True])) == 0.5  # ties count one half
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=60).round(1), rng.random(60) < 0.4
    pairs = [(p > n) + 0.5 * (p == n) for p in x[y] for n in x[~y]]
    assert auroc(x, y) == pytest.approx(np.mean(pairs))
    with pytest.raises(ValueError):
        auroc([1.0, 2.0], np.array([True, True]))


# -------------------------------------------------------------------------------- monitor


def test_monitor_alarms_after_a_scheduled_shift_not_before_and_resets(fitted, data):
    det = fitted["gaussian"]
    cal = calibrate(det, data["held_out"], alpha=0.1, per="episode", aggregate=WindowMean(5))
    env = OODMonitorWrapper(ScheduledIntervention(hopper(), {"gravity_x": 25.0}, at_step=15), det, cal)
    policy = RandomPolicy(env.action_space, seed=0)
    for episode in range(3):
        obs, _ = env.reset(seed=10 + episode)
        assert env.alarm_step is None
        rows, infos = [], []
        for _ in range(STEPS):
            action = policy(obs)
            next_obs, _, terminated, truncated, info = env.step(action)
            rows.append((obs, action, next_obs))
            infos.append(info)
            obs = next_obs
            if terminated or truncated:
                break
        alarm = infos[-1]["ootd_alarm_step"]
        assert alarm is not None and 15 <= alarm < STEPS
        assert [i["ootd_alarm"] for i in infos] == [t >= alarm for t in range(len(infos))]  # sticky
        assert all(i["ootd_alarm_step"] == (alarm if t >= alarm else None) for t, i in enumerate(infos))
        # the online scores and statistics are the batch ones
        batch = det.score(Transitions(*(np.array(c) for c in zip(*rows, strict=True))))
        np.testing.assert_allclose([i["ootd_score"] for i in infos], batch, rtol=1e-9)
        np.testing.assert_allclose([i["ootd_statistic"] for i in infos], window_mean(batch, 5), rtol=1e-9)


def test_monitor_rejects_what_it_cannot_use(fitted, data):
    cal = calibrate(fitted["gaussian"], data["held_out"], alpha=0.1, aggregate=CUSUM(1.0))
    with pytest.raises(ValueError, match="fitted"):
        OODMonitorWrapper(hopper(), GaussianDetector(), 1.0)
    with pytest.raises(ValueError, match="differs"):
        OODMonitorWrapper(hopper(), fitted["gaussian"], cal, aggregate=WindowMean(3))
    with pytest.raises(ValueError, match="threshold"):
        OODMonitorWrapper(hopper(), fitted["gaussian"], float("nan"))
    env = OODMonitorWrapper(hopper(), fitted["gaussian"], 0.0)  # a numeric threshold, raw scores
    env.reset(seed=0)
    info = env.step(np.zeros(3))[4]
    assert info["ootd_alarm"] and info["ootd_alarm_step"] == 0 and info["ootd_statistic"] == info["ootd_score"]
    env.reset()
    assert env.alarm_step is None


class CountingStepDetector:
    """A stand-in passive detector: the score of a transition is how many it has scored this episode
    (so the alarm's step is known), and it keeps the actions it saw."""

    is_fitted = True

    def __init__(self) -> None:
        self.actions: list[np.ndarray] = []

    def score_step(self, obs, action, next_obs):
        self.actions.append(np.asarray(action, dtype=np.float64))
        return float(len(self.actions))


def test_monitor_responses_to_its_alarm_are_the_probe_wrappers():
    # threshold 2.5 on the raw score: the alarm is raised at step 2, the response acts from step 3 on
    det = CountingStepDetector()
    stopped = OODMonitorWrapper(hopper(), det, 2.5, response="stop")
    obs, _ = stopped.reset(seed=0)
    infos = [stopped.step(np.zeros(3))[4] for _ in range(3)]
    assert [i["ootd_response"] for i in infos] == ["none", "none", "stop"] and stopped.alarm_step == 2
    out_obs, reward, terminated, truncated, info = stopped.step(np.zeros(3))
    assert truncated and not terminated and reward == 0.0 and len(det.actions) == 3  # not stepped, not scored
    assert info["ootd_score"] is None and info["ootd_alarm"] and info["ootd_response"] == "stop"
    assert stopped.reset(seed=0)[1] is not None and stopped.active_response is None

    fallen_back = OODMonitorWrapper(hopper(), CountingStepDetector(), 2.5, response="fallback",
                                    fallback=lambda obs: np.full(3, 0.25))
    twin = hopper()
    fallen_back.reset(seed=1)
    twin.reset(seed=1)
    for t in range(5):
        obs, *_, info = fallen_back.step(np.zeros(3))
        expected = twin.step(np.zeros(3) if t < 3 else np.full(3, 0.25))[0]
        np.testing.assert_array_equal(obs, expected)  # the fallback acted from the step after the alarm
    np.testing.assert_array_equal(fallen_back.detector.actions[-1], np.full(3, 0.25))  # and was scored
    assert info["ootd_response"] == "fallback"

    calls = []
    handled = OODMonitorWrapper(hopper(), CountingStepDetector(), 2.5, response="handler",
                                on_ootd=lambda detection, wrapper: calls.append((detection, wrapper)))
    handled.reset(seed=0)
    for _ in range(5):
        info = handled.step(np.zeros(3))[4]
    (detection, wrapper), = calls  # once, at the alarm
    assert detection.is_ootd and detection.score == 3.0 and detection.info["alarm_step"] == 2
    assert wrapper is handled and info["ootd_response"] == "handler"


def test_monitor_refuses_bad_response_choices_before_touching_the_env():
    det = CountingStepDetector()
    with pytest.raises(ValueError, match="on_ootd"):
        OODMonitorWrapper(hopper(), det, 1.0, response="handler")
    with pytest.raises(ValueError, match="keyed on"):
        OODMonitorWrapper(hopper(), det, 1.0, response={"harmful": "stop"})  # the monitor has no harm verdict
    with pytest.raises(ValueError, match="response must be one of"):
        OODMonitorWrapper(hopper(), det, 1.0, response="panic")
    with pytest.raises(ValueError, match="fallback"):
        OODMonitorWrapper(hopper(), det, 1.0, response="fallback", fallback=3)


def test_monitor_forwards_intervene():
    env = OODMonitorWrapper(hopper(), CountingStepDetector(), 1.0)
    env.reset(seed=0)
    assert env.intervene({"gravity": -15.0})["gravity"] == -15.0
