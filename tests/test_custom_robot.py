"""The user's own robot: ``causal_mujoco_env`` on the shipped two-link XML and on a Gymnasium class,
factors on named elements read back from the simulator, validation, and a detector on it."""

from __future__ import annotations

import copy
import pickle

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.envs.mujoco.hopper_v5 import HopperEnv
from gymnasium.envs.mujoco.pusher_v5 import PusherEnv
from gymnasium.utils.env_checker import check_env as gym_check_env

from galilai_detect import CEMConfig, GalilAIDetector
from galilai_envs import FactorSpec, TaskDistribution
from galilai_envs.custom import TWO_LINK_LEG_XML, causal_mujoco_env, named_factor, register_causal_env

FACTORS = ["mass", "friction", "gravity", "damping", "actuator_strength",
           "mass:thigh", "friction:foot_geom", "damping:hip", "actuator_strength:knee_motor"]
TwoLinkLeg = causal_mujoco_env(TWO_LINK_LEG_XML, FACTORS, name="TwoLinkLeg")
ENV_ID = "Custom/TwoLinkLeg-v0"
if ENV_ID not in gym.registry:
    register_causal_env(ENV_ID, TwoLinkLeg, max_episode_steps=200)


def fields(env) -> dict[str, np.ndarray]:
    m = env.unwrapped.model
    return {"body_mass": m.body_mass.copy(), "body_inertia": m.body_inertia.copy(), "geom_friction": m.geom_friction.copy(),
            "dof_damping": m.dof_damping.copy(), "gear": m.actuator_gear.copy(), "gravity": m.opt.gravity.copy()}


def state(env) -> np.ndarray:
    u = env.unwrapped
    out = np.empty(mujoco.mj_stateSize(u.model, mujoco.mjtState.mjSTATE_INTEGRATION))
    mujoco.mj_getState(u.model, u.data, out, mujoco.mjtState.mjSTATE_INTEGRATION)
    return out


def test_named_factors_are_written_where_they_say_and_read_back_from_the_model():
    env = gym.make(ENV_ID)
    nominal = fields(env)
    do = {"mass": 1.5, "mass:thigh": 2.0, "friction:foot_geom": 0.3, "damping:hip": 4.0,
          "actuator_strength:knee_motor": 0.5, "gravity": -5.0}
    _, info = env.reset(seed=0, options={"do": do})
    m = env.unwrapped.model
    thigh, foot, hip = m.body("thigh").id, m.geom("foot_geom").id, m.jnt_dofadr[m.joint("hip").id]
    knee_motor, hip_motor = m.actuator("knee_motor").id, m.actuator("hip_motor").id
    scale = np.full(m.nbody, 1.5)
    scale[thigh] = 3.0  # a named factor multiplies on top of its kind's standard one
    np.testing.assert_allclose(m.body_mass, nominal["body_mass"] * scale)
    np.testing.assert_allclose(m.body_inertia, nominal["body_inertia"] * scale[:, None])
    assert m.geom_friction[foot, 0] == pytest.approx(0.3 * nominal["geom_friction"][foot, 0])
    others = np.arange(m.ngeom) != foot
    np.testing.assert_array_equal(m.geom_friction[others], nominal["geom_friction"][others])
    assert m.dof_damping[hip] == pytest.approx(4.0 * nominal["dof_damping"][hip])
    assert m.actuator_gear[knee_motor, 0] == pytest.approx(0.5 * nominal["gear"][knee_motor, 0])
    assert m.actuator_gear[hip_motor, 0] == nominal["gear"][hip_motor, 0]
    assert info["causal_factors"] == pytest.approx({**{n: s.nominal for n, s in TwoLinkLeg.factor_specs.items()}, **do})
    # mid-episode, and back: undo restores the compiled model exactly
    env.unwrapped.intervene({"friction:foot_geom": 2.0})
    assert env.unwrapped._read_factors()["friction:foot_geom"] == pytest.approx(2.0)
    env.reset(options={"undo": True})
    for key, value in fields(env).items():
        np.testing.assert_array_equal(value, nominal[key], err_msg=key)


