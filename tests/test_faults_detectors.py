"""Fault injection into both detectors: diverging physics in a training, test or probe env, user
bugs in an env, bad constructor arguments and settings whose cost has no bound, threads sharing a
detector.

No causal factor within its bounds makes a MuJoCo robot diverge, so divergence is provoked the way
a broken model would cause it: the actuator gear of the env's compiled model is scaled (x1e6
diverges at the first substep under any action; x1e4 makes Hopper diverge under some plans
only). The MuJoCo backend copies the model as it is, without a reset (a reset would rewrite the
gear from the ``actuator_strength`` factor). Searches are tiny: 4 plans, 2 iterations, 2 actions
of 5 frames; ensembles of 2 members trained for one epoch.
"""

from __future__ import annotations

import math
import re
import os
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

import galilai_envs  # noqa: F401
from galilai_detect import CEMConfig, GalilAIDetector, PNNDetector
from galilai_detect.active import MAX_DEFAULT_PROBES, THREADS_PER_CORE, max_threads
from galilai_detect.backends import BACKENDS, StepLoopBackend
from galilai_envs.distribution import TaskDistribution

ROBOTS = ("Hopper", "Walker2d", "HalfCheetah")
TINY = CEMConfig(n_plans=4, n_iterations=2, n_actions=2, hold=5)
MASSES = (0.5, 1.0, 1.5)
#: alpha 0.5 needs one probe: the calibrated verdicts at the price of a single probe.
ONE_PROBE = {"verdict": "calibrated", "alpha": 0.5, "guarantee": "marginal"}  # one probe: the marginal guarantee at 0.5


def galilai(**kw) -> GalilAIDetector:
    return GalilAIDetector(**{"search": TINY, "progress": False, "verdict": "paper", **kw})


def pnn(**kw) -> PNNDetector:
    return PNNDetector(**{"search": TINY, "ensemble_size": 2, "hidden_sizes": (8,), "epochs": 1, "batch_size": 64,
                          "calibration_seeds": 1, "calibration_envs": 1, "progress": False, "verdict": "paper", **kw})


DETECTORS = {"galilai": galilai, "pnn": pnn}


def robot(name: str, gear: float = 1.0, **do) -> gym.Env:
    env = gym.make(f"GalilAI/{name}-v0", do=do)
    env.unwrapped.model.actuator_gear[:] *= gear  # the fault: see the module docstring
    return env


def train(name: str, diverging: int | None = None, gear: float = 1e6) -> list[gym.Env]:
    return [robot(name, gear if i == diverging else 1.0, mass=m) for i, m in enumerate(MASSES)]


@pytest.fixture(scope="module", autouse=True)
def quiet(tmp_path_factory):
    """MuJoCo logs every divergence to MUJOCO_LOG.TXT in the cwd; small models want one torch thread."""
    cwd, threads = Path.cwd(), torch.get_num_threads()
    os.chdir(tmp_path_factory.mktemp("mujoco_log"))
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
    os.chdir(cwd)


@pytest.fixture(scope="module")
def fitted() -> dict[tuple[str, str], object]:
    """Each detector fitted on stable Hopper envs, with the paper verdict and calibrated on one probe."""
    out = {}
    for kind, make in DETECTORS.items():
        out[kind, "paper"] = make().fit(train("Hopper"), seed=0)
        out[kind, "calibrated"] = make(**ONE_PROBE).fit(train("Hopper"), seed=0, probe_envs=[robot("Hopper", mass=0.8)])
    return out


# -- a diverging training env ----------------------------------------------------------------------
@pytest.mark.parametrize("name", ROBOTS)
@pytest.mark.parametrize("kind", DETECTORS)
def test_fit_raises_naming_a_training_env_that_diverges_under_every_plan(kind, name):
    detector = DETECTORS[kind]()
    with pytest.raises(ValueError, match=r"training env #1 \(GalilAI/\w+-v0; mass=1, friction=1, [^)]*\) diverged numerically"):
        detector.fit(train(name, diverging=1), seed=0)
    assert not detector.is_fitted


