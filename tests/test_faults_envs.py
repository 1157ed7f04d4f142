"""Fault injection in every registered env: non-finite actions, malformed interventions, other robots,
wrappers given what they cannot run.

Each env id is built once per module where a test only needs *an* env of that id (TriFinger and
Fetch take 0.2-0.3 s to build); construction-time errors necessarily build their own.
"""

from __future__ import annotations

import copy
import math
import importlib.util
import pickle
from collections.abc import Callable, Iterator

import gymnasium as gym
import numpy as np
import pytest

import galilai_envs
from galilai_detect import GalilAIDetector
from galilai_detect.backends import MujocoBackend, ProcessPoolBackend, StepLoopBackend
from galilai_detect.backends.base import check_compatible, copy_like
from galilai_detect.galilai.planner import CEMConfig
from galilai_detect.registry import make_detector
from galilai_envs import ScheduledIntervention
from galilai_envs.structure import structure_id

TRI, FETCH = "GalilAI/TriFingerPush-v0", "GalilAI/FetchPush-v0"
HAVE_MANIPULATION = all(importlib.util.find_spec(m) for m in ("pybullet", "gymnasium_robotics"))
IDS = [pytest.param(i, marks=pytest.mark.skipif(i in (TRI, FETCH) and not HAVE_MANIPULATION,
                                                   reason="the manipulation extra is not installed"))
       for i in galilai_envs.ENV_IDS]
BACKENDS = (MujocoBackend, ProcessPoolBackend, StepLoopBackend)

# gymnasium-robotics warns about Adroit envs on import, Gymnasium about unbounded boxes, MuJoCo
# about deprecated compiler attributes of HalfCheetah's model.
pytestmark = pytest.mark.filterwarnings("ignore::UserWarning", "ignore::DeprecationWarning")


@pytest.fixture(scope="module")
def shared() -> Iterator[Callable[[str], gym.Env]]:
    """``shared(env_id)``: one ``gym.make(env_id)`` per id for the whole module, closed at its end."""
    built: dict[str, gym.Env] = {}

    def get(env_id: str) -> gym.Env:
        if env_id not in built:
            built[env_id] = gym.make(env_id)
        return built[env_id]

    yield get
    for env in built.values():
        env.close()


def plan(env: gym.Env, n: int = 3) -> list[np.ndarray]:
    space = env.action_space
    return list(np.random.default_rng(7).uniform(space.low, space.high, (n, *space.shape)).astype(space.dtype))


def flat(env: gym.Env, obs: object) -> np.ndarray:
    return gym.spaces.flatten(env.unwrapped.observation_space, obs)


@pytest.fixture(scope="module")
def reference() -> Iterator[Callable[[str], list[np.ndarray]]]:
    """``reference(env_id)``: the observations of a fresh env after ``reset(seed=0)`` and each step of :func:`plan`."""
    cache: dict[str, list[np.ndarray]] = {}

    def get(env_id: str) -> list[np.ndarray]:
        if env_id not in cache:
            env = gym.make(env_id)
            observations = [flat(env, env.reset(seed=0)[0])]
            observations += [flat(env, env.step(a)[0]) for a in plan(env)]
            env.close()
            cache[env_id] = observations
        return cache[env_id]

    yield get


def bad_action(env: gym.Env, kind: str) -> np.ndarray:
    action = np.zeros(env.action_space.shape, env.action_space.dtype)
    if kind == "one NaN":
        action[-1] = np.nan
    elif kind == "all +inf":
        action[:] = np.inf
    else:  # "one -inf", among values in range
        action[:] = 0.5
        action[0] = -np.inf
    return action


# -- non-finite actions -----------------------------------------------------------------------------

@pytest.mark.parametrize("kind", ["one NaN", "all +inf", "one -inf"])
@pytest.mark.parametrize("env_id", IDS)
def test_a_non_finite_action_raises_and_leaves_the_env_as_it_was(env_id, kind, shared, reference):
    env, expected = shared(env_id), reference(env_id)
    a0, a1, _ = plan(env)
    env.reset(seed=0)
    np.testing.assert_array_equal(flat(env, env.step(a0)[0]), expected[1])
    with pytest.raises(ValueError, match="action must be finite"):
        env.step(bad_action(env, kind))
    # The episode goes on as if the bad action had never been sent...
    obs, reward, *_ = env.step(a1)
    np.testing.assert_array_equal(flat(env, obs), expected[2])
    assert np.isfinite(reward)
    # ...and the next one starts as a fresh env's does.
    np.testing.assert_array_equal(flat(env, env.reset(seed=0)[0]), expected[0])
    np.testing.assert_array_equal(flat(env, env.step(a0)[0]), expected[1])