def test_each_named_factor_changes_the_motion():
    def run(do: dict) -> np.ndarray:
        """From standing, launched at 1 m/s along x (so that the foot slides), random actions."""
        env = gym.make(ENV_ID, do=do)
        env.reset(seed=0)
        u = env.unwrapped
        u.set_state(u.data.qpos.copy(), np.array([1.0, 0.0, 0.0, 0.0]))
        rng = np.random.default_rng(0)
        return np.array([env.step(rng.uniform(-1, 1, 2).astype(np.float32))[0] for _ in range(30)])
    nominal = run({})
    for name in FACTORS[5:]:
        assert not np.allclose(run({name: 2.0}), nominal, rtol=0, atol=1e-6), name


def test_the_checkers_and_copies():
    from stable_baselines3.common.env_checker import check_env

    gym_check_env(gym.make(ENV_ID).unwrapped, skip_render_check=True)
    check_env(gym.make(ENV_ID), warn=False)
    env = gym.make(ENV_ID, do={"mass:thigh": 1.7})
    env.reset(seed=1)
    for twin in (copy.deepcopy(env), pickle.loads(pickle.dumps(env))):  # the class is module-level: it pickles
        assert twin.unwrapped.causal_factors == env.unwrapped.causal_factors
        a = np.array([0.5, -0.5], np.float32)
        np.testing.assert_array_equal(twin.step(a)[0], copy.deepcopy(env).step(a)[0])


def test_a_gymnasium_class_with_named_factors_is_its_base_env_at_nominal():
    Hopper = causal_mujoco_env(HopperEnv, ["mass", "mass:foot", "friction:foot_geom", "damping:thigh_joint"],
                               name="Hopper")
    ours, base = Hopper(reset_noise_scale=0.01), gym.make("Hopper-v5", reset_noise_scale=0.01).unwrapped
    np.testing.assert_array_equal(ours.reset(seed=4)[0], base.reset(seed=4)[0])
    rng = np.random.default_rng(4)
    for _ in range(30):
        a = rng.uniform(-1, 1, 3).astype(np.float32)
        r1, r2 = ours.step(a), base.step(a)
        np.testing.assert_array_equal(r1[0], r2[0])
        assert r1[1] == r2[1]
    heavy = Hopper(do={"mass:foot": 3.0})
    foot = heavy.model.body("foot").id
    assert heavy.model.body_mass[foot] == pytest.approx(3.0 * base.model.body_mass[foot])
    assert heavy.reset(seed=0)[1]["causal_factors"]["mass:foot"] == pytest.approx(3.0)


def test_unknown_names_are_refused_with_the_models_names():
    with pytest.raises(ValueError, match=r"no body named 'torsoo'.*'torso', 'thigh', 'shin'"):
        causal_mujoco_env(TWO_LINK_LEG_XML, ["mass:torsoo"])
    with pytest.raises(ValueError, match=r"no joint named 'ankle'.*'hip', 'knee'"):
        causal_mujoco_env(TWO_LINK_LEG_XML, ["damping:ankle"])
    with pytest.raises(ValueError, match=r"no actuator named 'hip'.*'hip_motor', 'knee_motor'"):
        causal_mujoco_env(TWO_LINK_LEG_XML, ["actuator_strength:hip"])
    with pytest.raises(ValueError, match="nothing to scale"):  # the slides have no damping
        causal_mujoco_env(TWO_LINK_LEG_XML, ["damping:slide_x"])
    with pytest.raises(ValueError, match="kind one of"):
        causal_mujoco_env(TWO_LINK_LEG_XML, ["size:torso"])
    with pytest.raises(ValueError, match="the model's value is 0"):  # Pusher has no gravity
        causal_mujoco_env(PusherEnv, ["gravity"], name="P")()
    with pytest.raises(ValueError, match="no geom named 'toe'"):  # a class is checked when built
        causal_mujoco_env(HopperEnv, ["friction:toe"], name="H")()
    # refused interventions name the model's bodies and change nothing
    env = gym.make(ENV_ID)
    env.reset(seed=0)
    env.step(np.array([1.0, 1.0], np.float32))
    before, sim, factors = fields(env), state(env), env.unwrapped.causal_factors
    for do in ({"mass:shin": 2.0}, {"mass:thigh": 99.0}, {"damping:hip": float("nan")}):
        with pytest.raises(ValueError, match="bodies: \\['world', 'torso', 'thigh', 'shin'\\]|bounds|finite"):
            env.reset(options={"do": do})
        with pytest.raises(ValueError):
            env.unwrapped.intervene(do)
    np.testing.assert_array_equal(state(env), sim)
    assert env.unwrapped.causal_factors == factors
    for key, value in fields(env).items():
        np.testing.assert_array_equal(value, before[key], err_msg=key)


