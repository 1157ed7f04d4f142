"""GalilAIDetector: detection quality on Hopper, honesty, reproducibility, persistence, errors."""

from __future__ import annotations

import gc
import json
import weakref
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest

import galilai_envs  # noqa: F401
from galilai_detect import CEMConfig, GalilAIDetector
from galilai_detect.conformal import conditional_threshold_rank
from galilai_detect.seeding import Stream, derive_seed
from galilai_envs import TaskDistribution
from galilai_envs.locomotion import CausalHopperEnv

TRAIN_MASSES = np.linspace(0.2, 2.0, 9)
SEEDS = (0, 1, 2)
SMALL = CEMConfig(n_plans=10, n_iterations=4)


def hopper(**do) -> gym.Env:
    return gym.make("GalilAI/Hopper-v0", do=do)


def train_envs() -> list[gym.Env]:
    return [hopper(mass=float(m)) for m in TRAIN_MASSES]


HOPPER_MASS = TaskDistribution("GalilAI/Hopper-v0", {"mass": (0.2, 2.0)})  # its grid: TRAIN_MASSES


@pytest.fixture(scope="module")
def fitted() -> dict[int, GalilAIDetector]:
    """The default (calibrated) verdict's statistic on the paper's 9 even training values, on 19
    probes drawn from the distribution under the marginal guarantee (the default fit's own grid and
    guarantee are tested below)."""
    return {seed: GalilAIDetector(search=SMALL, progress=False, n_probes=19, guarantee="marginal", n_check=0,
                                  grid_size=9, placement="even").fit(HOPPER_MASS, seed=seed) for seed in SEEDS}


@pytest.mark.parametrize("do", [{"gravity": -19.6}, {"gravity": -2.0}, {"gravity_x": 10.0}],
                         ids=["gravity-19.6", "gravity-2", "gravity_x10"])
def test_unseen_factor_shift_is_flagged_for_most_seeds(fitted, do):
    flags = [fitted[s].detect(hopper(**do)).is_ootd for s in SEEDS]
    assert sum(flags) >= 2, flags


@pytest.mark.parametrize("do", [{}, {"mass": 0.55}, {"mass": 1.6}], ids=["nominal", "mass0.55", "mass1.6"])
def test_in_distribution_env_is_not_flagged_for_most_seeds(fitted, do):
    flags = [fitted[s].detect(hopper(**do)).is_ootd for s in SEEDS]
    assert sum(flags) <= 1, flags


def test_scores_rank_ootd_above_in_distribution(fitted):
    det = fitted[0]
    ootd = [det.detect(hopper(**do)).score for do in ({"gravity": -19.6}, {"gravity_x": 10.0})]
    ind = [det.detect(hopper(**do)).score for do in ({}, {"mass": 1.6})]
    assert min(ootd) > max(ind)


class SecretiveHopper(CausalHopperEnv):
    """A test env that refuses to tell its factors: any detector that asks fails."""

    @property
    def causal_factors(self):  # type: ignore[override]
        raise AssertionError("the detector read the test env's causal factors")

    @property
    def randomized_factors(self):  # type: ignore[override]
        raise AssertionError("the detector read the test env's randomized factors")

    def _read_factors(self):
        raise AssertionError("the detector read factors back from the test env")


def test_detector_never_reads_the_test_envs_factors(fitted):
    env = SecretiveHopper(do={"gravity_x": 10.0})
    env._read_factors = SecretiveHopper._read_factors.__get__(env)  # armed only after construction
    detection = fitted[0].detect(env)
    assert isinstance(detection.is_ootd, bool) and np.isfinite(detection.score)


def test_same_seed_same_verdict_and_bit_identical_score_with_any_thread_count():
    envs = train_envs()[::2]
    test = hopper(gravity=-5.0)
    results = []
    for threads in (1, 2, 2):
        det = GalilAIDetector(search=CEMConfig(n_plans=6, n_iterations=2), n_threads=threads, progress=False,
                              verdict="paper")
        d = det.fit(envs, seed=11).detect(test)
        results.append((d.is_ootd, d.score, d.info["labels"], d.info["experiment"]))
    assert results[0] == results[1] == results[2]
    other = GalilAIDetector(search=CEMConfig(n_plans=6, n_iterations=2), progress=False, verdict="paper").fit(envs, seed=12)
    assert other.detect(test).info["experiment"] != results[0][3]


