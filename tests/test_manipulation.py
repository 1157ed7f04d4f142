"""The manipulation envs: checkers, base-env equivalence, every factor's physical effect, the intervention API."""

from __future__ import annotations

import copy
import pickle
import subprocess
import sys
import warnings

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env

import galilai_envs

pb = pytest.importorskip("pybullet", reason="the manipulation extra is not installed")
pytest.importorskip("gymnasium_robotics", reason="the manipulation extra is not installed")

from gymnasium_robotics.envs.fetch.push import MujocoFetchPushEnv  # noqa: E402
from gymnasium_robotics.utils import mujoco_utils  # noqa: E402

from galilai_envs.fetch import FetchMujoco4CompatMixin, JointTypeSafeUtils  # noqa: E402

TRI, FETCH = "GalilAI/TriFingerPush-v0", "GalilAI/FetchPush-v0"
IDS = [TRI, FETCH]

# gymnasium-robotics warns about Adroit envs on import and Gymnasium about unbounded boxes.
pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def make(env_id: str, **kwargs) -> gym.Env:
    return gym.make(env_id, **kwargs).unwrapped


def actions(n: int, dim: int, seed: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (n, dim)).astype(np.float32)


# -- TriFinger helpers --------------------------------------------------------------------------------

def cube_state(env) -> tuple[np.ndarray, np.ndarray]:
    pos, orn = pb.getBasePositionAndOrientation(env._cube, physicsClientId=env.client_id)
    return np.array(pos), np.array(orn)


def put_cube(env, xyz, vel=(0.0, 0.0, 0.0)) -> None:
    pb.resetBasePositionAndOrientation(env._cube, xyz, [0, 0, 0, 1], physicsClientId=env.client_id)
    pb.resetBaseVelocity(env._cube, vel, [0, 0, 0], physicsClientId=env.client_id)


def tri_sweep(do: dict) -> float:
    """Lower finger 0 beside the cube, then sweep it sideways into it; how far the cube goes (m)."""
    env = make(TRI, do=do, reset_noise_scale=0.0)
    env.reset(seed=0)
    start = np.array([-0.06, 0.01])
    put_cube(env, [*start, env.causal_factors["block_size"] / 2])
    lower = np.array([0, -0.5, 1] + [0, -1, -1] * 2, np.float32)  # fingers 120 and 240 lifted away
    sweep = np.array([1, -0.5, 1] + [0, -1, -1] * 2, np.float32)
    for _ in range(20):
        env.step(lower)
    for _ in range(40):
        obs, *_ = env.step(sweep)
    return float(np.linalg.norm(obs[18:20] - start))


def tri_snapshot(env) -> dict[str, object]:
    """Everything a rejected intervention must leave untouched."""
    cid = env.client_id
    return {"joints": [s[:2] for s in pb.getJointStates(env._robot, env._joints, physicsClientId=cid)],
            "cube": (env._cube, *pb.getBasePositionAndOrientation(env._cube, physicsClientId=cid),
                     *pb.getBaseVelocity(env._cube, physicsClientId=cid)),
            "dynamics": pb.getDynamicsInfo(env._cube, -1, physicsClientId=cid)[:3],
            "shape": pb.getCollisionShapeData(env._cube, -1, physicsClientId=cid),
            "gravity": pb.getPhysicsEngineParameters(physicsClientId=cid)["gravityAccelerationZ"],
            "env": (env._damping, env._perception_frequency, env._phase, env._held.tobytes()),
            "rng": str(env.np_random.bit_generator.state)}


# -- FetchPush helpers ---------------------------------------------------------------------------------

class FetchPushCompat(FetchMujoco4CompatMixin, MujocoFetchPushEnv):
    """gymnasium-robotics' FetchPush with nothing but the mujoco 4 fix: the base env on mujoco 4."""


def fetch_base(**kwargs) -> gym.Env:
    """``FetchPush-v4`` itself where it builds (mujoco 3), else the same class with only the fix."""
    gym.register_envs(__import__("gymnasium_robotics"))
    try:
        return gym.make("FetchPush-v4", **kwargs)
    except AssertionError:  # gymnasium-robotics 1.4.2's joint-type check on mujoco 4
        return gym.wrappers.TimeLimit(FetchPushCompat(**kwargs), 50)


