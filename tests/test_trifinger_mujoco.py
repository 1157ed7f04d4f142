"""TriFinger on MuJoCo (``engine="mujoco"``): one factor table with pybullet, each factor's effect,
the intervention API, copies, and experiments through ``mujoco.rollout`` with the sensor hold."""

from __future__ import annotations

import copy
import importlib.util
import pickle
import subprocess
import sys

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import galilai_envs  # noqa: F401
from galilai_envs.factors import env_factor_specs
from galilai_envs.perception import held_steps
from galilai_envs.trifinger_engines import ENGINES, make_trifinger_push
from galilai_envs.trifinger_factors import TRIFINGER_FACTORS

# Located, never imported: importing it pulls in pinocchio, which no env may do.
if importlib.util.find_spec("robot_properties_fingers") is None:
    pytest.skip("the manipulation extra is not installed", allow_module_level=True)
HAVE_PYBULLET = importlib.util.find_spec("pybullet") is not None
needs_pybullet = pytest.mark.skipif(not HAVE_PYBULLET, reason="pybullet is not installed")

TRI = "GalilAI/TriFingerPush-v0"
pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")
#: A value of each factor well away from its nominal one.
SHIFTED = {"block_mass": 1.2, "block_size": 0.09, "block_friction": 0.6, "damping": 1.5,
           "perception_frequency": 0.5, "gravity": -20.0}


def make(**kwargs):
    return gym.make(TRI, engine="mujoco", **kwargs).unwrapped


def put_cube(env, xyz, vel=(0.0, 0.0, 0.0)) -> None:
    c, v = env._writer.cube_qpos, env._writer.cube_dof
    env.data.qpos[c : c + 7] = (*xyz, 1.0, 0.0, 0.0, 0.0)
    env.data.qvel[v : v + 6] = (*vel, 0.0, 0.0, 0.0)
    mujoco.mj_forward(env.model, env.data)


def actions(n: int, seed: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (n, 9)).astype(np.float32)


def trajectory(env, seed: int = 3, n: int = 25) -> np.ndarray:
    env.reset(seed=seed)
    return np.array([env.step(a)[0] for a in actions(n)])


def snapshot(env) -> dict[str, object]:
    m, d = env.model, env.data
    state = np.empty(mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_INTEGRATION))
    mujoco.mj_getState(m, d, state, mujoco.mjtState.mjSTATE_INTEGRATION)
    return {"state": state.tobytes(), "fields": [getattr(m, f).tobytes() for f in
            ("body_mass", "body_inertia", "geom_size", "geom_rbound", "geom_aabb", "geom_friction",
             "geom_condim", "dof_damping", "key_qpos")] + [m.opt.gravity.tobytes()],
            "env": (env._perception_frequency, env._phase, env._held.tobytes()),
            "rng": str(env.np_random.bit_generator.state)}


# -- the engine choice and one specification for both engines -----------------------------------------

def test_engine_choice_and_checkers():
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env
    env = make()
    assert type(env).__name__ == "CausalTriFingerPushMujocoEnv" and isinstance(env, gym.Env)
    check_env(env, skip_render_check=True)
    sb3_check_env(gym.make(TRI, engine="mujoco"), warn=False)
    with pytest.raises(ValueError, match="engine must be one of"):
        gym.make(TRI, engine="bullet")
    assert ENGINES[0] == "pybullet"  # the default stays the paper-faithful engine


