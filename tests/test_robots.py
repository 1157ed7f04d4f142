"""The eight other Gymnasium MuJoCo robots: base-env equivalence, checkers, every factor's effect and
nothing else, the experiment keyframe, bad input. Short rollouts: Humanoid is the slowest model."""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env

import galilai_envs
from galilai_detect.backends import MujocoBackend
from galilai_envs.mujoco_env import EXPERIMENT_KEYFRAME
from galilai_envs.robots import PUSHER_OBJECT_START, ROBOTS

IDS = [robot.env_id for robot in ROBOTS.values()]
BASE = {robot.env_id: robot.base_id for robot in ROBOTS.values()}
assert set(IDS) <= set(galilai_envs.ENV_IDS) and len(set(galilai_envs.ENV_IDS) & {*IDS, "GalilAI/Hopper-v0"}) == 9
#: A non-default value of some of each base env's own keyword arguments: they must pass through.
KWARGS = {
    "GalilAI/Ant-v0": {"include_cfrc_ext_in_observation": False, "reset_noise_scale": 0.0, "frame_skip": 3},
    "GalilAI/Humanoid-v0": {"exclude_current_positions_from_observation": False, "include_cinert_in_observation": False},
    "GalilAI/HumanoidStandup-v0": {"include_cvel_in_observation": False, "reset_noise_scale": 0.05},
    "GalilAI/Swimmer-v0": {"exclude_current_positions_from_observation": False, "forward_reward_weight": 2.0},
    "GalilAI/Reacher-v0": {"reward_dist_weight": 3.0, "frame_skip": 4},
    "GalilAI/Pusher-v0": {"reward_near_weight": 1.0, "frame_skip": 3},
    "GalilAI/InvertedPendulum-v0": {"reset_noise_scale": 0.1},
    "GalilAI/InvertedDoublePendulum-v0": {"healthy_reward": 5.0, "reset_noise_scale": 0.2},
}
#: Model fields a factor may write, by factor kind.
FIELDS = ("body_mass", "body_inertia", "geom_friction", "dof_damping", "actuator_gear", "gravity", "wind",
          "density", "viscosity")
WRITES = {"mass": {"body_mass", "body_inertia"}, "object_mass": {"body_mass", "body_inertia"},
          "friction": {"geom_friction"}, "damping": {"dof_damping"}, "actuator_strength": {"actuator_gear"},
          "gravity": {"gravity"}, "gravity_x": {"gravity"}, "wind": {"wind", "density", "viscosity"},
          "fluid_density": {"density"}, "fluid_viscosity": {"viscosity"}}
FACTORS = [(robot.env_id, name) for robot in ROBOTS.values() for name in robot.factors]


def make(env_id: str, **kwargs) -> gym.Env:
    return gym.make(env_id, **kwargs).unwrapped


def fields(env) -> dict[str, np.ndarray]:
    m = env.model
    return {"body_mass": m.body_mass.copy(), "body_inertia": m.body_inertia.copy(),
            "geom_friction": m.geom_friction.copy(), "dof_damping": m.dof_damping.copy(),
            "actuator_gear": m.actuator_gear.copy(), "gravity": m.opt.gravity.copy(), "wind": m.opt.wind.copy(),
            "density": np.array(m.opt.density), "viscosity": np.array(m.opt.viscosity)}


def state(env) -> np.ndarray:
    out = np.empty(mujoco.mj_stateSize(env.model, mujoco.mjtState.mjSTATE_INTEGRATION))
    mujoco.mj_getState(env.model, env.data, out, mujoco.mjtState.mjSTATE_INTEGRATION)
    return out


def shifted(env_id: str, name: str) -> float:
    """A value of factor ``name`` well away from its nominal, inside its bounds."""
    spec = ROBOTS[env_id.split("/")[1][:-3]].factors[name]
    return spec.nominal + 0.5 * ((spec.high if spec.high > spec.nominal else spec.low) - spec.nominal)


def rollout(env_id: str, do: dict, steps: int = 15, **kwargs) -> np.ndarray:
    env = gym.make(env_id, do=do, **kwargs)
    env.reset(seed=1)
    rng = np.random.default_rng(1)
    out = []
    for _ in range(steps):
        obs, *_ = env.step(rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32))
        out.append(np.concatenate([env.unwrapped.data.qpos, env.unwrapped.data.qvel]))
    return np.array(out)


# -- checkers, base-env equivalence, kwargs ----------------------------------------------------------

@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_check_env(env_id):
    gym_check_env(gym.make(env_id).unwrapped, skip_render_check=True)