@pytest.mark.skipif(not HAVE_MANIPULATION, reason="the manipulation extra is not installed")
def test_trifinger_reset_rebuilds_a_world_made_non_finite_behind_its_back(shared, reference):
    import pybullet as pb
    env, expected = shared(TRI), reference(TRI)
    base = env.unwrapped
    env.reset(seed=0)
    # A NaN reaching bullet by another way than an action (here: directly) poisons its state.
    pb.resetJointState(base._robot, base._joints[1], float("nan"), 0.0, physicsClientId=base.client_id)
    env.step(np.zeros(9, np.float32))
    assert not np.isfinite(base._measure()).all()
    np.testing.assert_array_equal(env.reset(seed=0)[0], expected[0])
    for a, want in zip(plan(env), expected[1:], strict=True):
        np.testing.assert_array_equal(env.step(a)[0], want)


# -- malformed interventions ------------------------------------------------------------------------

def first_factor(env_id: str) -> str:
    return next(iter(galilai_envs.factors.env_factor_specs(env_id)))


BAD_DO = {"empty list": [], "empty string": "", "zero": 0, "a set": {"x"},
          "int beyond float": "HUGE", "minus int beyond float": "-HUGE"}


def bad_do(env_id: str, name: str) -> object:
    value = BAD_DO[name]
    if value in ("HUGE", "-HUGE"):  # an int no float can hold: float() raises OverflowError
        return {first_factor(env_id): (-1 if value[0] == "-" else 1) * 10**400}
    return value


@pytest.mark.parametrize("name", list(BAD_DO))
@pytest.mark.parametrize("env_id", IDS)
def test_a_bad_do_raises_the_same_value_error_at_construction_and_at_reset(env_id, name, shared):
    env = shared(env_id)
    env.reset(seed=0)
    before = env.unwrapped.causal_factors
    with pytest.raises(ValueError) as at_reset:
        env.reset(options={"do": bad_do(env_id, name)})
    assert env.unwrapped.causal_factors == before
    message = str(at_reset.value)
    assert "mapping" in message or "too large" in message
    with pytest.raises(ValueError) as at_make:  # gym.make appends where it was raised
        gym.make(env_id, do=bad_do(env_id, name))
    assert str(at_make.value).startswith(message)


@pytest.mark.parametrize("bounds", [{0.2, 0.9}, {0: 0.2, 1: 0.9}, "ab", 0.5, (0.2, 0.5, 0.9)],
                         ids=["set", "index dict", "string", "number", "triple"])
@pytest.mark.parametrize("env_id", IDS)
def test_randomize_takes_only_a_low_high_pair(env_id, bounds):
    name = first_factor(env_id)
    with pytest.raises(ValueError, match=r"must be a \(low, high\) pair, a tuple or list of two numbers"):
        gym.make(env_id, randomize={name: bounds})


@pytest.mark.parametrize("env_id", IDS)
def test_copies_snapshot_the_callers_do_and_randomize(env_id):
    specs = list(galilai_envs.factors.env_factor_specs(env_id).values())
    held, drawn = specs[0], specs[1]
    do, randomize = {held.name: held.high}, {drawn.name: (drawn.low, drawn.high)}
    env = gym.make(env_id, do=do, randomize=randomize)
    env.reset(seed=3)
    factors, ranges = env.unwrapped.causal_factors, env.unwrapped.randomized_factors
    do[held.name] = held.low  # the caller reuses its dicts for the next env
    do["not a factor"] = 1.0
    randomize[drawn.name] = (drawn.nominal, drawn.nominal)
    copies = [copy.deepcopy(env), pickle.loads(pickle.dumps(env)),
              pickle.loads(ProcessPoolBackend.copy_env(env).blob)]
    draws = [env.reset(seed=4)[1]["causal_factors"][drawn.name]]
    for twin in copies:
        assert twin.unwrapped.causal_factors == factors and twin.unwrapped.randomized_factors == ranges
        draws.append(twin.reset(seed=4)[1]["causal_factors"][drawn.name])
        assert twin.unwrapped.causal_factors[held.name] == held.high
        twin.close()
    assert len(set(draws)) == 1 and draws[0] != drawn.nominal
    env.close()