def fetch(do: dict | None = None, seed: int = 0):
    env = make(FETCH, do=do or {})
    env.reset(seed=seed)
    return env


def put_block(env, xy, z=None, vel=None) -> None:
    qpos = env._utils.get_joint_qpos(env.model, env.data, "object0:joint")
    qpos[:2] = xy
    if z is not None:
        qpos[2] = z
    env._utils.set_joint_qpos(env.model, env.data, "object0:joint", qpos)
    if vel is not None:
        env._utils.set_joint_qvel(env.model, env.data, "object0:joint", vel)
    mujoco.mj_forward(env.model, env.data)


def fetch_snapshot(env) -> dict[str, np.ndarray]:
    m, d = env.model, env.data
    state = np.empty(mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_INTEGRATION))
    mujoco.mj_getState(m, d, state, mujoco.mjtState.mjSTATE_INTEGRATION)
    return {"state": state, "body_mass": m.body_mass.copy(), "body_inertia": m.body_inertia.copy(),
            "geom_size": m.geom_size.copy(), "geom_friction": m.geom_friction.copy(),
            "dof_damping": m.dof_damping.copy(), "gravity": m.opt.gravity.copy(), "eq_data": m.eq_data.copy(),
            "initial_qpos": np.array(env.initial_qpos), "height_offset": np.array(env.height_offset),
            "goal": np.array(env.goal), "rng": np.array(str(env.np_random.bit_generator.state))}


# -- ecosystem checkers ---------------------------------------------------------------------------------

@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_check_env(env_id):
    env = make(env_id)
    gym_check_env(env, skip_render_check=True)
    env.close()


def test_sb3_check_env_trifinger():
    from stable_baselines3.common.env_checker import check_env
    check_env(gym.make(TRI), warn=False)


def test_sb3_check_env_fetch_goal_env():
    # A goal env: SB3 checks compute_reward against step's reward; wrappers do not forward it.
    from stable_baselines3.common.env_checker import check_env
    check_env(make(FETCH), warn=False)


def test_sb3_make_vec_env_and_set_options():
    from stable_baselines3.common.env_util import make_vec_env
    venv = make_vec_env(TRI, n_envs=2, seed=0)
    venv.set_options({"do": {"block_mass": 0.9}})
    venv.reset()
    for _ in range(3):
        venv.step(np.array([venv.action_space.sample() for _ in range(2)]))
    assert all(f["block_mass"] == 0.9 for f in venv.get_attr("causal_factors"))
    venv.close()


def test_render_rgb_array():
    env = make(TRI, render_mode="rgb_array", width=64, height=48)
    env.reset(seed=0)
    image = env.render()
    assert image.shape == (48, 64, 3) and image.dtype == np.uint8 and image.std() > 0
    assert make(TRI).render() is None
    env.close()


# -- FetchPush: the base env, exactly, on mujoco 3 and 4 ---------------------------------------------

@pytest.mark.parametrize("reward_type", ["sparse", "dense"])
def test_fetch_no_intervention_equals_base(reward_type):
    ours, base = gym.make(FETCH, reward_type=reward_type), fetch_base(reward_type=reward_type)
    o1, info = ours.reset(seed=7)
    o2, _ = base.reset(seed=7)
    assert info["causal_factors"] == {s.name: s.nominal for s in ours.unwrapped.factor_specs.values()}
    for t, a in enumerate(actions(120, 4, seed=7)):
        for key in o1:
            np.testing.assert_array_equal(o1[key], o2[key], err_msg=f"{key} differs at step {t}")
        o1, r1, te1, tr1, _ = ours.step(a)
        o2, r2, te2, tr2, _ = base.step(a)
        assert (r1, te1, tr1) == (r2, te2, tr2), f"reward/flags differ at step {t}"
        assert type(r1) is float and type(te1) is bool
        if te1 or tr1:
            o1, _ = ours.reset()
            o2, _ = base.reset()