def test_detection_info_describes_the_search(fitted):
    state = fitted[0].get_state()
    paper = GalilAIDetector.from_state(replace(state, params={**state.params, "verdict": "paper"}))
    d = paper.detect(hopper(gravity_x=10.0))
    assert len(d.info["belief_set"]) == 3 and len(d.info["labels"]) == 4
    assert len(d.info["rewards_per_iteration"]) == SMALL.n_iterations
    assert np.asarray(d.info["experiment"]).shape == (SMALL.n_actions, 3)
    assert all(0 <= i < len(TRAIN_MASSES) for i in d.info["belief_set"])


def test_save_and_load_without_pickle_give_the_same_detection(fitted, tmp_path):
    det = fitted[1]
    det.save(tmp_path / "det")
    meta = json.loads((tmp_path / "det" / "detector.json").read_text())
    assert meta["format"] == "galilai-detector" and meta["n_copies"] == len(TRAIN_MASSES) and meta["copies_stored"]
    with np.load(tmp_path / "det" / "arrays.npz", allow_pickle=False) as z:
        assert z["trajectories"].shape[0] == len(TRAIN_MASSES)
    loaded = GalilAIDetector.load(tmp_path / "det")
    test = hopper(gravity=-19.6)
    a, b = det.detect(test), loaded.detect(test)
    assert (a.is_ootd, a.score, a.info["p_value"], a.info["statistics"]) == (b.is_ootd, b.score, b.info["p_value"],
                                                                             b.info["statistics"])
    assert loaded.calibration == det.calibration and loaded.calibration is not None  # kept, as JSON
    assert det.grid_axes is not None and loaded.grid_axes == det.grid_axes  # the fit(dist)'s training values


def test_a_state_whose_training_values_disagree_with_its_copies_is_refused(fitted):
    state = fitted[0].get_state()
    assert state.meta["grid_axes"]["mass"] == pytest.approx(TRAIN_MASSES, abs=1e-12)
    for axes in ({"mass": [0.2, 2.0]}, {"mass": [0.2]}, {"mass": [0.2, float("nan")]}, ["mass"]):
        with pytest.raises(ValueError, match="grid_axes"):
            GalilAIDetector.from_state(replace(state, meta={**state.meta, "grid_axes": axes}))
    older = GalilAIDetector.from_state(replace(state, meta={k: v for k, v in state.meta.items() if k != "grid_axes"}))
    assert older.grid_axes is None  # a save from before the training values were stored: none known


def test_belief_rules(fitted):
    det = fitted[0]
    for rule, extra in (("cluster", {}), ("knn", {"k": 5}), ("epsilon", {"epsilon": 1e9})):
        state = det.get_state()
        other = GalilAIDetector.from_state(replace(state, params={**state.params, "belief": rule, **extra}))
        d = other.detect(hopper(gravity_x=10.0))
        assert len(d.info["belief_set"]) >= 2
        if rule == "epsilon":
            assert len(d.info["belief_set"]) == len(TRAIN_MASSES)
    state = det.get_state()
    tight = GalilAIDetector.from_state(replace(state, params={**state.params, "belief": "epsilon", "epsilon": 1e-9}))
    with pytest.raises(ValueError, match="empty belief set"):
        tight.detect(hopper(gravity_x=10.0))


def test_knn_with_fewer_training_envs_than_k_uses_them_all():
    det = GalilAIDetector(search=CEMConfig(n_plans=4, n_iterations=1), progress=False, verdict="paper")  # k = 3
    det.fit([hopper(mass=0.5), hopper(mass=1.5)], seed=0)
    assert sorted(det.detect(hopper(mass=1.0)).info["belief_set"]) == [0, 1]