@pytest.mark.skipif(not HAVE_MANIPULATION, reason="the manipulation extra is not installed")
def test_task_distribution_closes_the_env_it_validates_with(monkeypatch):
    made = []
    make = gym.make

    def spy(*args, **kwargs):
        made.append(make(*args, **kwargs))
        return made[-1]

    monkeypatch.setattr(gym, "make", spy)
    galilai_envs.TaskDistribution(TRI, {"block_mass": (0.1, 0.9)})
    assert made and all(env.unwrapped.client_id == -1 for env in made)  # its pybullet client released


# -- robots of different structure ------------------------------------------------------------------

@pytest.mark.parametrize("env_id", IDS)
def test_structure_id_and_signatures_do_not_change_with_the_factors(env_id, shared):
    specs = galilai_envs.factors.env_factor_specs(env_id)
    envs = [shared(env_id)] + [gym.make(env_id, do={s.name: getattr(s, end) for s in specs.values()})
                               for end in ("low", "high")]
    ids = {e.unwrapped.structure_id for e in envs}
    assert len(ids) == 1 and isinstance(ids.pop(), str)
    for cls in BACKENDS:
        # (A TriFinger deep copy builds a scene: its pickled copies check the same id, faster.)
        if cls.supports(envs[0]) and (cls is not StepLoopBackend or env_id != TRI):
            copies = [cls.copy_env(e) for e in envs]
            check_compatible(cls, copies)  # raises if they differed
            assert cls.signature(copies[0])[-1] == envs[0].unwrapped.structure_id
    for e in envs[1:]:
        e.close()


def test_every_robot_has_its_own_structure_id_and_plain_gymnasium_envs_match_ours(shared):
    ids = [p.values[0] for p in IDS if not p.marks or HAVE_MANIPULATION]
    structures = {env_id: shared(env_id).unwrapped.structure_id for env_id in ids}
    assert len(set(structures.values())) == len(structures), structures
    for name in ("Hopper", "Walker2d", "HalfCheetah"):
        assert structure_id(gym.make(f"{name}-v5")) == structures[f"GalilAI/{name}-v0"]
    assert structure_id(gym.make("Pendulum-v1")) is None  # no model: no structural check


def walker_and_cheetah() -> list[gym.Env]:
    """Two robots that agree in every size and bound the signatures held before structure."""
    return [gym.make("GalilAI/Walker2d-v0"), gym.make("GalilAI/HalfCheetah-v0", frame_skip=4)]


@pytest.mark.parametrize("cls", BACKENDS, ids=lambda c: c.name)
def test_every_backend_refuses_another_robot_of_equal_sizes(cls):
    walker, cheetah = (cls.copy_env(e) for e in walker_and_cheetah())
    assert cls.signature(walker)[:-1] == cls.signature(cheetah)[:-1]  # only the structure tells them apart
    with pytest.raises(ValueError, match="robot structure"):
        check_compatible(cls, [walker, cheetah])
    with pytest.raises(ValueError, match="robot structure"):
        copy_like(cls, walker_and_cheetah()[1:], cls.signature(walker))


def test_fit_refuses_walker2d_with_halfcheetah_before_any_rollout(monkeypatch):
    def no_rollout(self, actions):
        raise AssertionError("a rollout ran before the envs were checked")

    monkeypatch.setattr(MujocoBackend, "rollout", no_rollout)
    detector = GalilAIDetector(search=CEMConfig(n_plans=4, n_iterations=1), progress=False, verdict="paper")
    with pytest.raises(ValueError, match="robot structure"):
        detector.fit(walker_and_cheetah(), seed=0)


@pytest.mark.parametrize("name", ["galilai", "pnn"])
def test_detect_names_another_robot_of_equal_spaces(name):
    # a detector fitted on Walker2d asked about a HalfCheetah stepped like it: same spaces, so the
    # message must say that the robot differs, not the spaces
    params = {"search": {"n_plans": 4, "n_iterations": 1}, "progress": False, "verdict": "paper"}
    if name == "pnn":
        params.update(ensemble_size=2, hidden_sizes=[8], epochs=1, calibration_seeds=1)
    detector = make_detector(name, params)
    detector.fit([gym.make("GalilAI/Walker2d-v0", do={"mass": m}) for m in (0.8, 1.2)], seed=0)
    with pytest.raises(ValueError, match="another robot than the training envs"):
        detector.detect(walker_and_cheetah()[1])


# -- envs stepped otherwise ------------------------------------------------------------------------