def test_fetch_v4_fails_on_mujoco_4_and_our_utils_agree_with_its_own():
    gym.register_envs(__import__("gymnasium_robotics"))
    if int(mujoco.__version__.split(".")[0]) >= 4:
        with pytest.raises(AssertionError):  # the reason for FetchMujoco4CompatMixin
            gym.make("FetchPush-v4")
    env = make(FETCH)
    env.reset(seed=3)
    env.step(env.action_space.sample())
    utils, m, d = JointTypeSafeUtils(mujoco_utils), env.model, env.data
    assert utils.get_site_xpos is mujoco_utils.get_site_xpos  # everything else is the module's own
    for j in range(m.njnt):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j)
        qpos, qvel = utils.get_joint_qpos(m, d, name), utils.get_joint_qvel(m, d, name)
        if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:  # the module's own code works for free joints
            np.testing.assert_array_equal(qpos, mujoco_utils.get_joint_qpos(m, d, name))
            np.testing.assert_array_equal(qvel, mujoco_utils.get_joint_qvel(m, d, name))
        else:
            assert qpos.tolist() == [d.qpos[m.jnt_qposadr[j]]] and qvel.tolist() == [d.qvel[m.jnt_dofadr[j]]]
    # the gymnasium_robotics module itself is untouched
    assert env._utils._module is mujoco_utils and not isinstance(mujoco_utils, JointTypeSafeUtils)
    with pytest.raises(ValueError, match="not part of the model"):
        utils.get_joint_qpos(m, d, "no_such_joint")


# -- TriFinger: one client per env, seeding, copies --------------------------------------------------

def tri_trajectory(env, seed: int, n: int = 40, action_seed: int = 1) -> np.ndarray:
    env.reset(seed=seed)
    return np.array([env.step(a)[0] for a in actions(n, 9, action_seed)])


def test_trifinger_reset_seed_reproduces_the_episode_whatever_ran_before():
    fresh = tri_trajectory(make(TRI), seed=3)
    env = make(TRI)
    tri_trajectory(env, seed=5, action_seed=7)
    env.reset(options={"do": {"block_size": 0.09}})
    env.reset(seed=3, options={"undo": True})
    for _ in range(3):  # the cube rests where seed 3 puts it: bullet caches those contacts
        env.step(np.zeros(9, np.float32))
    np.testing.assert_array_equal(tri_trajectory(env, seed=3), fresh)  # the reset must drop them
    assert not np.array_equal(tri_trajectory(make(TRI), seed=4), fresh)


def test_trifinger_scene_rebuild_changes_nothing(monkeypatch):
    import galilai_envs.trifinger as trifinger
    fresh = tri_trajectory(make(TRI, do={"block_size": 0.08}), seed=3)
    monkeypatch.setattr(trifinger, "SCENE_REBUILD_PERIOD", 4)  # rebuild every few resets
    env = make(TRI, do={"block_size": 0.08})
    for seed in range(5):
        tri_trajectory(env, seed=seed, n=3)
    assert env._cube_serial < 4 and env._read_factors()["block_size"] == pytest.approx(0.08)
    np.testing.assert_array_equal(tri_trajectory(env, seed=3), fresh)
    twin = copy.deepcopy(env)
    for a in actions(10, 9, 5):
        np.testing.assert_array_equal(env.step(a)[0], twin.step(a)[0])


def test_several_trifinger_envs_do_not_interfere():
    alone = tri_trajectory(make(TRI), seed=3)
    a, b = make(TRI), make(TRI, do={"gravity": -25.0, "block_size": 0.09})
    assert a.client_id != b.client_id
    a.reset(seed=3)
    b.reset(seed=9)
    together = []
    for act in actions(40, 9, 1):
        together.append(a.step(act)[0])
        b.step(-act)
    np.testing.assert_array_equal(np.array(together), alone)
    assert a.causal_factors["gravity"] == -9.81 and a._read_factors()["gravity"] == -9.81


def test_close_releases_the_client():
    env = gym.make(TRI)
    env.reset(seed=0)
    cid = env.unwrapped.client_id
    assert pb.isConnected(cid)
    env.close()
    assert not pb.isConnected(cid) and env.unwrapped.client_id == -1
    env.close()  # idempotent
    for _ in range(3):  # clients are reused, not leaked
        other = make(TRI)
        other.close()
    assert not pb.isConnected(cid)


@pytest.mark.parametrize("clone", [copy.deepcopy, lambda e: pickle.loads(pickle.dumps(e)),
                                   lambda e: e.unwrapped.clone()], ids=["deepcopy", "pickle", "clone"])
