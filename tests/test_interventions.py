"""Mid-episode interventions: ``env.unwrapped.intervene`` and the ``ScheduledIntervention`` wrapper."""

from __future__ import annotations

import copy
import pickle

import gymnasium as gym
import numpy as np
import pytest

import galilai_envs  # noqa: F401
from galilai_envs import ScheduledIntervention

ENV_IDS = ["GalilAI/Hopper-v0", "GalilAI/Walker2d-v0", "GalilAI/HalfCheetah-v0", "GalilAI/TriFingerPush-v0",
           ("GalilAI/TriFingerPush-v0", {"engine": "mujoco"}), "GalilAI/FetchPush-v0",
           # the other Gymnasium robots with vertical gravity (tests/test_robots.py covers them all)
           "GalilAI/Ant-v0", "GalilAI/Humanoid-v0", "GalilAI/HumanoidStandup-v0", "GalilAI/InvertedPendulum-v0",
           "GalilAI/InvertedDoublePendulum-v0"]
#: A gravity each env feels at once (the nominal is -9.81 everywhere).
SHIFTED = {"gravity": -16.0}
STEPS, AT = 8, 4


def flat(obs):
    return np.concatenate([np.ravel(v) for v in obs.values()]) if isinstance(obs, dict) else np.ravel(obs)


def actions(env, n=STEPS, seed=0):
    env.action_space.seed(seed)
    return [env.action_space.sample() for _ in range(n)]


def rollout(env, acts, at=None, do=SHIFTED):
    env.reset(seed=3)
    out, infos = [], []
    for t, a in enumerate(acts):
        if t == at:
            env.unwrapped.intervene(do)
        obs, _, _, _, info = env.step(a)
        out.append(flat(obs))
        infos.append(info)
    return np.array(out), infos


@pytest.fixture(scope="module", params=ENV_IDS, ids=str)
def env(request):
    env_id, kwargs = request.param if isinstance(request.param, tuple) else (request.param, {})
    e = gym.make(env_id, **kwargs)
    yield e
    e.close()


def test_the_physics_changes_at_the_intervention_step_and_not_before(env):
    acts = actions(env)
    base, _ = rollout(env, acts)
    shifted, infos = rollout(env, acts, at=AT)
    np.testing.assert_array_equal(shifted[:AT], base[:AT])  # bit for bit before
    assert not np.allclose(shifted[AT:], base[AT:])  # felt from the step after the intervention on
    assert all("intervention" not in i for i in infos[:AT])
    assert all(i["intervention"] == SHIFTED for i in infos[AT:])
    assert env.unwrapped.causal_factors["gravity"] == SHIFTED["gravity"]
    # the next reset starts from the episode's own factors again
    _, info = env.reset(seed=3)
    assert info["causal_factors"]["gravity"] == pytest.approx(-9.81)
    again, _ = rollout(env, acts)
    np.testing.assert_array_equal(again, base)


def test_the_episode_goes_on_from_its_state(env):
    # intervening with the values already in force must change nothing, bit for bit: the write
    # keeps the simulator's state (MuJoCo's mj_setConst would otherwise zero the joints)
    acts = actions(env)
    base, _ = rollout(env, acts)
    same, infos = rollout(env, acts, at=AT, do={"gravity": env.unwrapped.causal_factors["gravity"]})
    np.testing.assert_array_equal(same, base)
    assert infos[-1]["intervention"] == {"gravity": pytest.approx(-9.81)}


def test_bad_input_raises_the_resets_error_and_changes_nothing(env):
    acts = actions(env)
    base, _ = rollout(env, acts)
    env.reset(seed=3)
    name = next(iter(env.unwrapped.factor_specs))
    spec = env.unwrapped.factor_specs[name]
    out = []
    for t, a in enumerate(acts):
        if t == AT:
            for bad in ({"nope": 1.0}, {name: spec.high * 10 + 1}, {name: float("nan")}, [], 0, {name: 10**400}):
                with pytest.raises(ValueError) as at_step:
                    env.unwrapped.intervene(bad)
                with pytest.raises(ValueError) as at_reset:
                    env.unwrapped.check_intervention(bad)
                assert str(at_step.value) == str(at_reset.value)
            with pytest.raises(ValueError, match="'undo' must be True or False"):
                env.unwrapped.intervene(undo=1)
        obs, _, _, _, info = env.step(a)
        out.append(flat(obs))
        assert "intervention" not in info
    np.testing.assert_array_equal(np.array(out), base)


def test_undo_restores_the_episodes_factors_mid_episode(env):
    env.reset(seed=3)
    start = env.unwrapped.causal_factors
    env.unwrapped.intervene(SHIFTED)
    assert env.unwrapped.intervene(undo=True) == start
    _, _, _, _, info = env.step(env.action_space.sample())
    assert "intervention" not in info
    # undo before a do given in the same call, as reset's options
    assert env.unwrapped.intervene({"gravity": -12.0}, undo=True)["gravity"] == -12.0