@pytest.mark.parametrize("kind", DETECTORS)
def test_a_failed_refit_keeps_the_fit_in_force(kind):
    detector = DETECTORS[kind]().fit(train("Hopper"), seed=0)
    before = detector.get_state()
    with pytest.raises(ValueError, match="training env #2"):
        detector.fit(train("Hopper", diverging=2), seed=1)
    after = detector.get_state()
    assert after.meta == before.meta and after.params == before.params
    for key, array in before.arrays.items():
        np.testing.assert_array_equal(after.arrays[key], array)


def test_plans_that_diverge_now_and_then_are_scored_worst_not_fatal():
    envs = train("Hopper", diverging=1, gear=1e4)  # diverges under some plans only (about 60%)
    detector = galilai(search=CEMConfig(n_plans=8, n_iterations=2, n_actions=2, hold=10)).fit(envs, seed=0)
    exp = detector.experiment
    assert exp.stable is not None and not exp.stable.all()  # some plans did diverge
    assert math.isfinite(exp.reward) and np.isfinite(exp.trajectories).all()
    assert exp.search.rewards is not None and np.isneginf(exp.search.rewards).any()
    # the PNN models only the experiments every training env ran stably
    model = pnn(search=CEMConfig(n_plans=8, n_iterations=2, n_actions=2, hold=10)).fit(envs, seed=0)
    assert model.plans is not None and len(model.plans) == int(exp.stable.all(axis=1).sum()) < exp.stable.shape[0]


# -- a diverging test env --------------------------------------------------------------------------
@pytest.mark.parametrize("verdict", ["paper", "calibrated"])
@pytest.mark.parametrize("kind", DETECTORS)
def test_a_diverging_test_env_is_flagged_unstable_by_both_detectors(fitted, kind, verdict):
    d = fitted[kind, verdict].detect(robot("Hopper", gear=1e6))
    assert d.is_ootd is True and d.score == math.inf
    assert d.info["unstable"] is True and d.info["verdict"] == verdict and d.info["reason"]
    assert d.info["p_value"] == (0.5 if verdict == "calibrated" else None)  # 1 / (probes + 1)
    stable = fitted[kind, verdict].detect(robot("Hopper", mass=1.2))
    assert stable.info["unstable"] is False and math.isfinite(stable.score)


# -- a diverging probe -----------------------------------------------------------------------------
@pytest.mark.parametrize("kind", DETECTORS)
def test_fit_raises_naming_a_diverging_probe_and_stays_unfitted(kind):
    detector = DETECTORS[kind](**ONE_PROBE)
    with pytest.raises(ValueError, match=r"probe env #0 \(GalilAI/Hopper-v0; mass=0.8, [^)]*\) diverged numerically"):
        detector.fit(train("Hopper"), seed=0, probe_envs=[robot("Hopper", gear=1e6, mass=0.8)])
    assert not detector.is_fitted


@pytest.mark.parametrize("kind,verdict", [("galilai", "calibrated"), ("pnn", "calibrated"), ("pnn", "paper")])
def test_calibrate_raises_naming_a_diverging_probe_and_keeps_the_calibration(fitted, kind, verdict):
    detector = fitted[kind, verdict]
    probe = robot("Hopper", mass=1.2)
    before = detector.detect(probe)
    with pytest.raises(ValueError, match=r"probe env #0 \(GalilAI/Hopper-v0; mass=1, [^)]*\) diverged"):
        detector.calibrate([robot("Hopper", gear=1e6)])
    after = detector.detect(probe)
    assert (after.is_ootd, after.score, after.info["p_value"]) == (before.is_ootd, before.score, before.info["p_value"])