def test_both_engines_share_one_factor_table_task_and_spaces():
    from galilai_envs.trifinger_mujoco import CausalTriFingerPushMujocoEnv
    assert CausalTriFingerPushMujocoEnv.factor_specs is TRIFINGER_FACTORS
    assert make_trifinger_push.factor_specs is TRIFINGER_FACTORS and env_factor_specs(TRI) is TRIFINGER_FACTORS
    env = make()
    assert env.dt == pytest.approx(0.04) and env.frame_skip == 10 and env.model.opt.timestep == pytest.approx(0.004)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (9,), np.float32)
    assert env.observation_space == gym.spaces.Box(-np.inf, np.inf, (31,), np.float64)
    assert env.experiment_hold == 33 and gym.spec(TRI).max_episode_steps == 250
    np.testing.assert_allclose(env.model.actuator_gear[:, 0], 0.36)
    if HAVE_PYBULLET:
        from galilai_envs.trifinger import CausalTriFingerPushEnv
        bullet = gym.make(TRI).unwrapped
        assert CausalTriFingerPushEnv.factor_specs is TRIFINGER_FACTORS
        assert (bullet.action_space, bullet.observation_space, bullet.dt) == (env.action_space, env.observation_space, env.dt)
        np.testing.assert_allclose(bullet.joint_lower, env.joint_lower)
        np.testing.assert_allclose(bullet.joint_upper, env.joint_upper)
        bullet.close()


@pytest.mark.parametrize("engine", [pytest.param("pybullet", marks=needs_pybullet), "mujoco"])
def test_each_engine_reads_back_every_factor_of_the_table(engine):
    # an engine that forgot a factor, or wrote one the table lacks, fails here
    env = gym.make(TRI, engine=engine)
    _, info = env.reset(seed=0, options={"do": SHIFTED})
    assert list(info["causal_factors"]) == list(TRIFINGER_FACTORS) or set(info["causal_factors"]) == set(TRIFINGER_FACTORS)
    assert info["causal_factors"] == pytest.approx(SHIFTED)
    _, info = env.reset(options={"undo": True})
    assert info["causal_factors"] == pytest.approx({s.name: s.nominal for s in TRIFINGER_FACTORS.values()})
    env.close()


@needs_pybullet
def test_both_engines_draw_the_same_starting_states():
    for seed in (0, 5):
        mj, _ = make().reset(seed=seed)
        pb_env = gym.make(TRI).unwrapped
        bullet, _ = pb_env.reset(seed=seed)
        pb_env.close()
        np.testing.assert_allclose(mj[:21], bullet[:21], atol=1e-9)  # joints, cube position
        # the same rotation (q and -q)
        assert abs(abs(float(np.dot(mj[21:25], bullet[21:25]))) - 1.0) < 1e-9


# -- each factor changes the MuJoCo build's dynamics, in the expected direction -------------------------

def sweep(do: dict) -> np.ndarray:
    """Lower finger 0 beside the cube, then sweep it sideways into it; the observations."""
    env = make(do=do, reset_noise_scale=0.0)
    env.reset(seed=0)
    put_cube(env, (-0.06, 0.01, env.causal_factors["block_size"] / 2))
    lower = np.array([0, -0.5, 1] + [0, -1, -1] * 2, np.float32)  # fingers 120 and 240 lifted away
    across = np.array([1, -0.5, 1] + [0, -1, -1] * 2, np.float32)
    return np.array([env.step(lower)[0] for _ in range(20)] + [env.step(across)[0] for _ in range(40)])


@pytest.mark.parametrize("factor", list(TRIFINGER_FACTORS))
def test_every_factor_changes_what_the_same_push_does(factor):
    nominal, shifted = sweep({}), sweep({factor: SHIFTED[factor]})
    assert np.abs(shifted[:, 18:21] - nominal[:, 18:21]).max() > 5e-3, f"{factor} does not change the cube's path"
    if factor != "block_mass":  # the fingers barely feel the cube's mass
        assert np.abs(shifted[:, :9] - nominal[:, :9]).max() > 1e-2, f"{factor} does not change the fingers' path"


def test_heavier_block_moves_less_under_the_same_push():
    def pushed(mass: float) -> float:
        env = make(do={"block_mass": mass, "block_friction": 0.0})
        env.reset(seed=0)
        put_cube(env, (0.0, 0.0, env.causal_factors["block_size"] / 2))
        env.data.xfrc_applied[env._writer.body, 1] = 1.0  # 1 N along +y for 0.2 s, between two fingers
        for _ in range(5):
            obs, *_ = env.step(np.zeros(9, np.float32))
        return float(obs[19])
    light, nominal, heavy = pushed(0.2), pushed(0.5), pushed(1.5)
    assert light > 2 * nominal > 4 * heavy > 0  # a = F / m