def test_named_factor_bounds_and_overlaps():
    spec = named_factor("mass:thigh", 0.5, 2.0)
    assert (spec.low, spec.high, spec.nominal, spec.unit) == (0.5, 2.0, 1.0, "x nominal")
    Leg = causal_mujoco_env(TWO_LINK_LEG_XML, [spec], name="Leg")
    with pytest.raises(ValueError, match="bounds"):
        Leg(do={"mass:thigh": 3.0})
    with pytest.raises(ValueError, match="distinct"):
        causal_mujoco_env(TWO_LINK_LEG_XML, ["mass", "mass"])
    with pytest.raises(ValueError, match="nominal must be 1.0"):
        causal_mujoco_env(TWO_LINK_LEG_XML, [FactorSpec("mass:shin", 2.0, 0.1, 5.0, "x nominal", "shin mass")])


def test_a_galilai_detector_fits_and_detects_on_the_users_robot():
    dist = TaskDistribution(ENV_ID, {"mass:thigh": (0.5, 2.0)})
    det = GalilAIDetector(search=CEMConfig(n_plans=4, n_iterations=1), k=2, progress=False,
                          verdict="paper").fit(dist.grid_envs(3), seed=0)
    assert det.fitted.backend.name == "mujoco"
    d = det.detect(gym.make(ENV_ID, do={"gravity": -20.0}))
    assert isinstance(d.is_ootd, bool) and np.isfinite(d.score) and len(d.info["labels"]) == 3


def test_the_pnn_baseline_fits_and_detects_on_the_users_robot():
    import torch

    from galilai_detect import PNNDetector

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        det = PNNDetector(search=CEMConfig(n_plans=4, n_iterations=1), ensemble_size=2, hidden_sizes=(16, 16),
                          epochs=2, calibration_seeds=1, calibration_envs=2, progress=False, verdict="paper")
        det.fit(TaskDistribution(ENV_ID, {"mass:thigh": (0.5, 2.0)}).grid_envs(3), seed=0)
        d = det.detect(gym.make(ENV_ID, do={"gravity": -20.0}))
    finally:
        torch.set_num_threads(threads)
    assert isinstance(d.is_ootd, bool) and np.isfinite(d.score)


def test_wind_blows_a_models_own_fluid_and_air_only_in_a_vacuum():
    from gymnasium.envs.mujoco.swimmer_v5 import SwimmerEnv

    Swimmer = causal_mujoco_env(SwimmerEnv, ["wind"], name="Swimmer")
    water = Swimmer(do={"wind": 2.0}).model.opt
    assert (water.density, water.viscosity, water.wind[0]) == (4000.0, 0.1, 2.0)
    air = TwoLinkLeg(do={"mass": 1.0}).model.opt  # a vacuum: air flows only while the wind blows
    assert air.density == 0.0
    Windy = causal_mujoco_env(TWO_LINK_LEG_XML, ["wind"], name="Windy")
    assert Windy(do={"wind": 2.0}).model.opt.density > 0 and Windy(do={"wind": 0.0}).model.opt.density == 0.0


def test_the_benchmark_harness_runs_a_sweep_on_the_users_robot(tmp_path):
    from bench_fakes import ok_rows

    from galilai_detect.bench import DetectorSpec, Sweep, run_sweep

    detector = DetectorSpec("galilai", {"search": {"n_plans": 4, "n_iterations": 1}, "verdict": "paper", "k": 2})
    sweep = Sweep(name="two-link-leg", env_id=ENV_ID, seen_factor="mass:thigh", train_values=(0.5, 1.0, 1.5),
                  seen_test_values=(0.8,), unseen_factor="gravity", unseen_values=(-9.81, -25.0), nominal=-9.81,
                  detectors=(detector,), seeds=(0,))
    run_sweep(sweep, tmp_path, executor="inline", progress=False)
    rows = ok_rows(tmp_path, sweep, 2)
    assert {r["unseen_value"] for r in rows} == {-9.81, -25.0}
