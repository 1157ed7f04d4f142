"""The locomotion envs: base-env equivalence, every factor's physical effect, the intervention API."""

from __future__ import annotations

import copy
import pickle

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env

import galilai_envs
from galilai_envs.mujoco_factors import AIR_DENSITY

BASE = {"GalilAI/Hopper-v0": "Hopper-v5", "GalilAI/Walker2d-v0": "Walker2d-v5",
        "GalilAI/HalfCheetah-v0": "HalfCheetah-v5"}
IDS = list(BASE)  # the locomotion envs; tests/test_manipulation.py covers the others
assert set(IDS) <= set(galilai_envs.ENV_IDS)


def make(env_id: str, **kwargs) -> gym.Env:
    return gym.make(env_id, **kwargs).unwrapped


def sim_snapshot(env: gym.Env) -> dict[str, np.ndarray]:
    """Everything a rejected intervention must leave untouched."""
    u = env.unwrapped
    m, d = u.model, u.data
    state = np.empty(mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_INTEGRATION))
    mujoco.mj_getState(m, d, state, mujoco.mjtState.mjSTATE_INTEGRATION)
    return {"state": state, "body_mass": m.body_mass.copy(), "body_inertia": m.body_inertia.copy(),
            "geom_friction": m.geom_friction.copy(), "gravity": m.opt.gravity.copy(), "wind": m.opt.wind.copy(),
            "density": np.array(m.opt.density), "dof_damping": m.dof_damping.copy(),
            "gear": m.actuator_gear.copy(), "rng": np.array(str(u.np_random.bit_generator.state))}


def in_air(env_id: str, do: dict, action: float | np.ndarray = 0.0, steps: int = 20, lift: float = 2.0) -> np.ndarray:
    """Lift the robot ``lift`` m, apply a constant action for ``steps`` steps; return qpos per step."""
    env = make(env_id, do=do, reset_noise_scale=0.0)
    env.reset(seed=0)
    qpos = env.init_qpos.copy()
    qpos[1] += lift  # qpos[1] is the root's height in all three robots
    env.set_state(qpos, np.zeros(env.model.nv))
    act = np.broadcast_to(np.asarray(action, dtype=np.float32), env.action_space.shape).copy()
    out = [env.data.qpos.copy()]
    for _ in range(steps):
        env.step(act)
        out.append(env.data.qpos.copy())
    return np.array(out)


# -- ecosystem checkers and base-env equivalence ----------------------------------------------------

@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_check_env(env_id):
    gym_check_env(gym.make(env_id).unwrapped, skip_render_check=True)


@pytest.mark.parametrize("env_id", IDS)
def test_sb3_check_env(env_id):
    from stable_baselines3.common.env_checker import check_env
    check_env(gym.make(env_id), warn=False)


@pytest.mark.parametrize("env_id", IDS)
def test_no_intervention_equals_base_v5(env_id):
    ours, base = gym.make(env_id), gym.make(BASE[env_id])
    o1, _ = ours.reset(seed=7)
    o2, _ = base.reset(seed=7)
    np.testing.assert_array_equal(o1, o2)
    rng = np.random.default_rng(7)
    for t in range(300):
        a = rng.uniform(ours.action_space.low, ours.action_space.high).astype(np.float32)
        r1, r2 = ours.step(a), base.step(a)
        np.testing.assert_array_equal(r1[0], r2[0], err_msg=f"obs differ at step {t}")
        assert r1[1:4] == r2[1:4], f"reward/flags differ at step {t}"
        if r1[2] or r1[3]:
            o1, _ = ours.reset()
            o2, _ = base.reset()
            np.testing.assert_array_equal(o1, o2)


def test_base_env_kwargs_keep_working():
    env = gym.make("GalilAI/Hopper-v0", exclude_current_positions_from_observation=False,
                   reset_noise_scale=0.0, do={"gravity": -5.0})
    obs, info = env.reset(seed=0)
    assert obs.shape == (12,) and info["causal_factors"]["gravity"] == -5.0
    np.testing.assert_array_equal(obs[:6], env.unwrapped.init_qpos)


def test_halfcheetah_drops_only_the_xml_deprecation_warning_and_restores_the_handler(capfd):
    from galilai_envs.locomotion import mujoco_warnings_dropped

    gym.make("GalilAI/HalfCheetah-v0", do={"mass": 1.2})
    assert "settotalmass" not in capfd.readouterr().out  # printed once per env before
    assert mujoco.get_mju_user_warning() is None  # MuJoCo's own printing is back
    seen: list[str] = []
    mujoco.set_mju_user_warning(seen.append)
    try:
        with mujoco_warnings_dropped("no such text"):
            gym.make("HalfCheetah-v5")  # other messages reach the handler installed before
    finally:
        mujoco.set_mju_user_warning(None)
    assert any("settotalmass" in m for m in seen)