def test_trifinger_copies_keep_factors_and_episode(clone):
    env = gym.make(TRI, randomize={"block_size": (0.05, 0.09)})
    for seed in range(3):  # several cube rebuilds before the copy
        env.reset(seed=seed)
    env.reset(seed=11, options={"do": {"block_mass": 0.3, "perception_frequency": 0.5, "gravity": -15.0}})
    acts = actions(40, 9, 2)
    for a in acts[:15]:
        env.step(a)
    twin = clone(env)
    assert twin.unwrapped.client_id != env.unwrapped.client_id
    assert twin.unwrapped.causal_factors == env.unwrapped.causal_factors
    assert twin.unwrapped._read_factors() == env.unwrapped._read_factors()
    for a in acts[15:]:  # bullet's contacts are copied too: the episode continues bit for bit
        np.testing.assert_array_equal(env.step(a)[0], twin.step(a)[0])
    assert env.reset()[1]["causal_factors"] == twin.reset()[1]["causal_factors"]  # same generator
    twin.close()
    assert pb.isConnected(env.unwrapped.client_id)


@pytest.mark.parametrize("clone", [copy.deepcopy, lambda e: pickle.loads(pickle.dumps(e))], ids=["deepcopy", "pickle"])
def test_fetch_copies_keep_factors_and_episode(clone):
    env = gym.make(FETCH, randomize={"block_friction": (0.5, 1.5)})
    env.reset(seed=5, options={"do": {"block_size": 0.07, "gravity": -15.0}})
    for a in actions(10, 4):
        env.step(a)
    twin = clone(env)
    assert twin.unwrapped.causal_factors == env.unwrapped.causal_factors
    assert twin.unwrapped.model.opt.gravity[2] == -15.0
    np.testing.assert_array_equal(twin.unwrapped.goal, env.unwrapped.goal)
    for a in actions(10, 4, seed=2):
        o1, o2 = env.step(a)[0], twin.step(a)[0]
        for key in o1:
            np.testing.assert_array_equal(o1[key], o2[key])
    assert env.reset()[1]["causal_factors"] == twin.reset()[1]["causal_factors"]


# -- each factor changes the dynamics in the physically expected direction ----------------------------

def test_trifinger_heavier_block_moves_less_under_the_same_push():
    light, nominal, heavy = tri_sweep({"block_mass": 0.1}), tri_sweep({}), tri_sweep({"block_mass": 0.9})
    assert light > nominal + 0.02 and nominal > heavy + 0.02 and heavy < 0.05


def test_trifinger_lower_friction_slides_further():
    def slide(friction: float) -> float:
        env = make(TRI, do={"block_friction": friction})
        env.reset(seed=0)
        put_cube(env, [0, 0, env.causal_factors["block_size"] / 2], vel=(0.0, 0.5, 0.0))  # between two fingers
        for _ in range(8):
            obs, *_ = env.step(np.zeros(9, np.float32))
        return float(obs[19])
    assert slide(0.05) > slide(0.1) + 0.01 and slide(0.1) > slide(0.8) + 0.03
    assert tri_sweep({"block_friction": 0.05}) > tri_sweep({"block_friction": 0.3}) + 0.03


def test_trifinger_bigger_block_rests_higher_and_is_bigger_in_collisions():
    def probe(size: float) -> tuple[float, bool, float]:
        env = make(TRI, do={"block_size": size})
        env.reset(seed=0)
        put_cube(env, [0.0, 0.0, size / 2])  # yaw 0
        for _ in range(5):
            obs, *_ = env.step(np.zeros(9, np.float32))
        x, y, z = obs[18:21]
        # a vertical ray 4 cm beside the centre hits the collision shape only if its half-edge is larger
        hit = pb.rayTest([x + 0.04, y, 0.3], [x + 0.04, y, 0.001], physicsClientId=env.client_id)[0]
        return float(z), hit[0] == env._cube, float(tri_sweep({"block_size": size}))
    small, nominal, big = probe(0.04), probe(0.065), probe(0.1)
    assert small[0] == pytest.approx(0.02, abs=1e-3) and big[0] == pytest.approx(0.05, abs=1e-3)
    assert not small[1] and not nominal[1] and big[1]
    assert big[2] > nominal[2] + 0.02 > small[2] + 0.02  # a bigger cube is met sooner by the sweeping finger