def test_lower_friction_slides_further():
    def slide(friction: float) -> float:
        env = make(do={"block_friction": friction})
        env.reset(seed=0)
        put_cube(env, (0.0, 0.0, env.causal_factors["block_size"] / 2), vel=(0.0, 0.5, 0.0))
        for _ in range(8):
            obs, *_ = env.step(np.zeros(9, np.float32))
        return float(obs[19])
    assert slide(0.05) > slide(0.1) + 0.01 and slide(0.1) > slide(0.8) + 0.03


@pytest.mark.parametrize("friction", [0.0, 1e-4, 1e-3])
def test_a_pushed_cube_stays_on_the_table_down_to_zero_friction(friction):
    for mass in (0.05, 0.5, 2.0):  # MuJoCo's friction cone degenerates near 0: the cube would fly off
        env = make(do={"block_mass": mass, "block_friction": friction})
        env.reset(seed=0)
        put_cube(env, (0.0, 0.0, env.causal_factors["block_size"] / 2))
        env.data.xfrc_applied[env._writer.body, 1] = 0.2
        heights = [env.step(np.zeros(9, np.float32))[0][20] for _ in range(15)]
        assert max(heights) < 0.0325 + 2e-3 and min(heights) > 0.0325 - 2e-3


def test_bigger_block_rests_higher_and_is_bigger_in_collisions():
    for size in (0.04, 0.065, 0.09):
        env = make(do={"block_size": size})
        env.reset(seed=0)
        put_cube(env, (0.0, 0.0, size / 2))
        for _ in range(5):
            obs, *_ = env.step(np.zeros(9, np.float32))
        assert obs[20] == pytest.approx(size / 2, abs=1.5e-3)
        geom = np.array([-1], np.int32)  # a ray down, 4 cm beside the centre, hits it only if larger
        mujoco.mj_ray(env.model, env.data, np.array([obs[18] + 0.04, obs[19], 0.1]), np.array([0, 0, -1.0]),
                      None, 1, -1, geom)
        assert (geom[0] == env._writer.geom) == (size > 0.08)


def test_more_damping_slows_the_fingers():
    def speed(damping: float) -> float:
        env = make(do={"damping": damping, "gravity": 0.0})
        env.reset(seed=0)
        obs = [env.step(np.full(9, 0.3, np.float32))[0] for _ in range(5)]
        return float(np.abs(obs[-1][9:18]).mean())
    assert speed(0.1) > 1.5 * speed(0.5) > 2.0 * speed(1.5) > 0


def test_perception_frequency_holds_observations():
    def run(frequency: float) -> np.ndarray:
        env = make(do={"perception_frequency": frequency})
        return np.array([env.reset(seed=0)[0]] + [env.step(a)[0] for a in actions(12)])
    full, half, third = run(1.0), run(0.5), run(1 / 3)
    for rate, held in ((0.5, half), (1 / 3, third)):
        np.testing.assert_array_equal(held, full[np.concatenate([[0], held_steps(rate, 12)])])
    assert all(not np.array_equal(full[t], full[t - 1]) for t in range(1, 13))


def test_stronger_gravity_falls_faster():
    def fall_steps(gravity: float) -> int:
        env = make(do={"gravity": gravity})
        env.reset(seed=0)
        put_cube(env, (-0.02, 0.17, 0.2))  # in the gap between two fingers, below the holder
        for t in range(1, 60):
            obs, *_ = env.step(np.zeros(9, np.float32))
            if obs[20] < 0.05:
                return t
        return 60
    assert fall_steps(-19.6) < fall_steps(-9.81) < fall_steps(-2.0) < 60