# -- detect's seed ---------------------------------------------------------------------------------
@pytest.mark.parametrize("verdict", ["paper", "calibrated"])
@pytest.mark.parametrize("kind", DETECTORS)
def test_detect_refuses_a_bad_seed_whether_or_not_its_statistic_uses_it(fitted, kind, verdict):
    # GalilAI's calibrated default statistic reads no second search: its seed was silently ignored.
    detector, env = fitted[kind, verdict], robot("Hopper", mass=1.2)
    for bad in ("abc", -1, 2.5, True, [0]):
        with pytest.raises(ValueError, match=re.escape(f"detect's seed must be None or a non-negative int, got {bad!r}")):
            detector.detect(env, seed=bad)
    assert detector.detect(env, seed=np.int64(3)).score == detector.detect(env, seed=3).score


# -- probes given to fit ---------------------------------------------------------------------------
@pytest.mark.parametrize("verdict", ["paper", "calibrated"])
@pytest.mark.parametrize("kind", DETECTORS)
def test_fit_refuses_probes_of_another_robot_under_every_verdict(kind, verdict, monkeypatch):
    detector = DETECTORS[kind](verdict=verdict, alpha=0.5)
    rolled = []
    for cls in BACKENDS.values():
        monkeypatch.setattr(cls, "rollout", lambda self, *a, _f=cls.rollout, **k: rolled.append(1) or _f(self, *a, **k))
    with pytest.raises(ValueError, match=r"probe env #0 differs from the training envs in its spaces"):
        detector.fit(train("Hopper"), seed=0, probe_envs=[robot("Walker2d")])
    with pytest.raises(ValueError, match=r"probe env #0 differs from the training envs in its robot structure"):
        detector.fit(train("Walker2d"), seed=0, probe_envs=[gym.make("GalilAI/HalfCheetah-v0", frame_skip=4)])
    assert not detector.is_fitted and not rolled  # refused before any rollout


@pytest.mark.parametrize("kind", DETECTORS)
def test_fit_calibrates_its_probes_under_the_paper_verdict_as_calibrate_does(kind):
    # GalilAI's paper verdict used to drop fit's probes: its detections then had no p-value.
    probes, test = [robot("Hopper", mass=0.8)], robot("Hopper", mass=1.9)
    via_fit = DETECTORS[kind](alpha=0.5).fit(train("Hopper"), seed=0, probe_envs=probes)
    via_calibrate = DETECTORS[kind](alpha=0.5).fit(train("Hopper"), seed=0).calibrate(probes)
    a, b = via_fit.detect(test), via_calibrate.detect(test)
    assert a.info["verdict"] == "paper"
    assert (a.is_ootd, a.score, a.info["p_value"], a.info.get("threshold")) == \
        (b.is_ootd, b.score, b.info["p_value"], b.info.get("threshold"))
    if kind == "galilai":
        assert a.info["p_value"] in (0.5, 1.0) and via_fit.calibration == via_calibrate.calibration
    else:
        assert via_fit.calibration_scores == via_calibrate.calibration_scores


# -- one detector, several threads -----------------------------------------------------------------
def in_threads(detector, envs: list[gym.Env], repeats: int = 2) -> list[float]:
    """Scores of ``envs`` (each ``repeats`` times) detected by threads started together, switching often."""
    jobs = envs * repeats
    start = threading.Barrier(len(jobs))
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-5)  # interleave the threads' searches as much as the GIL allows

    def detect(env: gym.Env) -> float:
        start.wait()
        return detector.detect(env).score

    try:
        with ThreadPoolExecutor(len(jobs)) as pool:
            return list(pool.map(detect, jobs))
    finally:
        sys.setswitchinterval(interval)


@pytest.mark.parametrize("kind,backend,n_threads", [
    ("galilai", "step_loop", None), ("galilai", "mujoco", 2), ("galilai", "process", 1), ("galilai", "process", 2),
    ("pnn", "mujoco", 2), ("pnn", "step_loop", None),
], ids=["galilai-step_loop", "galilai-mujoco", "galilai-process-local", "galilai-process-pool", "pnn-mujoco",
        "pnn-step_loop"])