def test_clear_errors():
    det = GalilAIDetector(search=SMALL, progress=False, verdict="paper")
    with pytest.raises(RuntimeError, match="fit"):
        det.detect(hopper())
    with pytest.raises(ValueError, match="at least two"):
        det.fit([hopper()])
    with pytest.raises(ValueError, match="differ"):
        det.fit([hopper(), gym.make("GalilAI/Walker2d-v0")])
    with pytest.raises(ValueError, match="belief"):
        GalilAIDetector(belief="nearest")
    with pytest.raises(ValueError, match="epsilon"):
        GalilAIDetector(belief="epsilon")
    det.fit([hopper(mass=0.5), hopper(mass=1.5), hopper(mass=1.0)], seed=0)
    with pytest.raises(ValueError, match="spaces differ"):
        det.detect(gym.make("GalilAI/Walker2d-v0"))
    with pytest.raises(ValueError, match="backend"):
        det.detect(gym.make("Pendulum-v1"))


def test_unstable_test_env_is_flagged_not_crashed(fitted, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo logs the divergence warning to MUJOCO_LOG.TXT in the cwd
    env = hopper()
    env.unwrapped.model.opt.timestep = 0.5  # a simulator that diverges under any experiment
    d = fitted[0].detect(env)
    assert d.is_ootd and d.info["unstable"] and d.score == float("inf")


def test_generic_step_loop_backend_end_to_end(tmp_path):
    train = [gym.make("Pendulum-v1", g=g) for g in (8.0, 9.0, 10.0, 11.0)]
    det = GalilAIDetector(search=CEMConfig(n_plans=6, n_iterations=2, hold=5), k=2, progress=False,
                          verdict="paper").fit(train, seed=0)
    heavy = gym.make("Pendulum-v1", g=9.5)
    heavy.unwrapped.m = 3.0  # an unseen factor: the pendulum's mass
    d = det.detect(heavy)
    assert isinstance(d.is_ootd, bool) and np.isfinite(d.score)
    det.save(tmp_path / "pendulum")
    with pytest.raises(ValueError, match="train_envs"):
        GalilAIDetector.load(tmp_path / "pendulum")
    loaded = GalilAIDetector.load(tmp_path / "pendulum", train_envs=train)
    assert loaded.detect(heavy).score == d.score


def test_works_with_the_manipulation_envs():
    pytest.importorskip("gymnasium_robotics")
    train = [gym.make("GalilAI/FetchPush-v0", do={"block_mass": m}) for m in (1.0, 2.0, 3.0)]
    det = GalilAIDetector(search=CEMConfig(n_plans=4, n_iterations=1, hold=2), k=2, progress=False,
                          verdict="paper").fit(train, seed=0)
    assert det.fitted.backend.name == "step_loop"  # Fetch acts through mocap, not actuator controls
    d = det.detect(gym.make("GalilAI/FetchPush-v0", do={"gravity": -19.6}))
    assert isinstance(d.is_ootd, bool) and np.isfinite(d.score) and len(d.info["labels"]) == 3


# -- the calibrated verdict ------------------------------------------------------------------------
def test_calibrated_verdict_reports_its_p_value_and_statistic(fitted):
    det = fitted[0]
    cal = det.calibration
    assert cal is not None and cal.source == "distribution" and len(cal.probe_statistics) == det.probe_count == 19
    assert GalilAIDetector().probe_count == 158 and GalilAIDetector(guarantee="marginal").probe_count == 99
    assert GalilAIDetector(statistic="isolation").probe_count == 45
    assert GalilAIDetector(statistic="isolation", guarantee="marginal").probe_count == 19
    for do in ({"gravity_x": 10.0}, {"mass": 1.3}):
        d = det.detect(hopper(**do))
        p = d.info["p_value"]
        assert d.info["statistic"] == det.statistic and d.score == d.info["statistics"][det.statistic]
        assert p == (1 + sum(s >= d.score for s in cal.probe_statistics)) / 20
        assert d.is_ootd == (p <= det.alpha)
        assert d.info["paper_verdict"] is None  # the default statistic needs no second search


def test_the_default_fit_holds_its_rate_for_this_fit_and_measures_it_on_held_out_envs():
    det = GalilAIDetector(search=SMALL, progress=False, grid_size=5, n_probes=45, n_check=12).fit(HOPPER_MASS, seed=3)
    cal = det.calibration
    assert cal.delta == 0.1 and cal.level < det.alpha  # the conditional threshold: a higher probe
    assert len(det.fitted.copies) == 5 and sorted(det.grid_axes["mass"]) == det.grid_axes["mass"]
    assert det.grid_axes["mass"][0] == 0.2 and det.grid_axes["mass"][-1] == 2.0
    held = HOPPER_MASS.probe_envs(12, seed=derive_seed(3, Stream.CHECK), axes=det.grid_axes)
    assert cal.held_out is not None and cal.held_out.n == 12
    assert cal.held_out.flagged == sum(det.detect(env).is_ootd for env in held) == det.check(held).flagged
    for d in (det.detect(hopper(gravity_x=10.0)), det.detect(hopper(mass=1.3))):
        assert d.is_ootd == cal.is_ootd(d.score)
        assert d.is_ootd == (d.score > sorted(cal.probe_statistics)[conditional_threshold_rank(45, 0.05, 0.1) - 1])


def test_the_outcome_placement_is_seeded_within_the_range_and_the_probes_avoid_it():
    a = GalilAIDetector(search=SMALL, progress=False, grid_size=7)._place(HOPPER_MASS, 0)
    assert a == GalilAIDetector(search=SMALL, progress=False, grid_size=7)._place(HOPPER_MASS, 0)
    values = a["mass"]
    assert len(values) == 7 == len(set(values)) and values == sorted(values) and values[0] == 0.2 and values[-1] == 2.0
    assert values != HOPPER_MASS.grid(7)  # not the even grid: the outcome moves faster at the light end
    probes = HOPPER_MASS.probe_points(200, seed=1, axes=a)
    assert min(abs(p["mass"] - v) for p in probes for v in values) > 1e-3 * 1.8


def test_the_default_placement_follows_most_experiments_and_the_previous_one_is_kept_by_name():
    """Walker2d's mass, seed 1: a few experiments under which one end of the lightest interval
    falls and the other does not made the previous placement (one distance over all experiments)
    leave 0.20-0.26 unsplit, where gravity shifts then went unflagged; the default's interquartile
    mean over experiments splits it. The previous placement still places what it did, by name."""
    walker = TaskDistribution("GalilAI/Walker2d-v0", {"mass": (0.2, 2.0)})
    assert GalilAIDetector().placement == "outcome_iqm" and GalilAIDetector(verdict="paper").placement == "even"
    default = GalilAIDetector(progress=False)._place(walker, 1)["mass"]
    previous = GalilAIDetector(progress=False, placement="outcome")._place(walker, 1)["mass"]
    assert len(default) == len(previous) == 25 and default[0] == previous[0] == 0.2
    assert previous[:6] == [0.2, 0.25625, 0.284375, 0.2984375, 0.3125, 0.340625]
    assert 0.2 < default[1] < previous[1]


def test_the_placements_distance_is_what_most_experiments_see():
    from galilai_detect.galilai.placement import _gap

    rng = np.random.default_rng(0)
    a = rng.normal(size=(8, 30))
    b = a + 0.1  # every experiment moves a little ...
    far = b.copy()
    far[0] += 50.0  # ... and one of them a lot (one end falls under it)
    scale = np.ones(30)
    assert _gap(a, far, scale, robust=True) == pytest.approx(_gap(a, b, scale, robust=True))  # trimmed away
    assert _gap(a, far, scale, robust=False) > 100 * _gap(a, b, scale, robust=False)  # the previous: that experiment's
    diverged = far.copy()
    diverged[3, 0] = np.nan
    assert _gap(a, diverged, scale, robust=True) == float("inf")  # a divergence is never trimmed


def test_the_views_default_fit_runs_only_the_search_iterations_its_verdict_reads():
    """The views are the search's first 40 plans: a 2-iteration search evaluates the same ones a
    longer search starts with, so the verdict is the same at a fraction of the fit."""
    envs, probes = train_envs(), [hopper(mass=m) for m in np.linspace(0.25, 1.95, 19)]
    short = GalilAIDetector(progress=False, guarantee="marginal")
    assert short.search.n_iterations == 2 and short.detect_search == CEMConfig()  # the paper's second search
    assert GalilAIDetector(verdict="paper").search == CEMConfig()  # the paper's method, by name
    short.fit(envs, seed=0, probe_envs=probes)
    longer = GalilAIDetector(search=CEMConfig(n_iterations=4), progress=False, guarantee="marginal")
    longer.fit(envs, seed=0, probe_envs=probes)
    assert np.array_equal(short.fitted.views.plans, longer.fitted.views.plans)
    assert short.calibration.probe_statistics == longer.calibration.probe_statistics
    test = hopper(gravity=-14.0, mass=0.9)
    assert short.detect(test).score == longer.detect(test).score


def test_the_active_verification_searches_in_the_test_env_and_its_probes_search_too():
    det = GalilAIDetector(search=SMALL, progress=False, statistic="active", alpha=0.1, guarantee="marginal")
    probes = [hopper(mass=m) for m in np.linspace(0.25, 1.95, 9)]
    det.fit(train_envs(), seed=0, probe_envs=probes)
    ex = det.examine(hopper(gravity_x=10.0), second_search=False, verify=True)
    v = ex.verification
    n_views = len(det.fitted.views.plans)
    assert len(v.plans) == len(v.departures) == n_views + 60  # the views, then 3 iterations of 20
    assert len(v.neighbours) == 5 and set(v.neighbours) <= set(range(len(TRAIN_MASSES)))
    d = det.detect(hopper(gravity_x=10.0))
    assert d.score == float(np.max(v.departures)) == d.info["statistics"]["active"] and d.is_ootd
    assert len(set(det.calibration.probe_statistics)) == 9  # each probe searched with its own seed
    assert GalilAIDetector(statistic="active").check_count == 0  # each held-out env would cost a search


def test_a_second_search_statistic_reports_the_papers_verdict_too():
    # the marginal guarantee's 9 probes, each with a second search (the conditional one would need 22)
    det = GalilAIDetector(search=SMALL, progress=False, statistic="isolation_margin", alpha=0.1, guarantee="marginal")
    det.fit(HOPPER_MASS, seed=0)
    d = det.detect(hopper(gravity_x=10.0))
    assert isinstance(d.info["paper_verdict"], bool) and d.score == d.info["statistics"]["isolation_margin"]
    assert len(d.info["labels"]) == 4 and d.info["p_value"] == det.calibration.p_value(d.score)


def test_probes_are_drawn_off_the_grid_and_reproducibly():
    points = HOPPER_MASS.probe_points(50, seed=3)
    values = np.array([p["mass"] for p in points])
    assert values.min() >= 0.2 and values.max() <= 2.0
    assert np.abs(values[:, None] - TRAIN_MASSES[None]).min() > 1e-3
    assert points == HOPPER_MASS.probe_points(50, seed=3) and points != HOPPER_MASS.probe_points(50, seed=4)


def test_user_probes_and_leave_one_out():
    tiny = CEMConfig(n_plans=4, n_iterations=1)
    envs = train_envs()
    marginal = {"search": tiny, "progress": False, "guarantee": "marginal"}
    det = GalilAIDetector(alpha=0.1, **marginal).fit(envs, seed=0)  # 9 envs: alpha 0.1 by LOO
    assert det.calibration is not None and det.calibration.source == "leave-one-out"
    assert len(det.calibration.probe_statistics) == 9
    assert det.detect(hopper(mass=1.0)).info["p_value"] >= 0.1
    conditional = GalilAIDetector(search=tiny, progress=False, alpha=0.1).fit(envs, seed=0)
    assert conditional.calibration is None  # the conditional guarantee at 0.1 needs 22: no verdict from 9
    probes = [hopper(mass=m) for m in np.linspace(0.25, 1.95, 19)]
    det = GalilAIDetector(**marginal).fit(envs, seed=0)
    with pytest.raises(RuntimeError, match="calibrate"):
        det.detect(hopper())  # 9 training envs cannot hold alpha = 0.05 alone
    assert det.calibrate(probes) is det and det.calibration.source == "user"
    again = GalilAIDetector(**marginal).fit(envs, seed=0, probe_envs=probes)
    assert again.calibration == det.calibration
    with pytest.raises(ValueError, match="at least 22 probes"):  # the default guarantee: refused, state unchanged
        conditional.calibrate(probes)
    assert conditional.calibration is None


def test_bad_calibration_input_raises_before_any_rollout(monkeypatch):
    with pytest.raises(ValueError, match="alpha"):
        GalilAIDetector(alpha=0.0)
    with pytest.raises(ValueError, match="alpha"):
        GalilAIDetector(alpha=1.5)
    with pytest.raises(ValueError, match="verdict"):
        GalilAIDetector(verdict="strict")
    with pytest.raises(ValueError, match="statistic"):
        GalilAIDetector(statistic="nope")
    with pytest.raises(ValueError, match="99"):
        GalilAIDetector(alpha=0.01, n_probes=50, guarantee="marginal")
    with pytest.raises(ValueError, match="230"):  # the conditional guarantee at 0.01 needs more
        GalilAIDetector(alpha=0.01, n_probes=50)
    with pytest.raises(ValueError, match="guarantee"):
        GalilAIDetector(guarantee="strict")
    with pytest.raises(ValueError, match="placement"):
        GalilAIDetector(placement="random")
    with pytest.raises(ValueError, match="grid_size"):
        GalilAIDetector(grid_size=1)
    det = GalilAIDetector(search=CEMConfig(n_plans=4, n_iterations=1), progress=False)
    from galilai_detect.backends import MujocoBackend

    def no_rollouts(*args, **kwargs):
        raise AssertionError("a rollout ran before the input was checked")

    monkeypatch.setattr(MujocoBackend, "rollout", no_rollouts)
    with pytest.raises(ValueError, match="at least 19"):
        det.fit(train_envs(), seed=0, probe_envs=[hopper()] * 5)
    with pytest.raises(ValueError, match="probe env #0"):
        det.fit(train_envs(), seed=0, probe_envs=[gym.make("GalilAI/Walker2d-v0")] * 19)


def test_a_first_stage_statistic_needs_no_second_search():
    probes = [hopper(mass=m) for m in np.linspace(0.25, 1.95, 19)]
    det = GalilAIDetector(search=CEMConfig(n_plans=4, n_iterations=1), statistic="nearest_ratio", progress=False,
                          guarantee="marginal")
    det.fit(train_envs(), seed=0, probe_envs=probes)
    d = det.detect(hopper(gravity_x=10.0))
    assert d.info["paper_verdict"] is None and "labels" not in d.info  # no second search ran
    assert set(d.info["statistics"]) == {"nearest_ratio", "interpolation", "local_interpolation", "multi_experiment",
                                         "multi_experiment_median", "local_views", "local_views_iqm",
                                         "local_views_median"}  # not "active": no verification
    assert d.info["p_value"] is not None
    assert d.score == d.info["statistics"]["nearest_ratio"]


def test_lazy_probe_envs_are_the_probes_made_as_they_are_read():
    eager, lazy = HOPPER_MASS.probe_envs(4, seed=1), HOPPER_MASS.probe_envs(4, seed=1, lazy=True)
    assert len(lazy) == 4 and lazy[0] is not lazy[0]  # a fresh env at every read: none is kept
    assert [e.unwrapped.causal_factors for e in lazy] == [e.unwrapped.causal_factors for e in eager]
    assert [e.unwrapped.causal_factors for e in lazy[1:3]] == [e.unwrapped.causal_factors for e in eager[1:3]]
    with pytest.raises(IndexError):
        lazy[4]


def test_a_fit_of_a_distribution_makes_its_probes_one_at_a_time(monkeypatch):
    # A pybullet TriFinger holds a physics server of its own (about 50 MB): a default fit's 158
    # probes and their copies, all made before the first was examined, took more than 15 GB.
    live, most, make = weakref.WeakSet(), [0], gym.make

    def counted(*args, **kwargs):
        env = make(*args, **kwargs)
        gc.collect()
        live.add(env.unwrapped)
        most[0] = max(most[0], len(live))
        return env

    monkeypatch.setattr(gym, "make", counted)
    det = GalilAIDetector(search=SMALL, progress=False, grid_size=3, placement="even", n_probes=19,
                          guarantee="marginal", n_check=6).fit(HOPPER_MASS, seed=0)
    assert len(det.calibration.probe_statistics) == 19 and det.calibration.held_out.n == 6
    assert most[0] <= 3 + 2, most  # the 3 training envs, and a probe (or held-out env) at a time