@pytest.mark.parametrize("env_id", IDS)
def test_sb3_check_env(env_id):
    from stable_baselines3.common.env_checker import check_env
    check_env(gym.make(env_id), warn=False)


@pytest.mark.parametrize("with_kwargs", [False, True], ids=["defaults", "kwargs"])
@pytest.mark.parametrize("env_id", IDS)
def test_no_intervention_equals_base_v5(env_id, with_kwargs):
    kwargs = KWARGS[env_id] if with_kwargs else {}
    ours, base = gym.make(env_id, **kwargs), gym.make(BASE[env_id], **kwargs)
    o1, _ = ours.reset(seed=7)
    o2, _ = base.reset(seed=7)
    np.testing.assert_array_equal(o1, o2)
    rng = np.random.default_rng(7)
    resets = 0
    for t in range(40):
        a = rng.uniform(ours.action_space.low, ours.action_space.high).astype(np.float32)
        r1, r2 = ours.step(a), base.step(a)
        np.testing.assert_array_equal(r1[0], r2[0], err_msg=f"obs differ at step {t}")
        assert r1[1:4] == r2[1:4], f"reward/flags differ at step {t}"
        if r1[2] or r1[3] or t == 20:  # and one reset mid-way for every robot
            resets += 1
            np.testing.assert_array_equal(ours.reset()[0], base.reset()[0])
    assert resets >= 1


def test_every_robot_has_its_own_structure_and_no_factor_changes_it():
    ids = {env_id: make(env_id).structure_id for env_id in [*IDS, "GalilAI/Hopper-v0"]}
    assert len(set(ids.values())) == len(ids)
    for robot in ROBOTS.values():
        assert make(robot.env_id, do={n: shifted(robot.env_id, n) for n in robot.factors}).structure_id \
            == ids[robot.env_id]


# -- every factor: read back, written where it should be and nowhere else, felt by the dynamics ----

@pytest.mark.parametrize("env_id,name", FACTORS, ids=[f"{i.split('/')[1]}-{n}" for i, n in FACTORS])
def test_each_factor_writes_its_fields_only_and_changes_the_motion(env_id, name):
    env = make(env_id)
    nominal = fields(env)
    value = shifted(env_id, name)
    _, info = env.reset(seed=0, options={"do": {name: value}})
    assert info["causal_factors"][name] == pytest.approx(value, rel=1e-9, abs=1e-12)
    for other, v in info["causal_factors"].items():
        if other != name:
            assert v == pytest.approx(env.factor_specs[other].nominal, rel=1e-9, abs=1e-12), other
    after = fields(env)
    changed = {f for f in FIELDS if not np.array_equal(after[f], nominal[f])}
    assert changed and changed <= WRITES[name], changed
    if name != "object_mass":  # random actions rarely reach Pusher's object: pushed below instead
        moved = rollout(env_id, {name: value})
        assert not np.allclose(moved, rollout(env_id, {}), rtol=0, atol=1e-9)
    env.reset(options={"undo": True})  # undo restores the compiled model exactly
    for f in FIELDS:
        np.testing.assert_array_equal(fields(env)[f], nominal[f], err_msg=f)


def forces(env_id: str, do: dict, qpos=None, qvel=None, ctrl: float = 0.5):
    """MuJoCo's force decomposition at one state: actuator, damping, bias (gravity at rest), fluid."""
    env = make(env_id, do=do)
    env.reset(seed=0)
    m, d = env.model, env.data
    d.qpos[:] = m.qpos0 if qpos is None else qpos
    d.qvel[:] = 0.0 if qvel is None else qvel
    d.ctrl[:] = ctrl * m.actuator_ctrlrange[:, 1]
    mujoco.mj_forward(m, d)
    response = np.zeros(m.nv)  # what the actuators alone accelerate: M^-1 qfrc_actuator
    mujoco.mj_solveM(m, d, response.reshape(1, -1), d.qfrc_actuator.reshape(1, -1))
    return {"actuator": d.qfrc_actuator.copy(), "damper": d.qfrc_damper.copy(), "bias": d.qfrc_bias.copy(),
            "fluid": d.qfrc_fluid.copy(), "response": response, "env": env}


def factor_ids(kind: str) -> list[str]:
    return [r.env_id for r in ROBOTS.values() if kind in r.factors]