def hoppers(*frame_skips: int) -> list[gym.Env]:
    return [gym.make("GalilAI/Hopper-v0", frame_skip=f) for f in frame_skips]


@pytest.mark.parametrize("cls", BACKENDS, ids=lambda c: c.name)
def test_every_backend_refuses_envs_of_another_frame_skip(cls):
    four, five = (cls.copy_env(e) for e in hoppers(4, 5))
    with pytest.raises(ValueError, match=r"control timing \(frame_skip 4 vs frame_skip 5"):
        check_compatible(cls, [four, five])
    with pytest.raises(ValueError, match=r"probe env #0 differs from the training envs in its control timing"):
        copy_like(cls, hoppers(5), cls.signature(four))


@pytest.mark.parametrize("backend", ["mujoco", "step_loop", "process"])
def test_fit_refuses_training_envs_of_mixed_frame_skip_on_every_backend(backend, monkeypatch):
    def no_rollout(self, actions):
        raise AssertionError("a rollout ran before the envs were checked")

    for cls in BACKENDS:
        monkeypatch.setattr(cls, "rollout", no_rollout)
    detector = GalilAIDetector(search=CEMConfig(n_plans=4, n_iterations=1), backend=backend, n_threads=1,
                               progress=False, verdict="paper")
    with pytest.raises(ValueError, match="control timing"):
        detector.fit(hoppers(4, 4, 5), seed=0)


@pytest.mark.parametrize("backend", ["step_loop", "process"])
def test_detect_refuses_a_test_env_of_another_frame_skip_on_every_backend(backend):
    detector = GalilAIDetector(search=CEMConfig(n_plans=4, n_iterations=1, n_actions=2, hold=5), backend=backend,
                               n_threads=1, progress=False, verdict="paper")
    detector.fit([gym.make("GalilAI/Hopper-v0", do={"mass": m}) for m in (0.8, 1.2)], seed=0)
    with pytest.raises(ValueError, match="the test env is stepped otherwise than the training envs: frame_skip 5 "
                                         "vs frame_skip 4"):
        detector.detect(hoppers(5)[0])


@pytest.mark.skipif(not HAVE_MANIPULATION, reason="the manipulation extra is not installed")
def test_trifinger_on_pybullet_refuses_another_action_repeat():
    envs = [gym.make(TRI, action_repeat=r) for r in (10, 5)]
    try:
        ten, five = (ProcessPoolBackend.copy_env(e) for e in envs)
        with pytest.raises(ValueError, match=r"control timing \(action_repeat 10 vs action_repeat 5"):
            check_compatible(ProcessPoolBackend, [ten, five])
        with pytest.raises(ValueError, match="control timing"):
            copy_like(ProcessPoolBackend, envs[1:], ProcessPoolBackend.signature(ten))
    finally:
        for e in envs:
            e.close()


# -- a refused reset changes no layer ---------------------------------------------------------------

def wrapper_state(env: gym.Env) -> list[tuple[str, object]]:
    """What Gymnasium's wrappers keep between calls: the step count, the reset flag, the checker's flags."""
    state, layer = [], env
    while isinstance(layer, gym.Wrapper):
        for name in ("_elapsed_steps", "_has_reset", "checked_reset", "checked_step"):
            if name in vars(layer):
                state.append((f"{type(layer).__name__}.{name}", vars(layer)[name]))
        layer = layer.env
    return state


#: The six env variants: each registered id, and TriFinger on its MuJoCo engine too.
VARIANTS = [pytest.param(p.values[0], {}, id=p.values[0].split("/")[1], marks=p.marks) for p in IDS] + [
    pytest.param(TRI, {"engine": "mujoco"}, id="TriFingerPush-v0-mujoco")]


@pytest.fixture(scope="module")
def variant() -> Iterator[Callable[[str, dict], gym.Env]]:
    """``variant(env_id, kwargs)``: one ``gym.make(env_id, **kwargs)`` per variant for the module."""
    built: dict[tuple, gym.Env] = {}

    def get(env_id: str, kwargs: dict) -> gym.Env:
        key = (env_id, tuple(sorted(kwargs.items())))
        if key not in built:
            built[key] = gym.make(env_id, **kwargs)
        return built[key]

    yield get
    for env in built.values():
        env.close()


@pytest.mark.parametrize("options", [{"do": {"mass": math.nan}}, {"undo": "yes"}, {"bogus": 1}, "do"],
                         ids=["nan-do", "bad-undo", "unknown-key", "not-a-dict"])