def test_trifinger_more_damping_slows_the_fingers():
    def speed(damping: float) -> float:
        env = make(TRI, do={"damping": damping, "gravity": 0.0}, reset_noise_scale=0.0)
        env.reset(seed=0)
        push = np.array([1, 0, 0] * 3, np.float32)  # upper joints, sideways: in the air
        for _ in range(5):
            obs, *_ = env.step(push)
        return float(np.abs(obs[9:18:3]).mean())
    low, nominal, high = speed(0.1), speed(0.5), speed(1.0)
    assert low > 2 * nominal and nominal > 1.5 * high
    assert nominal == pytest.approx(0.36 / 0.5, rel=0.1)  # torque / damping: the steady joint speed


def test_trifinger_perception_frequency_holds_observations():
    def run(freq: float) -> np.ndarray:
        env = make(TRI, do={"perception_frequency": freq})
        first, _ = env.reset(seed=0)
        return np.array([first] + [env.step(a)[0] for a in actions(12, 9)])
    full, half, third = run(1.0), run(0.5), run(1 / 3)
    assert all(not np.array_equal(full[t], full[t - 1]) for t in range(1, 13))
    for t in range(1, 13):  # refreshed at every second step, the same reading held in between
        np.testing.assert_array_equal(half[t], full[t] if t % 2 == 0 else half[t - 1])
        np.testing.assert_array_equal(third[t], full[t] if t % 3 == 0 else third[t - 1])


def test_trifinger_stronger_gravity_falls_faster():
    def fall_steps(gravity: float) -> int:
        env = make(TRI, do={"gravity": gravity})
        env.reset(seed=0)
        put_cube(env, [-0.02, 0.17, 0.2])  # in the gap between two fingers, below the holder
        for t in range(1, 60):
            obs, *_ = env.step(np.zeros(9, np.float32))
            if obs[20] < 0.05:
                return t
        return 60
    strong, nominal, weak = fall_steps(-19.6), fall_steps(-9.81), fall_steps(-2.0)
    assert strong < nominal < weak < 60


def test_fetch_heavier_block_moves_less_under_the_same_push():
    def pushed(mass: float) -> float:
        env = fetch({"block_mass": mass})
        body = env._writer.body
        x0 = float(env.data.xpos[body, 0])
        env.data.xfrc_applied[body, 0] = 30.0  # the same 30 N for 0.12 s
        for _ in range(3):
            env.step(np.zeros(4, np.float32))
        env.data.xfrc_applied[body] = 0.0
        for _ in range(3):
            env.step(np.zeros(4, np.float32))
        return float(env.data.xpos[body, 0] - x0)
    assert pushed(1.0) > pushed(2.0) + 0.02 and pushed(2.0) > pushed(5.0) + 0.02 and pushed(5.0) >= 0


def test_fetch_lower_friction_slides_further():
    def slide(friction: float) -> float:
        env = fetch({"block_friction": friction})
        put_block(env, env.initial_gripper_xpos[:2] + [0.0, -0.1], vel=[0, -1.0, 0, 0, 0, 0])
        y0 = env.data.qpos[env._object_z - 1]
        for _ in range(5):
            obs, *_ = env.step(np.zeros(4, np.float32))
        return float(y0 - obs["achieved_goal"][1])
    assert slide(0.1) > slide(0.5) + 0.03 and slide(0.5) > slide(1.0) + 0.03


def test_fetch_bigger_block_rests_higher_and_is_bigger_in_collisions():
    table_top = 0.4
    for size in (0.03, 0.05, 0.1):
        env = fetch({"block_size": size})
        for _ in range(5):
            obs, *_ = env.step(np.zeros(4, np.float32))
        x, y, z = obs["achieved_goal"]
        assert z == pytest.approx(table_top + size / 2, abs=2e-3)  # rests on the table (no drop, no sinking)
        assert obs["desired_goal"][2] == pytest.approx(env.height_offset)  # goals at its resting height
        assert env.height_offset == pytest.approx(table_top + size / 2, abs=2e-3)
        # a ray straight down, 3.5 cm beside the centre: hits the block only if its half-edge is larger
        geom, start = np.array([-1], np.int32), table_top + 0.15  # below the arm, above the block
        dist = mujoco.mj_ray(env.model, env.data, np.array([x + 0.035, y + 0.035, start]), np.array([0, 0, -1.0]),
                             None, 1, -1, geom)
        assert (geom[0] == env._writer.geom) == (size > 0.07)
        if size > 0.07:
            assert start - dist == pytest.approx(table_top + size, abs=2e-3)  # the top face