# -- each factor changes the dynamics in the physically expected direction --------------------------

def joint_speed(env_id: str, do: dict, action: float = 0.0, joint_speed0: float = 0.0, seconds: float = 0.0) -> float:
    """In the air, from joint speed ``joint_speed0``, hold ``action``; the actuated joints' total speed after."""
    env = make(env_id, do=do, reset_noise_scale=0.0)
    env.reset(seed=0)
    qpos, qvel = env.init_qpos.copy(), np.zeros(env.model.nv)
    qpos[1] += 2.0
    qvel[3:] = joint_speed0
    env.set_state(qpos, qvel)
    for _ in range(max(1, int(seconds / env.dt))):  # short enough that no joint reaches a limit
        env.step(np.full(env.action_space.shape, action, dtype=np.float32))
    return float(np.abs(env.data.qvel[3:]).sum())


@pytest.mark.parametrize("env_id", IDS)
def test_mass_free_fall_is_mass_independent_but_actuation_is_not(env_id):
    steps = int(0.4 / make(env_id).dt)  # 0.4 s of free fall: about 0.8 m, all in the air
    light, heavy = in_air(env_id, {"mass": 1.0}, steps=steps), in_air(env_id, {"mass": 2.0}, steps=steps)
    np.testing.assert_allclose(light[:, 1], heavy[:, 1], atol=1e-6)  # Galileo: same fall in vacuum
    assert light[-1, 1] < light[0, 1] - 0.5  # ... and it did fall
    # the same torques accelerate heavier links less (armature, not scaled by mass, mutes it a little)
    assert joint_speed(env_id, {"mass": 2.0}, 0.3) < 0.95 * joint_speed(env_id, {"mass": 1.0}, 0.3)


@pytest.mark.parametrize("env_id", IDS)
def test_stronger_gravity_lands_sooner(env_id):
    def drop_time(g: float) -> int:
        z = in_air(env_id, {"gravity": g}, steps=150, lift=0.5)[:, 1]
        return int(np.argmax(z < z[0] - 0.3))
    strong, nominal, weak = drop_time(-19.6), drop_time(-9.81), drop_time(-2.0)
    assert 0 < strong < nominal < weak


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("factor,value", [("gravity_x", 5.0), ("wind", 15.0)])
def test_horizontal_push_follows_the_sign(env_id, factor, value):
    still = in_air(env_id, {})[-1, 0] - in_air(env_id, {})[0, 0]
    plus = in_air(env_id, {factor: value})
    minus = in_air(env_id, {factor: -value})
    assert plus[-1, 0] - plus[0, 0] > still + 1e-3
    assert minus[-1, 0] - minus[0, 0] < still - 1e-3


@pytest.mark.parametrize("env_id", IDS)
def test_weaker_actuator_moves_less(env_id):
    assert joint_speed(env_id, {"actuator_strength": 0.3}, 0.3) < 0.5 * joint_speed(env_id, {}, 0.3)


@pytest.mark.parametrize("env_id", IDS)
def test_more_damping_slows_joints_sooner(env_id):
    nominal = joint_speed(env_id, {}, joint_speed0=1.0, seconds=0.1)
    assert joint_speed(env_id, {"damping": 5.0}, joint_speed0=1.0, seconds=0.1) < 0.8 * nominal


@pytest.mark.parametrize("env_id", IDS)
def test_lower_friction_slides_further(env_id):
    def slide(friction: float) -> float:
        """Launch the standing robot at 2 m/s; how far its centre of mass travels in 0.4 s."""
        env = make(env_id, do={"friction": friction}, reset_noise_scale=0.0)
        env.reset(seed=0)
        qvel = np.zeros(env.model.nv)
        qvel[0] = 2.0
        env.set_state(env.init_qpos.copy(), qvel)
        x0 = env.data.subtree_com[1, 0]
        for _ in range(int(0.4 / env.dt)):
            env.step(np.zeros(env.action_space.shape, dtype=np.float32))
        return float(env.data.subtree_com[1, 0] - x0)
    assert slide(0.1) > slide(2.0) + 0.05