def test_reset_interventions_still_hold_and_mid_episode_ones_end_at_reset():
    env = gym.make("GalilAI/Hopper-v0")
    env.reset(seed=0, options={"do": {"mass": 1.5}})
    env.unwrapped.intervene({"gravity": -15.0})
    assert env.unwrapped.causal_factors["mass"] == 1.5 and env.unwrapped.causal_factors["gravity"] == -15.0
    clone = copy.deepcopy(env.unwrapped)
    loaded = pickle.loads(pickle.dumps(env.unwrapped))
    for e in (clone, loaded):  # copies carry the intervention and end it at their reset as well
        assert e.causal_factors["gravity"] == -15.0
        _, _, _, _, info = e.step(np.zeros(3))
        assert info["intervention"] == {"gravity": -15.0}
    _, info = env.reset()
    assert info["causal_factors"]["mass"] == pytest.approx(1.5)  # the sticky do of reset
    assert info["causal_factors"]["gravity"] == pytest.approx(-9.81)


def test_scheduled_intervention_at_a_fixed_and_a_random_step():
    env = ScheduledIntervention(gym.make("GalilAI/Hopper-v0"), SHIFTED, at_step=3)
    _, info = env.reset(seed=1)
    assert info["intervention_step"] == 3
    shifted = []
    for _ in range(6):
        *_, info = env.step(np.zeros(3))
        shifted.append(info["shifted"])
    assert shifted == [False] * 3 + [True] * 3
    assert env.unwrapped.causal_factors["gravity"] == SHIFTED["gravity"]

    drawn = ScheduledIntervention(gym.make("GalilAI/Hopper-v0"), SHIFTED, at_step=(10, 20))
    steps = [drawn.reset(seed=s)[1]["intervention_step"] for s in range(20)]
    assert all(10 <= k <= 20 for k in steps) and len(set(steps)) > 3
    assert steps == [drawn.reset(seed=s)[1]["intervention_step"] for s in range(20)]  # seeded
    # the wrapper draws from a generator of its own: the env's episodes are unchanged by it
    plain = gym.make("GalilAI/Hopper-v0")
    np.testing.assert_array_equal(drawn.reset(seed=4)[0], plain.reset(seed=4)[0])


@pytest.mark.parametrize("bad, match", [
    ({"nope": 1.0}, "unknown causal factor"), ({"gravity": 1e9}, "outside its bounds"),
])
def test_scheduled_intervention_checks_its_do_at_construction(bad, match):
    with pytest.raises(ValueError, match=match):
        ScheduledIntervention(gym.make("GalilAI/Hopper-v0"), bad, at_step=1)


@pytest.mark.parametrize("at_step", [-1, 1.5, (5, 2), (1, 2, 3), "3", True])
def test_scheduled_intervention_checks_its_step(at_step):
    with pytest.raises(ValueError, match="at_step"):
        ScheduledIntervention(gym.make("GalilAI/Hopper-v0"), SHIFTED, at_step=at_step)


def test_gym_make_envs_and_the_scheduled_shift_forward_intervene():
    env = gym.make("GalilAI/Hopper-v0")  # CheckedReset outermost, then Gymnasium's own wrappers
    env.reset(seed=0)
    assert env.intervene(SHIFTED)["gravity"] == SHIFTED["gravity"] == env.unwrapped.causal_factors["gravity"]
    assert env.check_intervention({"mass": 2}) == {"mass": 2.0}
    assert env.intervene(undo=True)["gravity"] == pytest.approx(-9.81)
    scheduled = ScheduledIntervention(gym.make("GalilAI/Hopper-v0"), SHIFTED, at_step=3)
    scheduled.reset(seed=0)
    assert scheduled.intervene({"mass": 1.5})["mass"] == 1.5


def test_a_randomized_factor_is_refused_mid_episode_unless_overridden():
    env = gym.make("GalilAI/Hopper-v0", randomize={"mass": (0.2, 2.0)})
    env.reset(seed=0)
    drawn = env.unwrapped.causal_factors
    with pytest.raises(ValueError, match=r"randomized at every reset.*override_randomized=True") as refused:
        env.intervene({"mass": 3.0})
    assert "'do'" not in str(refused.value)  # the user called intervene, not reset(options={"do": ...})
    assert env.unwrapped.causal_factors == drawn
    # pushing the seen factor beyond its range, for the rest of the episode
    assert env.intervene({"mass": 3.0}, override_randomized=True)["mass"] == 3.0
    assert env.step(np.zeros(3))[4]["intervention"] == {"mass": 3.0}
    with pytest.raises(ValueError, match="outside its bounds"):  # the factor's bounds still hold
        env.intervene({"mass": 50.0}, override_randomized=True)
    with pytest.raises(ValueError, match="override_randomized"):
        env.intervene({"mass": 3.0}, override_randomized="yes")
    _, info = env.reset(seed=1)
    assert 0.2 <= info["causal_factors"]["mass"] <= 2.0  # the next reset draws it again
    with pytest.raises(ValueError, match=r"cannot be set with 'do'.*override_randomized=True"):
        env.reset(options={"do": {"mass": 3.0}})  # a reset's do still cannot fix it for good


def test_a_scheduled_shift_of_a_randomized_factor():
    base = gym.make("GalilAI/Hopper-v0", randomize={"mass": (0.2, 2.0)})
    with pytest.raises(ValueError, match="override_randomized"):
        ScheduledIntervention(base, {"mass": 3.0}, at_step=2)
    env = ScheduledIntervention(base, {"mass": 3.0}, at_step=2, override_randomized=True)
    env.reset(seed=0)
    infos = [env.step(np.zeros(3))[4] for _ in range(4)]
    assert [i["shifted"] for i in infos] == [False, False, True, True]
    assert infos[-1]["intervention"] == {"mass": 3.0}