def test_fetch_more_damping_slows_the_arm():
    def reach(damping: float) -> float:
        env = fetch({"damping": damping})
        x0 = env.data.site_xpos[env.model.site("robot0:grip").id, 0]
        for _ in range(3):
            obs, *_ = env.step(np.array([1, 0, 0, 0], np.float32))
        return float(obs["observation"][0] - x0)
    assert reach(0.0) > reach(1.0) > reach(10.0) and reach(10.0) < 0.95 * reach(1.0)


def test_fetch_stronger_gravity_falls_faster():
    def fall_steps(gravity: float) -> int:
        env = fetch({"gravity": gravity})
        put_block(env, env.initial_gripper_xpos[:2] + [0.0, -0.1], z=0.7)
        for t in range(1, 30):
            obs, *_ = env.step(np.zeros(4, np.float32))
            if obs["achieved_goal"][2] < 0.45:
                return t
        return 30
    strong, nominal, weak = fall_steps(-19.6), fall_steps(-9.81), fall_steps(-2.0)
    assert strong < nominal < weak < 30


# -- reading back the simulator fields -----------------------------------------------------------------

def test_trifinger_simulator_reads_back_the_values_set():
    env = make(TRI)
    do = {"block_mass": 0.9, "block_size": 0.08, "block_friction": 0.3, "damping": 0.2,
          "perception_frequency": 0.25, "gravity": -19.6}
    _, info = env.reset(options={"do": do})
    cid = env.client_id
    mass, friction, inertia = pb.getDynamicsInfo(env._cube, -1, physicsClientId=cid)[:3]
    assert mass == 0.9 and friction == 0.3
    np.testing.assert_allclose(inertia, [0.9 * 0.08 ** 2 / 6] * 3)  # a solid cube
    np.testing.assert_allclose(pb.getCollisionShapeData(env._cube, -1, physicsClientId=cid)[0][3], [0.08] * 3)
    assert pb.getPhysicsEngineParameters(physicsClientId=cid)["gravityAccelerationZ"] == -19.6
    assert pb.getDynamicsInfo(env._table, -1, physicsClientId=cid)[1] == 1.0  # table: friction is the cube's
    assert info["causal_factors"] == pytest.approx(do) and env.causal_factors == do
    assert cube_state(env)[0][2] == pytest.approx(0.04)  # starts resting at its new size
    env.reset(options={"undo": True})
    assert env._read_factors() == pytest.approx({s.name: s.nominal for s in env.factor_specs.values()})


def test_fetch_model_fields_read_back_the_values_set():
    env = make(FETCH)
    m, nominal = env.model, fetch_snapshot(env)
    w = env._writer
    do = {"block_mass": 4.0, "block_friction": 0.3, "block_size": 0.08, "damping": 2.0, "gravity": -19.6}
    _, info = env.reset(options={"do": do})
    assert m.body_mass[w.body] == 4.0
    np.testing.assert_allclose(m.body_inertia[w.body], nominal["body_inertia"][w.body] * 2.0 * 1.6 ** 2)
    np.testing.assert_allclose(m.geom_size[w.geom], [0.04] * 3)
    np.testing.assert_allclose(m.geom_rbound[w.geom], 0.04 * np.sqrt(3))
    for g in (w.geom, *w.table_geoms):
        np.testing.assert_allclose(m.geom_friction[g], 0.3 * nominal["geom_friction"][g])
    np.testing.assert_allclose(m.dof_damping[w.arm_dofs], 2.0 * nominal["dof_damping"][w.arm_dofs])
    others = np.setdiff1d(np.arange(m.nv), w.arm_dofs)
    np.testing.assert_array_equal(m.dof_damping[others], nominal["dof_damping"][others])
    assert m.opt.gravity[2] == -19.6
    np.testing.assert_array_equal(m.eq_data, nominal["eq_data"])  # the mocap weld survives mj_setConst
    assert info["causal_factors"] == pytest.approx(do) and env.causal_factors == do
    env.reset(options={"do": {"block_mass": 0.3}})
    env.reset(options={"undo": True})  # writes never compound
    after = fetch_snapshot(env)
    for key in ("body_mass", "body_inertia", "geom_size", "geom_friction", "dof_damping", "gravity", "eq_data"):
        np.testing.assert_array_equal(after[key], nominal[key], err_msg=key)
    assert after["height_offset"] == nominal["height_offset"]