@pytest.mark.parametrize("env_id", IDS)
def test_model_fields_read_back_the_values_set(env_id):
    env = make(env_id)
    nominal = sim_snapshot(env)
    do = {"mass": 1.5, "friction": 0.5, "gravity": -19.6, "gravity_x": 3.0, "wind": 7.0,
          "damping": 2.0, "actuator_strength": 0.3}
    _, info = env.reset(options={"do": do})
    m = env.model
    np.testing.assert_allclose(m.body_mass, 1.5 * nominal["body_mass"])
    np.testing.assert_allclose(m.body_inertia, 1.5 * nominal["body_inertia"])
    np.testing.assert_allclose(m.geom_friction, 0.5 * nominal["geom_friction"])
    assert m.opt.gravity[2] == -19.6 and m.opt.gravity[0] == 3.0
    assert m.opt.wind[0] == 7.0 and m.opt.density == AIR_DENSITY
    np.testing.assert_allclose(m.actuator_gear[:, 0], 0.3 * nominal["gear"][:, 0])
    dofs = m.jnt_dofadr[m.actuator_trnid[:, 0]]
    np.testing.assert_allclose(m.dof_damping[dofs], 2.0 * nominal["dof_damping"][dofs])
    assert info["causal_factors"] == pytest.approx(do)
    assert env.causal_factors == do
    # undo restores the nominal model exactly (writes never compound)
    env.reset(options={"do": {"mass": 0.3}})
    env.reset(options={"undo": True})
    after = sim_snapshot(env)
    for key in ("body_mass", "body_inertia", "geom_friction", "gravity", "wind", "density", "dof_damping", "gear"):
        np.testing.assert_array_equal(after[key], nominal[key], err_msg=key)


# -- the intervention API ----------------------------------------------------------------------------

def test_do_persists_across_optionless_resets_and_undo_restores():
    env = gym.make("GalilAI/Hopper-v0")
    env.reset(options={"do": {"gravity": -19.6}})
    env.reset(options={"do": {"mass": 1.5}})  # adds to, does not replace, what is in force
    for _ in range(3):
        _, info = env.reset()
        assert info["causal_factors"]["gravity"] == -19.6
        assert info["causal_factors"]["mass"] == pytest.approx(1.5)
    _, info = env.reset(options={"undo": True, "do": {"wind": 2.0}})
    assert env.unwrapped.causal_factors == {**{s.name: s.nominal for s in env.unwrapped.factor_specs.values()},
                                            "wind": 2.0}


def test_causal_factors_is_a_fresh_dict():
    env = make("GalilAI/Hopper-v0", do={"mass": 2.0})
    env.causal_factors["mass"] = 0.1
    assert env.causal_factors["mass"] == 2.0 and env.model.body_mass[1] > 0


def test_construction_do_is_in_force_before_and_after_reset():
    env = gym.make("GalilAI/Walker2d-v0", do={"gravity_x": 4.0})
    assert env.unwrapped.causal_factors["gravity_x"] == 4.0
    _, info = env.reset(seed=1)
    assert info["causal_factors"]["gravity_x"] == 4.0


def test_persistence_through_gymnasium_sync_vector_env():
    envs = gym.vector.SyncVectorEnv([lambda: gym.make("GalilAI/Hopper-v0") for _ in range(2)])
    envs.reset(seed=0, options={"do": {"gravity": -3.0}})
    dones = 0
    for _ in range(400):  # random actions topple a Hopper quickly: autoreset happens
        _, _, term, trunc, _ = envs.step(envs.action_space.sample())
        dones += int(np.sum(term | trunc))
    assert dones > 0
    assert all(f["gravity"] == -3.0 for f in envs.get_attr("causal_factors"))


def test_persistence_through_sb3_dummy_vec_env_set_options():
    from stable_baselines3.common.env_util import make_vec_env
    venv = make_vec_env("GalilAI/Hopper-v0", n_envs=2, seed=0)
    venv.set_options({"do": {"actuator_strength": 0.5}})
    venv.reset()
    dones = 0
    for _ in range(400):
        _, _, done, _ = venv.step(np.array([venv.action_space.sample() for _ in range(2)]))
        dones += int(done.sum())
    assert dones > 0
    assert all(f["actuator_strength"] == 0.5 for f in venv.get_attr("causal_factors"))


def test_randomize_is_reproducible_by_seed_and_stays_in_range():
    def draws(seed: int) -> list[float]:
        env = gym.make("GalilAI/Hopper-v0", randomize={"mass": (0.2, 2.0), "friction": (0.5, 1.5)})
        out = [env.reset(seed=seed)[1]["causal_factors"]["mass"]]
        out += [env.reset()[1]["causal_factors"]["mass"] for _ in range(5)]
        return out
    a, b, c = draws(3), draws(3), draws(4)
    assert a == b and a != c
    assert len(set(a)) == len(a) and all(0.2 <= m <= 2.0 for m in a)