def test_model_fields_read_back_the_values_set_and_writes_never_compound():
    env = make()
    nominal = snapshot(env)["fields"]
    _, info = env.reset(options={"do": SHIFTED})
    m, w = env.model, env._writer
    assert m.body_mass[w.body] == 1.2 and m.geom_friction[w.geom, 0] == 0.6 and m.opt.gravity[2] == -20.0
    np.testing.assert_allclose(m.body_inertia[w.body], [1.2 * 0.09 ** 2 / 6] * 3)  # a solid cube
    np.testing.assert_allclose(m.geom_size[w.geom], [0.045] * 3)
    np.testing.assert_allclose(m.dof_damping[w.finger_dofs], 1.5)
    assert env.data.qpos[w.cube_qpos + 2] == pytest.approx(0.045)  # starts resting at its new size
    assert m.key_qpos[w.key, w.cube_qpos + 2] == pytest.approx(0.045)  # and so do experiments
    assert info["causal_factors"] == pytest.approx(SHIFTED)
    env.reset(options={"do": {"block_mass": 0.3}})
    env.reset(options={"undo": True})
    assert snapshot(env)["fields"] == nominal


# -- the intervention API, seeding and copies -----------------------------------------------------------

@pytest.mark.parametrize("options,message", [
    ({"do": {"block_mas": 1.0}}, "valid factors"), ({"do": {"block_size": 0.5}}, "bounds"),
    ({"do": {"block_mass": float("nan")}}, "finite"), ({"do": {"block_mass": True}}, "real number"),
    ({"do": {"gravity": -5.0, "block_size": 0.001}}, "bounds"), ({"intervene": {}}, "unknown reset option"),
    ({"undo": 1}, "undo"), ("do", "options must be a dict"),
])
def test_bad_reset_input_raises_and_changes_nothing(options, message):
    env = gym.make(TRI, engine="mujoco", do={"block_friction": 0.3})
    env.reset(seed=0)
    env.step(env.action_space.sample())
    before, factors = snapshot(env.unwrapped), env.unwrapped.causal_factors
    with pytest.raises(ValueError, match=message):
        env.reset(options=options)
    assert snapshot(env.unwrapped) == before and env.unwrapped.causal_factors == factors
    assert env.reset()[1]["causal_factors"]["block_friction"] == pytest.approx(0.3)


@pytest.mark.parametrize("kwargs,message", [
    ({"do": {"block_mass": 0.0}}, "bounds"), ({"randomize": {"block_size": (0.09, 0.05)}}, "above high"),
    ({"action_repeat": 0}, "action_repeat"), ({"reset_noise_scale": 1.0}, "reset_noise_scale"),
    ({"render_mode": "ansi"}, "render_mode"),
])
def test_bad_construction_input_raises(kwargs, message):
    with pytest.raises(ValueError, match=message):
        make(**kwargs)


def test_non_finite_action_raises_and_leaves_the_env_as_it_was():
    env = make()
    env.reset(seed=0)
    before = snapshot(env)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full(9, np.nan, np.float32))
    assert snapshot(env) == before


def test_reset_seed_reproduces_and_randomize_draws_by_seed():
    env = make(randomize={"block_size": (0.05, 0.09)})
    first = trajectory(env, seed=3)
    trajectory(env, seed=5)
    np.testing.assert_array_equal(trajectory(env, seed=3), first)
    draws = [env.reset(seed=s)[1]["causal_factors"]["block_size"] for s in (1, 1, 2)]
    assert draws[0] == draws[1] != draws[2] and all(0.05 <= d <= 0.09 for d in draws)


def test_mid_episode_resize_keeps_the_cube_resting():
    env = make()
    env.reset(seed=0)
    for a in actions(3):
        env.step(a * 0)
    z = env.data.qpos[env._writer.cube_qpos + 2]
    env.intervene({"block_size": 0.09})
    assert env.data.qpos[env._writer.cube_qpos + 2] == pytest.approx(z + (0.09 - 0.065) / 2)
    assert env.step(np.zeros(9, np.float32))[4]["intervention"] == {"block_size": 0.09}