# -- the intervention API ------------------------------------------------------------------------------

@pytest.mark.parametrize("env_id,factor,value", [(TRI, "block_mass", 0.9), (FETCH, "block_friction", 0.4)])
def test_do_persists_across_optionless_resets_and_undo_restores(env_id, factor, value):
    env = gym.make(env_id)
    env.reset(seed=0, options={"do": {factor: value}})
    env.reset(options={"do": {"gravity": -5.0}})  # adds to, does not replace, what is in force
    for _ in range(3):
        _, info = env.reset()
        assert info["causal_factors"][factor] == pytest.approx(value)
        assert info["causal_factors"]["gravity"] == -5.0
    env.reset(options={"undo": True})
    assert env.unwrapped.causal_factors == {s.name: s.nominal for s in env.unwrapped.factor_specs.values()}


@pytest.mark.parametrize("env_id,factor,bounds", [(TRI, "block_size", (0.05, 0.09)), (FETCH, "block_mass", (1.0, 3.0))])
def test_randomize_is_reproducible_by_seed_and_stays_in_range(env_id, factor, bounds):
    def draws(seed: int) -> list[float]:
        env = gym.make(env_id, randomize={factor: bounds})
        out = [env.reset(seed=seed)[1]["causal_factors"][factor]]
        return out + [env.reset()[1]["causal_factors"][factor] for _ in range(3)]
    a, b, c = draws(3), draws(3), draws(4)
    assert a == b and a != c and len(set(a)) == len(a)
    assert all(bounds[0] <= v <= bounds[1] for v in a)


BAD_OPTIONS = [
    ({"do": {"block_mas": 1.0}}, "valid factors"),
    ({"do": {"block_size": 0.5}}, "bounds"),
    ({"do": {"gravity": 3.0}}, "bounds"),
    ({"do": {"block_mass": float("nan")}}, "finite"),
    ({"do": {"damping": float("inf")}}, "finite"),
    ({"do": {"block_mass": "heavy"}}, "real number"),
    ({"do": {"block_mass": True}}, "real number"),
    ({"do": {"block_mass": [0.5]}}, "real number"),
    ({"do": {"gravity": -5.0, "block_size": 0.001}}, "bounds"),  # a valid part must not be applied either
    ({"intervene": {"block_mass": 1.0}}, "unknown reset option"),
    ({"undo": 1}, "undo"),
    ("do", "options must be a dict"),
]


@pytest.mark.parametrize("options,message", BAD_OPTIONS)
def test_trifinger_bad_reset_input_raises_and_changes_nothing(options, message):
    env = gym.make(TRI, do={"block_friction": 0.3})
    env.reset(seed=0)
    env.step(env.action_space.sample())
    before, factors = tri_snapshot(env.unwrapped), env.unwrapped.causal_factors
    with pytest.raises(ValueError, match=message):
        env.reset(options=options)
    assert tri_snapshot(env.unwrapped) == before and env.unwrapped.causal_factors == factors
    _, info = env.reset()  # still usable, still with the sticky factor
    assert info["causal_factors"]["block_friction"] == pytest.approx(0.3)


@pytest.mark.parametrize("options,message", BAD_OPTIONS[:3] + BAD_OPTIONS[5:6] + BAD_OPTIONS[8:])
def test_fetch_bad_reset_input_raises_and_changes_nothing(options, message):
    env = gym.make(FETCH, do={"block_friction": 0.7})
    env.reset(seed=0)
    env.step(env.action_space.sample())
    before, factors = fetch_snapshot(env.unwrapped), env.unwrapped.causal_factors
    with pytest.raises(ValueError, match=message):
        env.reset(options=options)
    after = fetch_snapshot(env.unwrapped)
    assert env.unwrapped.causal_factors == factors
    for key in before:
        np.testing.assert_array_equal(after[key], before[key], err_msg=key)
    assert env.reset()[1]["causal_factors"]["block_friction"] == pytest.approx(0.7)