def test_threads_sharing_a_detector_get_the_sequential_scores(kind, backend, n_threads):
    # The paper's verdict runs the second search on the belief set: the fitted training copies,
    # which the step loop steps in place (two threads used to step one copy together: wrong
    # scores, or a segfault).
    detector = DETECTORS[kind](backend=backend, n_threads=n_threads).fit(train("Hopper"), seed=0)
    tests = [robot("Hopper", mass=m) for m in (0.7, 1.2, 1.9)]
    sequential = [detector.detect(env).score for env in tests]
    assert in_threads(detector, tests) == sequential * 2


# -- the step loop: divergence is an outcome, a bug is an error ------------------------------------
class Faulty(gym.Env):
    """A 1-d env whose step misbehaves from ``at`` on: raises ``error``, or returns ``obs``/``reward``."""

    observation_space = spaces.Box(-np.inf, np.inf, (1,))
    action_space = spaces.Box(-1.0, 1.0, (1,))

    def __init__(self, at: int = 3, error: type[Exception] | None = None, obs: float = 0.0, reward: float = 0.0):
        self.at, self.error, self.bad_obs, self.bad_reward, self.t = at, error, obs, reward, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        if self.t < self.at:
            return np.full(1, self.t, np.float32), 0.0, False, False, {}
        if self.error is not None:
            raise self.error("boom")
        return np.full(1, self.bad_obs, np.float32), self.bad_reward, False, False, {}


def step_loop(env: gym.Env):
    with StepLoopBackend([StepLoopBackend.copy_env(env)]) as backend:
        return backend.rollout(np.zeros((1, 5, 1)))


@pytest.mark.parametrize("error", [RuntimeError, TypeError, KeyError])
def test_step_loop_lets_a_bug_in_the_env_propagate(error):
    with pytest.raises(error, match="boom"):
        step_loop(Faulty(error=error))


@pytest.mark.parametrize("fault", [{"obs": math.nan}, {"obs": math.inf}, {"reward": math.nan},
                                   {"reward": -math.inf}, {"error": FloatingPointError},
                                   {"error": OverflowError}],
                         ids=["nan-obs", "inf-obs", "nan-reward", "inf-reward", "fp-error", "overflow"])
def test_step_loop_counts_numerical_divergence_as_unstable(fault):
    assert not step_loop(Faulty(**fault)).valid.any()
    assert step_loop(Faulty(at=10, **fault)).valid.all()  # the fault comes after the rollout ends


def test_step_loop_counts_mujoco_instability_as_unstable(tmp_path):
    # MuJoCo resets a diverging simulation and carries on with finite observations: only its
    # warnings tell. A Gymnasium Hopper built from a model whose gear is x1e6.
    xml = Path(gym.__file__).parent / "envs" / "mujoco" / "assets" / "hopper.xml"
    broken = tmp_path / "hopper.xml"
    broken.write_text(xml.read_text().replace('gear="200.0"', 'gear="2e8"'))
    envs = [gym.make("Hopper-v5", xml_file=str(xml)), gym.make("Hopper-v5", xml_file=str(broken))]
    with StepLoopBackend([StepLoopBackend.copy_env(e) for e in envs]) as backend:
        traj = backend.rollout(np.random.default_rng(0).uniform(-1, 1, (2, 5, 3)))
    assert np.isfinite(traj.obs).all()
    assert traj.valid[:, 0].all() and not traj.valid[:, 1].any()


# -- bad constructor arguments: refused at construction, before any search --------------------------
@pytest.mark.parametrize("field,value", [
    ("widen", math.nan), ("widen", math.inf), ("widen", -0.1), ("elite_fraction", math.nan),
    ("elite_fraction", 0.0), ("n_plans", 0), ("n_plans", 2.5), ("n_iterations", True), ("n_actions", "6"),
    ("hold", 0), ("hold", 1.5),
])
def test_cem_config_refuses_bad_fields(field, value):
    with pytest.raises(ValueError, match=field):
        CEMConfig(**{field: value})