@pytest.mark.parametrize(("env_id", "kwargs"), VARIANTS)
def test_a_refused_reset_leaves_every_wrapper_as_it_was(env_id, kwargs, options, variant):
    env = variant(env_id, kwargs)
    a0, a1, _ = plan(env)
    env.reset(seed=0)
    env.step(a0)
    before, factors = wrapper_state(env), env.unwrapped.causal_factors
    assert ("TimeLimit._elapsed_steps", 1) in before
    if options == {"do": {"mass": math.nan}}:
        options = {"do": {first_factor(env_id): math.nan}}
    with pytest.raises(ValueError):
        env.reset(options=options)
    assert wrapper_state(env) == before and env.unwrapped.causal_factors == factors
    env.step(a1)
    assert ("TimeLimit._elapsed_steps", 2) in wrapper_state(env)  # the episode's count goes on


@pytest.mark.parametrize(("env_id", "kwargs"), VARIANTS)
def test_a_refused_first_reset_still_needs_a_reset_before_step(env_id, kwargs):
    env = gym.make(env_id, **kwargs)
    fresh = wrapper_state(env)
    with pytest.raises(ValueError, match="must be finite"):
        env.reset(options={"do": {first_factor(env_id): math.nan}})
    assert wrapper_state(env) == fresh
    with pytest.raises(gym.error.ResetNeeded):  # not a TypeError from deep inside the env
        env.step(plan(env)[0])
    env.reset(seed=0)  # and the first reset that succeeds runs the passive checker's checks
    assert all(v is True for k, v in wrapper_state(env) if k.endswith(("_has_reset", "checked_reset")))
    env.close()


# -- wrappers check what they are given at construction ---------------------------------------------
@pytest.fixture(scope="module")
def hopper_gaussian():
    from galilai_detect.passive import GaussianDetector, collect_transitions

    return GaussianDetector().fit(collect_transitions(gym.make("GalilAI/Hopper-v0"), n_episodes=1, max_steps=30))


def test_the_monitor_refuses_an_env_of_other_widths_at_construction(hopper_gaussian):
    from galilai_detect.passive import OODMonitorWrapper

    walker = gym.make("GalilAI/Walker2d-v0")  # used to construct, and fail only once the env had stepped
    fresh = wrapper_state(walker)
    with pytest.raises(ValueError, match=r"GalilAI/Walker2d-v0 has observations of 17 and actions of 6 numbers; the "
                                         r"GaussianDetector was fitted on transitions of observations of 11 and "
                                         r"actions of 3"):
        OODMonitorWrapper(walker, hopper_gaussian, 1.0)
    assert wrapper_state(walker) == fresh  # the env was not touched
    monitor = OODMonitorWrapper(gym.make("GalilAI/Hopper-v0"), hopper_gaussian, 1.0)  # the env it was fitted on
    monitor.reset(seed=0)
    assert math.isfinite(monitor.step(monitor.action_space.sample())[4]["ootd_score"])


@pytest.mark.skipif(not HAVE_MANIPULATION, reason="the manipulation extra is not installed")
def test_the_monitor_refuses_dict_observations_at_construction(hopper_gaussian):
    from galilai_detect.passive import OODMonitorWrapper

    fetch = gym.make(FETCH)  # a Dict observation space: used to give a TypeError at reset
    try:
        with pytest.raises(ValueError, match=r"OODMonitorWrapper needs an env whose observations are vectors of "
                                             r"numbers \(a Box space\).*GalilAI/FetchPush-v0's observations are "
                                             r"Dict\(.*FlattenObservation"):
            OODMonitorWrapper(fetch, hopper_gaussian, 1.0)
    finally:
        fetch.close()


@pytest.mark.parametrize("at_step", [2**63, (0, 2**63), (2**63, 2**63 + 5)], ids=["step", "high", "range"])
def test_scheduled_intervention_refuses_a_step_no_reset_could_draw(at_step):
    env = gym.make("GalilAI/Hopper-v0")
    fresh = wrapper_state(env)
    with pytest.raises(ValueError, match=r"at_step must be a step number from 0 to 9223372036854775807"):
        ScheduledIntervention(env, {"mass": 1.5}, at_step=at_step)  # (0, 2**63) used to make every reset raise
    assert wrapper_state(env) == fresh
    widest = ScheduledIntervention(env, {"mass": 1.5}, at_step=(0, 2**63 - 1))
    for seed in range(3):
        assert 0 <= widest.reset(seed=seed)[1]["intervention_step"] <= 2**63 - 1