@pytest.mark.parametrize("clone", [copy.deepcopy, lambda e: pickle.loads(pickle.dumps(e)),
                                   lambda e: e.unwrapped.clone()], ids=["deepcopy", "pickle", "clone"])
def test_copies_keep_factors_and_episode(clone):
    env = gym.make(TRI, engine="mujoco", randomize={"block_size": (0.05, 0.09)})
    env.reset(seed=11, options={"do": {"block_mass": 0.3, "perception_frequency": 0.5, "gravity": -15.0}})
    acts = actions(30, 2)
    for a in acts[:15]:
        env.step(a)
    twin = clone(env)
    assert twin.unwrapped.causal_factors == env.unwrapped.causal_factors
    assert twin.unwrapped._read_factors() == env.unwrapped._read_factors()
    for a in acts[15:]:
        np.testing.assert_array_equal(env.step(a)[0], twin.step(a)[0])
    assert env.reset()[1]["causal_factors"] == twin.reset()[1]["causal_factors"]


# -- experiments: mujoco.rollout, the sensor hold ------------------------------------------------------

def test_experiments_run_through_mujoco_rollout_as_the_env_steps():
    from galilai_detect.backends import MujocoBackend, backend_for
    envs = [make(do={"damping": 0.2}), make(do={"block_mass": 1.5, "perception_frequency": 1 / 3})]
    assert all(backend_for(e) is MujocoBackend for e in envs)
    acts = actions(18, 4).reshape(2, 9, 9)
    with MujocoBackend([MujocoBackend.copy_env(e) for e in envs], n_workers=2) as backend:
        traj = backend.rollout(acts)
    assert traj.valid.all() and traj.obs.shape == (2, 2, 9, 31)
    for e, env in enumerate(envs):  # stepping the env itself from the experiments' start state
        for p in range(2):
            mujoco.mj_resetDataKeyframe(env.model, env.data, env._writer.key)
            mujoco.mj_forward(env.model, env.data)
            env._phase = 0.0
            state = [np.concatenate([env.data.qpos, env.data.qvel])]
            for t, a in enumerate(acts[p]):
                env.step(a)
                fresh = held_steps(env.sensor_rate, t + 1)[-1] == t + 1
                state.append(np.concatenate([env.data.qpos, env.data.qvel]) if fresh else state[-1])
            np.testing.assert_allclose(traj.obs[p, e], np.array(state[1:]), atol=1e-9)
            np.testing.assert_array_equal(traj.initial[p, e], state[0])
    held = traj.obs[:, 1]
    np.testing.assert_array_equal(held[:, 0], held[:, 1])  # 1/3: refreshed at steps 3, 6, 9 only
    assert not np.array_equal(held[:, 2], held[:, 1])


def test_saved_copies_keep_the_sensor_rate(tmp_path):
    from galilai_detect.backends import MujocoBackend
    copies = [MujocoBackend.copy_env(make(do={"perception_frequency": 0.25}))]
    assert copies[0].sensor_rate == 0.25
    for name, data in MujocoBackend.dump_copies(copies).items():
        (tmp_path / name).write_bytes(data)
    assert MujocoBackend.load_copies(tmp_path, 1)[0].sensor_rate == 0.25


# -- dependencies ----------------------------------------------------------------------------------------

def test_the_mujoco_engine_needs_no_pybullet():
    code = ("import sys, importlib.machinery as m, gymnasium as gym, galilai_envs\n"
            "class Hide(m.PathFinder):\n"
            "    @classmethod\n"
            "    def find_spec(cls, name, path=None, target=None):\n"
            "        return None if name.split('.')[0] == 'pybullet' else m.PathFinder.find_spec(name, path, target)\n"
            "sys.meta_path = [Hide if f is m.PathFinder else f for f in sys.meta_path]\n"
            "env = gym.make('GalilAI/TriFingerPush-v0', engine='mujoco')\n"
            "env.reset(seed=0)\n"
            "print(sorted(k for k in ('pybullet', 'robot_properties_fingers', 'pinocchio') if k in sys.modules))\n")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"