@pytest.mark.parametrize("kwargs,match", [
    ({"search": {"n_plans": 0}}, "n_plans"), ({"search": {"plans": 4}}, "unknown field"),
    ({"search": "fast"}, "CEMConfig"), ({"k": 0}, "k must"), ({"k": 2.5}, "k must"),
    ({"epsilon": math.nan}, "epsilon"), ({"belief": "epsilon"}, "epsilon"), ({"n_threads": 0}, "n_threads"),
    ({"backend": "gpu"}, "unknown backend"), ({"progress": "yes"}, "progress"), ({"distance": 3}, "distance"),
    ({"n_probes": 19.5}, "n_probes"), ({"statistic": None}, "statistic"), ({"n_threads": 10**9}, "n_threads"),
])
def test_galilai_refuses_bad_arguments_at_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GalilAIDetector(**kwargs)


@pytest.mark.parametrize("kwargs,match", [
    ({"ensemble_size": 0}, "ensemble_size"), ({"hidden_sizes": (0,)}, "hidden_sizes"), ({"epochs": 0}, "epochs"),
    ({"batch_size": 0}, "batch_size"), ({"lr": math.nan}, "lr"), ({"lr": 0.0}, "lr"),
    ({"threshold": math.nan}, "threshold"), ({"calibration_seeds": 0}, "calibration_seeds"),
    ({"calibration_envs": 0}, "calibration_envs"), ({"search": {"widen": math.nan}}, "widen"),
    ({"backend": "gpu"}, "unknown backend"), ({"n_threads": -1}, "n_threads"), ({"n_probes": 5}, "probes"),
    ({"n_threads": 10**9}, "n_threads"),
])
def test_pnn_refuses_bad_arguments_at_construction(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PNNDetector(**kwargs)


# -- settings whose cost is unbounded: refused before anything is allocated -------------------------
@pytest.mark.parametrize("kind,kw", [("galilai", {"statistic": "multi_experiment"}),
                                     ("galilai", {"statistic": "isolation"}), ("pnn", {})])
def test_an_alpha_that_would_draw_billions_of_probes_is_refused_unless_n_probes_says_so(kind, kw, monkeypatch):
    made = []
    monkeypatch.setattr(TaskDistribution, "probe_envs", lambda self, n, *a, **k: made.append(n) or [])
    with pytest.raises(ValueError, match="n_probes") as info:
        DETECTORS[kind](verdict="calibrated", alpha=1e-9, **kw)
    assert "probe envs" in str(info.value) and f"{MAX_DEFAULT_PROBES:,}" in str(info.value)
    assert not made
    # the user means it (more than the 2.3e9 the default conditional guarantee needs at this alpha)
    explicit = DETECTORS[kind](verdict="calibrated", alpha=1e-9, n_probes=10**10, **kw)
    assert explicit.probe_count == 10**10
    DETECTORS[kind](verdict="paper", alpha=1e-9)  # the paper's verdict draws no probes


@pytest.mark.parametrize("kind", DETECTORS)
def test_n_threads_is_bounded_by_the_machine_and_the_bound_is_stated(kind):
    DETECTORS[kind](n_threads=max_threads())
    with pytest.raises(ValueError, match=f"n_threads={max_threads() + 1} is more than {max_threads()}"):
        DETECTORS[kind](n_threads=max_threads() + 1)
    assert max_threads() >= THREADS_PER_CORE * (os.cpu_count() or 1)


@pytest.mark.parametrize("kind", DETECTORS)
def test_a_state_asking_for_too_many_threads_is_refused_before_any_backend_starts(fitted, kind, monkeypatch):
    detector = fitted[kind, "paper"]
    state = detector.get_state()
    state.params["n_threads"] = max_threads() + 1
    started = []
    for cls in BACKENDS.values():
        monkeypatch.setattr(cls, "__init__", lambda self, *a, _init=cls.__init__, **k: started.append(self) or
                            _init(self, *a, **k))
    with pytest.raises(ValueError, match="n_threads"):
        type(detector).from_state(state)
    assert not started


# -- passive monitoring: no silent NaN -------------------------------------------------------------
PASSIVE = {"gaussian": {}, "knn": {}, "linear": {},
           "pedm": {"ensemble_size": 2, "hidden_sizes": (16,), "epochs": 2}}


def passive_rows(n: int = 300, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Transitions of a noisy linear system: obs (n, 3), actions (n, 2)."""
    rng = np.random.default_rng(seed)
    obs, actions = rng.normal(size=(n, 3)), rng.uniform(-1, 1, (n, 2))
    next_obs = obs + 0.1 * actions @ np.ones((2, 3)) + 0.01 * rng.normal(size=(n, 3))
    return obs, actions, next_obs


@pytest.mark.parametrize("name", ["gaussian", "knn", "linear"])
def test_nan_written_into_the_callers_arrays_after_construction_never_reaches_a_fit(name):
    from galilai_detect.passive import Transitions
    from galilai_detect.registry import make_passive_detector

    obs, actions, next_obs = passive_rows()
    rows = Transitions(obs, actions, next_obs)
    clean = make_passive_detector(name, PASSIVE[name]).fit(Transitions(*passive_rows())).score(rows)
    obs[5] = np.nan  # the caller reuses its buffers
    next_obs[7, 1] = np.nan
    detector = make_passive_detector(name, PASSIVE[name]).fit(rows)
    scores = detector.score(rows)
    assert np.isfinite(scores).all()
    np.testing.assert_array_equal(scores, clean)
    with pytest.raises(ValueError, match="read-only"):
        rows.obs[0] = np.nan  # and the rows themselves cannot be changed behind the detector's back


@pytest.mark.parametrize("name", list(PASSIVE))
def test_a_detector_never_returns_nan_scores(name, monkeypatch):
    from galilai_detect.passive import Transitions
    from galilai_detect.registry import make_passive_detector

    detector = make_passive_detector(name, PASSIVE[name]).fit(Transitions(*passive_rows()))
    rows = Transitions(*passive_rows(10, seed=1))
    monkeypatch.setattr(type(detector), "_score", lambda self, t: np.full(len(t), np.nan))  # a broken score
    with pytest.raises(ValueError, match=f"{type(detector).__name__} gave NaN scores for 10 of 10 rows"):
        detector.score(rows)


@pytest.mark.parametrize("kind", ["error", "nll"])
def test_pedm_scores_finite_inputs_far_out_without_overflow(kind):
    from galilai_detect.passive import PEDMDetector, Transitions

    detector = PEDMDetector(**{**PASSIVE["pedm"], "score": kind}).fit(Transitions(*passive_rows()))
    obs, actions, next_obs = passive_rows(4, seed=1)
    obs[1] *= 1e20
    next_obs[2] += 1e20
    obs[3] = 1e300  # beyond what float64 arithmetic holds: reported as infinitely unlikely
    rows = Transitions(obs, actions, next_obs)
    scores = detector.score(rows)
    assert not np.isnan(scores).any() and np.isfinite(scores[:3]).all() and scores[3] == np.inf, scores
    assert min(scores[1], scores[2]) > 1e3 * scores[0]
    steps = [detector.score_step(o, a, n) for o, a, n in zip(obs, actions, next_obs, strict=True)]
    assert not np.isnan(steps).any() and steps[3] == np.inf
    np.testing.assert_allclose(steps[:3], scores[:3], rtol=1e-4)


@pytest.mark.parametrize("aggregate", ["Raw()", "WindowMean(3)", "CUSUM(1.0)"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_online_aggregates_refuse_what_the_batch_ones_refuse(aggregate, bad):
    from galilai_detect.passive import CUSUM, Raw, WindowMean  # noqa: F401  (named by the parameter)

    spec = eval(aggregate)
    scores = [5.0, 190.0, bad, 2.0]
    with pytest.raises(ValueError, match="NaN or infinite"):
        spec.apply(scores)
    state = spec.online()
    before = [state.update(s) for s in scores[:2]]
    with pytest.raises(ValueError, match="NaN or infinite"):
        state.update(bad)
    # the refused score changed nothing: the alarm-worthy 190 is still in the statistic
    assert state.update(2.0) == spec.apply([5.0, 190.0, 2.0])[-1]
    assert before == list(spec.apply(scores[:2]))