@pytest.mark.parametrize("env_id", factor_ids("actuator_strength"))
def test_actuator_strength_scales_the_actuator_forces(env_id):
    weak, full = forces(env_id, {"actuator_strength": 0.3})["actuator"], forces(env_id, {})["actuator"]
    assert np.abs(full).sum() > 0
    np.testing.assert_allclose(weak, 0.3 * full, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("env_id", factor_ids("damping"))
def test_damping_scales_the_actuated_joints_damping_force(env_id):
    env = make(env_id)
    m = env.model
    dofs = m.jnt_dofadr[m.actuator_trnid[:, 0]]
    qvel = np.zeros(m.nv)
    qvel[dofs] = 1.0
    strong, nominal = (forces(env_id, do, qvel=qvel)["damper"] for do in ({"damping": 4.0}, {}))
    assert (np.abs(nominal[dofs]) > 0).all()
    np.testing.assert_allclose(strong[dofs], 4.0 * nominal[dofs], rtol=1e-9)
    others = np.setdiff1d(np.arange(m.nv), dofs)
    np.testing.assert_array_equal(strong[others], nominal[others])  # unactuated joints keep theirs


@pytest.mark.parametrize("env_id", factor_ids("mass"))
def test_heavier_bodies_respond_less_to_the_same_actuation(env_id):
    heavy, nominal = forces(env_id, {"mass": 3.0}), forces(env_id, {})
    np.testing.assert_array_equal(heavy["actuator"], nominal["actuator"])
    assert np.linalg.norm(heavy["response"]) < 0.999 * np.linalg.norm(nominal["response"])


def tilted(env_id: str) -> np.ndarray:
    """qpos0 with every hinge tilted 0.3 rad, so that gravity has a torque on each."""
    m = make(env_id).model
    qpos = m.qpos0.copy()
    hinges = m.jnt_qposadr[m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE]
    qpos[hinges] += 0.3
    return qpos


@pytest.mark.parametrize("env_id", factor_ids("gravity"))
def test_gravity_is_the_only_bias_force_at_rest_and_scales_with_it(env_id):
    zero_x = {"gravity_x": 0.0} if "gravity_x" in ROBOTS[env_id.split("/")[1][:-3]].factors else {}
    qpos = tilted(env_id)
    weak, strong = (forces(env_id, {"gravity": g, **zero_x}, qpos=qpos)["bias"] for g in (-5.0, -20.0))
    assert np.abs(weak).sum() > 0
    np.testing.assert_allclose(strong, 4.0 * weak, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("env_id", factor_ids("gravity_x"))
def test_gravity_x_pulls_along_plus_x(env_id):
    # dof 0 is the translation along x of every robot with gravity_x (free joint, slider)
    bias = {gx: forces(env_id, {"gravity_x": gx})["bias"][0] for gx in (-5.0, 5.0)}
    assert -bias[5.0] > 0 > -bias[-5.0]  # bias is on the left-hand side: M qacc + bias = forces


@pytest.mark.parametrize("env_id", factor_ids("wind"))
def test_wind_pushes_along_its_sign_and_calm_is_the_base_vacuum_or_fluid(env_id):
    push = {w: forces(env_id, {"wind": w})["fluid"][0] for w in (-3.0, 0.0, 3.0)}
    assert push[3.0] > 0 > push[-3.0] and push[0.0] == 0.0  # at rest, no wind: no fluid force
    env = make(env_id, do={"wind": 3.0})
    base = make(env_id)
    if base.model.opt.density > 0:  # the Swimmer's own water, not air
        assert env.model.opt.density == base.model.opt.density
    else:
        assert env.model.opt.density > 0 and make(env_id, do={"wind": 0.0}).model.opt.density == 0.0


def test_swimmer_drag_grows_with_the_fluids_density_and_viscosity():
    qvel = np.zeros(5)
    qvel[0] = 1.0  # moving along +x through still water
    drag = {do: -forces("GalilAI/Swimmer-v0", dict([do]), qvel=qvel, ctrl=0.0)["fluid"][0]
            for do in [("fluid_density", 4000.0), ("fluid_density", 8000.0), ("fluid_density", 0.0),
                       ("fluid_viscosity", 1.0)]}
    assert drag[("fluid_density", 8000.0)] > drag[("fluid_density", 4000.0)] > drag[("fluid_density", 0.0)] > 0
    assert drag[("fluid_viscosity", 1.0)] > drag[("fluid_density", 4000.0)]
    vacuum = forces("GalilAI/Swimmer-v0", {"fluid_density": 0.0, "fluid_viscosity": 0.0}, qvel=qvel, ctrl=0.0)
    assert not vacuum["fluid"].any()


@pytest.mark.parametrize("env_id", factor_ids("friction"))
def test_lower_friction_slides_further(env_id):
    def slide(friction: float) -> float:
        """Let the robot settle on the floor, launch it at 2 m/s along x; how far it slides in 0.3 s."""
        env = make(env_id, do={"friction": friction}, reset_noise_scale=0.0)
        env.reset(seed=0)
        zero = np.zeros(env.action_space.shape, np.float32)
        for _ in range(int(0.5 / env.dt)):
            env.step(zero)
        qvel = env.data.qvel.copy()
        qvel[0] += 2.0
        env.set_state(env.data.qpos.copy(), qvel)
        x0 = env.data.subtree_com[1, 0]
        for _ in range(int(0.3 / env.dt)):
            env.step(zero)
        return float(env.data.subtree_com[1, 0] - x0)
    assert slide(0.1) > slide(2.0) + 0.05


def test_pusher_heavier_object_moves_less_under_the_same_push_and_the_arm_keeps_its_mass():
    def pushed(do: dict) -> float:
        env = make("GalilAI/Pusher-v0", do=do)
        env.reset(seed=0)
        body = env.model.body("object").id
        x0 = env.data.xpos[body, 0]
        for _ in range(5):
            env.data.xfrc_applied[body, 0] = 0.01  # N along +x
            env.step(np.zeros(7, np.float32))
        return float(env.data.xpos[body, 0] - x0)
    assert 0 < pushed({"object_mass": 1e4}) < 0.8 * pushed({})
    nominal = make("GalilAI/Pusher-v0").model.body_mass
    arm = make("GalilAI/Pusher-v0", do={"mass": 2.0}).model
    obj = [arm.body(n).id for n in ("object", "goal")]
    np.testing.assert_array_equal(arm.body_mass[obj], nominal[obj])  # `mass` is the arm's
    np.testing.assert_allclose(np.delete(arm.body_mass, obj), 2.0 * np.delete(nominal, obj))


# -- where experiments start ---------------------------------------------------------------------------

@pytest.mark.parametrize("env_id", IDS)
def test_experiments_start_from_the_keyframe_only_where_rest_is_not_qpos0(env_id):
    env = make(env_id)
    copy_ = MujocoBackend.copy_env(env)
    m = copy_.model
    qpos = copy_.initial_state[1:1 + m.nq]  # after the time
    keys = [m.key(k).name for k in range(m.nkey)]
    if env_id == "GalilAI/Pusher-v0":
        assert EXPERIMENT_KEYFRAME in keys
        np.testing.assert_array_equal(qpos[-4:-2], PUSHER_OBJECT_START)  # the object, off the goal
        np.testing.assert_array_equal(qpos[:-4], m.qpos0[:-4])
        assert np.linalg.norm(PUSHER_OBJECT_START) > 0.17  # a start the env itself can draw
    else:
        assert EXPERIMENT_KEYFRAME not in keys
        np.testing.assert_array_equal(qpos, m.qpos0)
    assert not copy_.initial_state[1 + m.nq:1 + m.nq + m.nv].any()  # at rest


# -- the intervention API on every robot -----------------------------------------------------------------

@pytest.mark.parametrize("env_id", IDS)
def test_mid_episode_intervention_and_undo(env_id):
    env = gym.make(env_id)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    acts = [rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32) for _ in range(6)]
    for a in acts[:3]:
        env.step(a)
    before = env.unwrapped.causal_factors
    env.unwrapped.intervene({"actuator_strength": 0.5})
    _, _, _, _, info = env.step(acts[3])
    assert info["intervention"] == {"actuator_strength": 0.5}
    assert env.unwrapped.intervene(undo=True) == before
    _, info = env.reset(options={"do": {"actuator_strength": 0.25}})
    assert info["causal_factors"]["actuator_strength"] == pytest.approx(0.25)
    assert env.reset()[1]["causal_factors"]["actuator_strength"] == pytest.approx(0.25)  # sticky


@pytest.mark.parametrize("env_id", IDS)
def test_bad_input_raises_and_changes_nothing(env_id):
    env = gym.make(env_id, randomize={"actuator_strength": (0.5, 1.5)})
    env.reset(seed=0)
    env.step(env.action_space.sample())
    u = env.unwrapped
    before, factors, sim = fields(u), u.causal_factors, state(u)
    left_out = next(iter(ROBOTS[env_id.split("/")[1][:-3]].left_out), "no_such_factor")
    name = next(n for n in u.factor_specs if n != "actuator_strength")
    spec = u.factor_specs[name]
    bad = [{"do": {left_out: 1.0}}, {"do": {name: spec.high + 1.0}}, {"do": {name: float("nan")}},
           {"do": {"actuator_strength": 1.0}}, {"do": {name: spec.nominal, "mass:nope": 1.0}}]
    for options in bad:
        with pytest.raises(ValueError):
            env.reset(options=options)
        with pytest.raises(ValueError):
            u.intervene(options["do"])
    with pytest.raises(ValueError):
        env.step(np.full(env.action_space.shape, np.nan, np.float32))
    assert u.causal_factors == factors
    np.testing.assert_array_equal(state(u), sim)
    for f in FIELDS:
        np.testing.assert_array_equal(fields(u)[f], before[f], err_msg=f)


def test_galilai_envs_lists_every_robot_with_its_factors(capsys):
    from galilai_detect.cli import main

    assert main(["envs"]) == 0
    out = capsys.readouterr().out
    for robot in ROBOTS.values():
        section = out.split(f"## {robot.env_id}\n", 1)[1].split("## ", 1)[0]
        assert all(f"| `{name}` |" in section for name in robot.factors)
        assert not any(f"| `{name}` |" in section for name in robot.left_out)


# -- the detectors run on every robot ---------------------------------------------------------------

@pytest.mark.parametrize("env_id", IDS)
def test_the_mujoco_backend_rolls_out_exactly_what_the_env_steps(env_id):
    env = make(env_id, do={"actuator_strength": 0.7})
    acts = np.random.default_rng(0).uniform(env.action_space.low, env.action_space.high, (1, 8, env.action_space.shape[0]))
    copy_ = MujocoBackend.copy_env(env)
    with MujocoBackend([copy_]) as backend:
        traj = backend.rollout(acts)
    assert traj.valid.all()
    env.reset(seed=0)
    mujoco.mj_setState(env.model, env.data, copy_.initial_state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    for t in range(8):
        env.step(acts[0, t].astype(np.float32))
        np.testing.assert_array_equal(traj.obs[0, 0, t], np.concatenate([env.data.qpos, env.data.qvel]))


@pytest.mark.parametrize("env_id", IDS)
def test_a_galilai_detector_fits_and_detects_on_every_robot(env_id):
    from galilai_detect import CEMConfig, GalilAIDetector

    dist = galilai_envs.TaskDistribution(env_id, {"actuator_strength": (0.6, 1.4)})
    # 4 plans of 2 actions held 5 steps each: the smallest search there is (Humanoid is the slowest model)
    det = GalilAIDetector(search=CEMConfig(n_plans=4, n_iterations=1, n_actions=2, hold=5), k=2, progress=False,
                          verdict="paper").fit(dist.grid_envs(3), seed=0)
    assert det.fitted.backend.name == "mujoco"
    name = next(n for n in ROBOTS[env_id.split("/")[1][:-3]].factors if n != "actuator_strength")
    d = det.detect(gym.make(env_id, do={name: shifted(env_id, name)}))
    assert isinstance(d.is_ootd, bool) and np.isfinite(d.score)


@pytest.mark.parametrize("env_id", IDS)
def test_copies_keep_factors_and_episode(env_id):
    import copy
    import pickle

    env = gym.make(env_id, randomize={"actuator_strength": (0.5, 1.5)})
    env.reset(seed=5, options={"do": {"mass": 1.3}})
    env.action_space.seed(0)
    for _ in range(3):
        env.step(env.action_space.sample())
    a = env.action_space.sample()
    for twin in (copy.deepcopy(env), pickle.loads(pickle.dumps(env))):
        assert twin.unwrapped.causal_factors == env.unwrapped.causal_factors
        np.testing.assert_array_equal(twin.step(a)[0], copy.deepcopy(env).step(a)[0])
        assert twin.reset()[1]["causal_factors"] == copy.deepcopy(env).reset()[1]["causal_factors"]


def test_every_robot_page_shows_what_it_leaves_out_from_the_table():
    import importlib.util
    from pathlib import Path

    pytest.importorskip("mkdocs")
    from mkdocs.exceptions import PluginError

    docs = Path(__file__).resolve().parents[1] / "docs"
    spec = importlib.util.spec_from_file_location("galilai_tables", docs / "hooks" / "galilai_tables.py")
    hook = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hook)
    for robot in ROBOTS.values():
        marker = f"<!-- omitted-table: {robot.env_id} -->"
        assert [p for p in (docs / "environments").glob("*.md") if marker in p.read_text()], marker
        table = hook.render("omitted-table", f": {robot.env_id}", "test")
        assert all(f"| `{name}` | {why} |" in table for name, why in robot.left_out.items())
        assert robot.left_out or table.startswith("None")
    with pytest.raises(PluginError, match="not a robot"):
        hook.render("omitted-table", ": GalilAI/Hopper-v0", "test")