def test_randomize_cannot_be_overridden_by_do():
    env = gym.make("GalilAI/Hopper-v0", randomize={"mass": (0.5, 1.5)})
    env.reset(seed=0)
    with pytest.raises(ValueError, match="randomized"):
        env.reset(options={"do": {"mass": 1.0}})


BAD_OPTIONS = [
    ({"do": {"massss": 1.0}}, "valid factors"),
    ({"do": {"gravity": 5.0}}, "bounds"),
    ({"do": {"mass": 100.0}}, "bounds"),
    ({"do": {"mass": float("nan")}}, "finite"),
    ({"do": {"wind": float("inf")}}, "finite"),
    ({"do": {"mass": "heavy"}}, "real number"),
    ({"do": {"mass": None}}, "real number"),
    ({"do": {"mass": True}}, "real number"),
    ({"do": {"mass": [1.0]}}, "real number"),
    ({"do": [("mass", 1.0)]}, "mapping"),
    ({"do": {"gravity": -5.0, "mass": -1.0}}, "bounds"),  # a valid part must not be applied either
    ({"intervene": {"mass": 1.0}}, "unknown reset option"),
    ({"undo": "yes"}, "undo"),
    ("do", "options must be a dict"),
]


@pytest.mark.parametrize("options,message", BAD_OPTIONS)
def test_bad_reset_input_raises_and_changes_nothing(options, message):
    env = gym.make("GalilAI/Hopper-v0", do={"friction": 0.7})
    env.reset(seed=0)
    env.step(env.action_space.sample())
    before, factors = sim_snapshot(env), env.unwrapped.causal_factors
    with pytest.raises(ValueError, match=message):
        env.reset(options=options)
    after = sim_snapshot(env)
    assert env.unwrapped.causal_factors == factors
    for key in before:
        np.testing.assert_array_equal(after[key], before[key], err_msg=key)
    _, info = env.reset()  # still usable, still with the sticky factor
    assert info["causal_factors"]["friction"] == pytest.approx(0.7)


@pytest.mark.parametrize("kwargs,message", [
    ({"do": {"mass": 0.0}}, "bounds"),
    ({"do": {"shape": 1.0}}, "valid factors"),
    ({"randomize": {"mass": (2.0, 0.2)}}, "above high"),
    ({"randomize": {"mass": (0.2, 9.0)}}, "bounds"),
    ({"randomize": {"mass": 1.0}}, "pair"),
    ({"randomize": {"mass": (0.5, 1.5)}, "do": {"mass": 1.0}}, "randomized"),
])
def test_bad_construction_input_raises(kwargs, message):
    with pytest.raises(ValueError, match=message):
        gym.make("GalilAI/Hopper-v0", **kwargs)


@pytest.mark.parametrize("clone", [copy.deepcopy, lambda e: pickle.loads(pickle.dumps(e))], ids=["deepcopy", "pickle"])
def test_copies_keep_factors_and_episode(clone):
    env = gym.make("GalilAI/HalfCheetah-v0", randomize={"friction": (0.5, 1.5)})
    env.reset(seed=5, options={"do": {"gravity": -15.0, "wind": 4.0}})
    env.action_space.seed(0)
    for _ in range(10):
        env.step(env.action_space.sample())
    twin = clone(env)
    assert twin.unwrapped.causal_factors == env.unwrapped.causal_factors
    assert twin.unwrapped.model.opt.gravity[2] == -15.0
    a = env.action_space.sample()
    np.testing.assert_array_equal(env.step(a)[0], twin.step(a)[0])
    # the randomize generator continues identically too
    assert env.reset()[1]["causal_factors"] == twin.reset()[1]["causal_factors"]


def test_factor_specs_are_public_and_complete():
    specs = galilai_envs.CausalHopperEnv.factor_specs
    assert list(specs) == ["mass", "friction", "gravity", "gravity_x", "wind", "damping", "actuator_strength"]
    for s in specs.values():
        assert s.low <= s.nominal <= s.high and s.unit and s.description
    # wide enough for the paper's sweeps
    assert specs["mass"].low <= 0.2 and specs["mass"].high >= 2.0
    assert specs["gravity"].low <= -19.6 and specs["gravity"].high >= -2.0
    assert specs["gravity_x"].high >= 19.6 and specs["wind"].low <= -19.6