@pytest.mark.parametrize("env_id,kwargs,message", [
    (TRI, {"do": {"block_mass": 0.0}}, "bounds"),
    (TRI, {"do": {"perception_frequency": 0.0}}, "bounds"),
    (TRI, {"do": {"mass": 1.0}}, "valid factors"),
    (TRI, {"randomize": {"block_size": (0.09, 0.05)}}, "above high"),
    (TRI, {"action_repeat": 0}, "action_repeat"),
    (TRI, {"render_mode": "ansi"}, "render_mode"),
    (FETCH, {"do": {"block_size": 1.0}}, "bounds"),
    (FETCH, {"randomize": {"block_mass": 2.0}}, "pair"),
    (FETCH, {"randomize": {"damping": (0.5, 1.5)}, "do": {"damping": 1.0}}, "randomized"),
])
def test_bad_construction_input_raises(env_id, kwargs, message):
    with pytest.raises(ValueError, match=message):
        gym.make(env_id, **kwargs)


def test_factor_specs_are_public_and_wide_enough_for_the_paper():
    assert {TRI, FETCH} <= set(galilai_envs.ENV_IDS)
    assert gym.spec(TRI).max_episode_steps == 250 and gym.spec(FETCH).max_episode_steps == 50
    from galilai_envs.fetch_factors import FETCH_FACTORS
    from galilai_envs.trifinger import TRIFINGER_FACTORS
    assert list(TRIFINGER_FACTORS) == ["block_mass", "block_size", "block_friction", "damping",
                                       "perception_frequency", "gravity"]
    assert list(FETCH_FACTORS) == ["block_mass", "block_friction", "block_size", "damping", "gravity"]
    for spec in (*TRIFINGER_FACTORS.values(), *FETCH_FACTORS.values()):
        assert spec.low <= spec.nominal <= spec.high and spec.unit and spec.description and spec.field
    t = TRIFINGER_FACTORS
    assert t["block_mass"].nominal == 0.5 and t["block_mass"].low < 0.1 and t["block_mass"].high > 0.9
    assert t["damping"].nominal == 0.5 and t["damping"].low < 0.1 and t["damping"].high > 0.9
    assert t["block_size"].low <= 0.05 and t["block_size"].high >= 0.09  # the authors' size sweep
    assert t["perception_frequency"].nominal == 1.0 and t["perception_frequency"].low <= 1 / 9
    assert t["block_friction"].low == 0.0 and t["block_friction"].high >= 0.8


def test_trifinger_observation_does_not_carry_the_factors():
    obs = [make(TRI, do=do).reset(seed=0)[0] for do in ({}, {"block_mass": 1.5}, {"block_friction": 1.0},
                                                          {"damping": 1.5}, {"perception_frequency": 0.5})]
    for other in obs[1:]:  # only what happens next can tell them apart
        np.testing.assert_array_equal(other, obs[0])


# -- optional dependencies --------------------------------------------------------------------------------

def run_python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def test_importing_the_package_imports_no_optional_dependency():
    # the factor tables too: they can be read without the extra
    result = run_python("import sys, galilai_envs, galilai_envs.trifinger_factors, galilai_envs.fetch_factors; "
                        "print(sorted(m for m in ('pybullet', 'gymnasium_robotics', "
                        "'robot_properties_fingers', 'pinocchio') if m in sys.modules))")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"


@pytest.mark.parametrize("env_id,module", [(TRI, "pybullet"), (FETCH, "gymnasium_robotics"),
                                           (TRI, "robot_properties_fingers")])
def test_a_missing_extra_is_named_on_make(env_id, module):
    code = ("import sys, importlib.machinery as m, gymnasium as gym, galilai_envs\n"
            f"class Hide(m.PathFinder):\n"
            f"    @classmethod\n"
            f"    def find_spec(cls, name, path=None, target=None):\n"
            f"        return None if name.split('.')[0] == {module!r} else m.PathFinder.find_spec(name, path, target)\n"
            f"sys.meta_path = [Hide if f is m.PathFinder else f for f in sys.meta_path]\n"
            f"try:\n    gym.make({env_id!r})\n"
            f"except gym.error.DependencyNotInstalled as e:\n    print('MISSING', e)\n")
    result = run_python(code)
    assert result.returncode == 0, result.stderr
    assert "MISSING" in result.stdout and "galilai[manipulation]" in result.stdout


def test_trifinger_does_not_import_robot_properties_fingers():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        make(TRI).close()
    assert "robot_properties_fingers" not in sys.modules and "pinocchio" not in sys.modules
