"""Closed-loop experiments: the MuJoCo backend runs a policy between steps; TriFinger's force pushes."""

from __future__ import annotations

import importlib.util

import gymnasium as gym
import numpy as np
import pytest

import galilai_envs  # noqa: F401
from galilai_detect.backends import MujocoBackend, ProcessPoolBackend, StepLoopBackend
from galilai_detect.galilai.planner import expand_plan

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")
needs_trifinger = pytest.mark.skipif(importlib.util.find_spec("robot_properties_fingers") is None,
                                     reason="the TriFinger robot files are not installed")


def hopper(**do) -> gym.Env:
    return gym.make("GalilAI/Hopper-v0", do=do, reset_noise_scale=0.0, terminate_when_unhealthy=False)


def params(plans: int = 3, steps: int = 30, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (plans, steps, 3))


def test_a_policy_that_replays_its_params_is_the_open_loop_rollout():
    copies = [MujocoBackend.copy_env(hopper(mass=m)) for m in (0.6, 1.4)]
    acts = params()
    with MujocoBackend(copies) as backend:
        open_loop = backend.rollout(acts)
        closed = backend.rollout_closed_loop(lambda frames, p, t: p, acts)
    assert closed.obs.shape == open_loop.obs.shape and closed.valid.all()
    np.testing.assert_array_equal(closed.initial, open_loop.initial)
    # equal but for the contact solver's warm start, which a closed-loop step starts from zero
    np.testing.assert_allclose(closed.obs, open_loop.obs, rtol=0, atol=1e-6)


def test_the_policy_sees_each_copy_s_last_frame_and_its_own_row():
    copies = [MujocoBackend.copy_env(hopper(mass=m)) for m in (0.6, 1.4)]
    seen: list[np.ndarray] = []

    def policy(frames: np.ndarray, p: np.ndarray, t: int) -> np.ndarray:
        seen.append(frames.copy())
        return 0.5 * np.tanh(frames[:, 2:5]) + 0.1 * p  # feedback on the joint angles

    with MujocoBackend(copies) as backend:
        traj = backend.rollout_closed_loop(policy, params(2, 12))
    rows = traj.obs.reshape(4, 12, -1)  # row = plan * copies + copy
    np.testing.assert_array_equal(seen[0], traj.initial.reshape(4, -1))
    for t in range(1, 12):
        np.testing.assert_array_equal(seen[t], rows[:, t - 1])
    assert not np.allclose(traj.obs[:, 0], traj.obs[:, 1])  # the copies differ, and so do their actions


def test_the_step_loop_runs_a_closed_loop_policy_like_the_mujoco_backend():
    envs = [hopper(mass=m) for m in (0.6, 1.4)]

    def policy(frames: np.ndarray, p: np.ndarray, t: int) -> np.ndarray:
        return np.clip(-2.0 * frames[:, -3:] + p, -1, 1)  # the hinge velocities: last in both layouts

    with MujocoBackend([MujocoBackend.copy_env(e) for e in envs]) as fast:
        batched = fast.rollout_closed_loop(policy, params(2, 20))
    with StepLoopBackend([StepLoopBackend.copy_env(e) for e in envs]) as slow:
        looped = slow.rollout_closed_loop(policy, params(2, 20))
    # Hopper's own observation is the state without the root's x: frames 1: of the MuJoCo backend's
    assert looped.valid.all() and looped.obs.shape == (2, 2, 20, 11)
    np.testing.assert_allclose(looped.obs, batched.obs[..., 1:], atol=1e-6)


def test_closed_loop_results_do_not_depend_on_the_thread_count():
    copies = [MujocoBackend.copy_env(hopper(mass=m)) for m in (0.5, 1.0, 1.5)]

    def policy(frames: np.ndarray, p: np.ndarray, t: int) -> np.ndarray:
        return np.clip(-2.0 * frames[:, 8:11] + p, -1, 1)

    with MujocoBackend(copies, n_workers=1) as one, MujocoBackend(copies, n_workers=2) as two:
        np.testing.assert_array_equal(one.rollout_closed_loop(policy, params(4)).obs,
                                      two.rollout_closed_loop(policy, params(4)).obs)


def replay(frames: np.ndarray, p: np.ndarray, t: int) -> np.ndarray:
    return p  # module level: it pickles to worker processes


def test_bad_params_or_policy_output_raise():
    copies = [MujocoBackend.copy_env(hopper()) for _ in range(2)]
    with MujocoBackend(copies) as backend:
        with pytest.raises(ValueError, match="plans, steps, param_dim"):
            backend.rollout_closed_loop(lambda f, p, t: p, np.zeros((3, 9)))
        with pytest.raises(ValueError, match="shape"):
            backend.rollout_closed_loop(lambda f, p, t: p[:, :2], params())
        # a policy that returns NaN for a row: the row is run with finite controls and the others go on
        traj = backend.rollout_closed_loop(lambda f, p, t: np.where(np.arange(len(p))[:, None] == 0, np.nan, p),
                                           params(1, 5))
        assert np.isfinite(traj.obs).all()


def test_the_process_pool_splits_closed_loop_plans_over_its_workers_as_the_step_loop_runs_them():
    envs = [hopper(mass=m) for m in (0.6, 1.4)]
    acts = params(3, 12)
    with StepLoopBackend([StepLoopBackend.copy_env(e) for e in envs]) as loop:
        expected = loop.rollout_closed_loop(replay, acts)
    copies = [ProcessPoolBackend.copy_env(e) for e in envs]
    for workers in (1, 2):
        with ProcessPoolBackend(copies, n_workers=workers) as pool:
            got = pool.rollout_closed_loop(replay, acts)
            np.testing.assert_array_equal(got.obs, expected.obs)
            np.testing.assert_array_equal(got.valid, expected.valid)
    with ProcessPoolBackend(copies, n_workers=2) as pool:
        with pytest.raises(ValueError, match="must pickle"):
            pool.rollout_closed_loop(lambda f, p, t: p, acts)  # a lambda cannot reach a worker
        with pytest.raises(ValueError, match="plans, steps, param_dim"):
            pool.rollout_closed_loop(replay, np.zeros((3, 9)))


# -- TriFinger's force pushes ------------------------------------------------------------------------
def trifinger(**do) -> gym.Env:
    return gym.make("GalilAI/TriFingerPush-v0", engine="mujoco", do=do)


def pushes_of(angle: float, force: float, height: float = 0.02, n: int = 2) -> np.ndarray:
    return np.tile([angle, force, height], (1, n, 1))


def cube_travel(traj_obs: np.ndarray) -> np.ndarray:
    xy = traj_obs[..., 9:11]  # the cube's position in the MuJoCo backend's frames
    return np.linalg.norm(xy - xy[..., :1, :], axis=-1).max(axis=-1)


@needs_trifinger
def test_a_push_meets_the_cube_at_every_size_and_a_heavier_cube_moves_less():
    from galilai_envs.trifinger_pushes import TriFingerPushes

    specs = [(0.5, 0.05), (0.5, 0.065), (0.5, 0.085), (0.3, 0.065), (0.9, 0.065)]
    copies = [MujocoBackend.copy_env(trifinger(block_mass=m, block_size=s)) for m, s in specs]
    pushes = TriFingerPushes()
    with MujocoBackend(copies) as backend:
        traj = backend.rollout_closed_loop(pushes.mujoco_policy(copies[0].model, 60),
                                           expand_plan(pushes_of(0.0, 0.6), 60))
    assert traj.valid.all()
    travel = cube_travel(traj.obs)[0]  # metres, per env
    small, nominal, large, light, heavy = travel
    assert min(small, nominal, large) > 0.01  # the push finds the cube whatever its size
    assert max(small, nominal, large) < 1.6 * min(small, nominal, large)
    assert light > 1.3 * nominal and heavy < 0.75 * nominal


@needs_trifinger
def test_push_torques_are_bounded_and_depend_only_on_what_is_observed():
    from galilai_envs.trifinger_pushes import PUSH_HIGH, PUSH_LOW, TriFingerPushes

    pushes = TriFingerPushes()
    rng = np.random.default_rng(0)
    joints = np.tile([0.0, 1.0, -2.0], (8, 3)) + rng.normal(0, 0.2, (8, 9))
    velocities, cube = rng.normal(0, 1.0, (8, 9)), np.c_[rng.uniform(-0.05, 0.05, (8, 2)), np.full(8, 0.03)]
    plan = rng.uniform(PUSH_LOW, PUSH_HIGH, (8, 3))
    for phase in (0.1, 0.4, 0.8):
        out = pushes.torques(joints, velocities, cube, plan, phase)
        assert out.shape == (8, 9) and np.isfinite(out).all() and np.abs(out).max() <= 1.0
        np.testing.assert_array_equal(out, TriFingerPushes().torques(joints, velocities, cube, plan, phase))
        for i in (0, 5):  # each robot's torques are its own, whatever else is in the batch
            row = pushes.torques(joints[i:i + 1], velocities[i:i + 1], cube[i:i + 1], plan[i:i + 1], phase)
            np.testing.assert_allclose(row[0], out[i], rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="positive"):
        TriFingerPushes(kp=0.0)
    with pytest.raises(ValueError, match="4 frames"):
        pushes.mujoco_policy(MujocoBackend.copy_env(trifinger()).model, 3)


@needs_trifinger
def test_a_detector_runs_pushes_by_backend_name_and_saves_them(tmp_path):
    from galilai_detect import CEMConfig, GalilAIDetector
    from galilai_detect.backends import TriFingerPushBackend, backend_for
    from galilai_envs.trifinger_pushes import PUSH_HIGH, PUSH_LOW

    assert backend_for(trifinger(), "mujoco-push") is TriFingerPushBackend
    assert backend_for(trifinger()) is MujocoBackend  # the fastest backend; detectors choose pushes (below)
    with pytest.raises(ValueError, match="cannot run"):
        backend_for(hopper(), "mujoco-push")
    tiny = CEMConfig(n_plans=4, n_iterations=1, n_actions=2, hold=99)  # two pushes per experiment
    det = GalilAIDetector(search=tiny, detect_search=tiny, backend="mujoco-push", verdict="paper", k=2,
                          progress=False, n_threads=1)
    det.fit([trifinger(block_size=s) for s in (0.05, 0.065, 0.08)], seed=0)
    plan = det.experiment.plan
    assert plan.shape == (2, 3) and (plan >= PUSH_LOW).all() and (plan <= PUSH_HIGH).all()
    test_env = trifinger(block_size=0.06, block_mass=0.9)
    first = det.detect(test_env)
    det.save(tmp_path / "pushes")
    again = GalilAIDetector.load(tmp_path / "pushes")
    assert again.backend == "mujoco-push"
    assert again.detect(test_env).score == first.score


@needs_trifinger
def test_the_calibrated_verdict_pushes_trifinger_by_default_and_the_paper_keeps_its_torques():
    from galilai_detect import CEMConfig, GalilAIDetector, PNNDetector
    from galilai_detect.backends import TriFingerPushBackend, push_backend_for

    assert push_backend_for(trifinger()) == "mujoco-push" and push_backend_for(hopper()) is None
    tiny = CEMConfig(n_plans=4, n_iterations=1, n_actions=2, hold=99)
    train = [trifinger(block_size=s) for s in (0.05, 0.065, 0.08)]
    probes = [trifinger(block_size=s) for s in np.linspace(0.05, 0.08, 19)]

    def fitted(**kw) -> type:
        det = GalilAIDetector(search=tiny, k=2, progress=False, n_threads=1, guarantee="marginal", **kw)
        return det.fit(train, seed=0, probe_envs=None if kw.get("verdict") == "paper" else probes).fitted.backend

    assert fitted() is TriFingerPushBackend
    assert fitted(verdict="paper") is MujocoBackend  # the paper's method, reproducible by name
    assert fitted(backend="mujoco") is MujocoBackend  # open-loop torques under the calibrated verdict
    assert GalilAIDetector(search=tiny, progress=False, n_threads=1).fit([hopper(), hopper(mass=1.5)],
                                                                         seed=0).fitted.backend is MujocoBackend
    assert PNNDetector(verdict="paper")._backend_for(train[0]) is MujocoBackend  # the PNN's paper method too


@needs_trifinger
def test_a_push_keeps_the_parameters_of_its_first_step():
    from galilai_detect.backends import TriFingerPushBackend
    from galilai_detect.backends.push_backend import PUSH_FRAMES

    copies = [MujocoBackend.copy_env(trifinger(block_size=s)) for s in (0.05, 0.08)]
    two = np.array([[[0.5, 0.8, 0.02], [2.0, 0.3, 0.015]]])
    six = np.repeat(two, 3, axis=1).copy()
    six[0, [1, 2, 4, 5]] = [-1.0, 1.1, 0.025]  # pieces inside a push: never read
    with TriFingerPushBackend(copies) as backend:
        a = backend.rollout(expand_plan(two, PUSH_FRAMES))
        b = backend.rollout(expand_plan(six, PUSH_FRAMES // 3))
        with pytest.raises(ValueError, match="finite"):
            backend.rollout(np.full((1, 5, 3), np.nan))
    np.testing.assert_array_equal(a.obs, b.obs)


@needs_trifinger
def test_a_closed_loop_policy_sees_the_held_observations_the_robot_sees():
    copies = [MujocoBackend.copy_env(trifinger(perception_frequency=f)) for f in (1.0, 0.5)]
    seen: list[np.ndarray] = []

    def policy(frames: np.ndarray, p: np.ndarray, t: int) -> np.ndarray:
        seen.append(frames.copy())
        return np.clip(p - 0.5 * frames[:, 9:18], -1, 1)  # feedback on the joint velocities

    with MujocoBackend(copies) as backend:
        traj = backend.rollout_closed_loop(policy, np.random.default_rng(0).uniform(-1, 1, (1, 8, 9)))
    for t in range(1, 8):
        np.testing.assert_array_equal(seen[t], traj.obs[0, :, t - 1])
    held = traj.obs[0, 1]
    np.testing.assert_array_equal(held[1], held[2])  # at half the rate, every other frame repeats
    assert not np.array_equal(traj.obs[0, 0, 1], traj.obs[0, 0, 2])


@needs_trifinger
def test_stepped_pushes_match_the_batched_ones_and_run_on_pybullet():
    pytest.importorskip("pybullet")
    from galilai_detect.backends import PybulletPushBackend, TriFingerPushBackend, backend_for
    from galilai_detect.backends.push_backend import PUSH_FRAMES

    plan = expand_plan(np.array([[[0.3, 0.7, 0.02]]]), PUSH_FRAMES)  # one push
    envs = [trifinger(block_mass=m) for m in (0.5, 0.9)]
    with TriFingerPushBackend([TriFingerPushBackend.copy_env(e) for e in envs]) as batched:
        fast = batched.rollout(plan)
    with PybulletPushBackend([PybulletPushBackend.copy_env(e) for e in envs]) as looped:
        slow = looped.rollout(plan)
    # the same controller and physics: the batched run differs by the reset's starting state and
    # the solver's warm start only, so the cube travels about as far
    np.testing.assert_allclose(cube_travel(fast.obs), cube_travel(slow.obs[..., 9:]), rtol=0.3)

    bullet = [gym.make("GalilAI/TriFingerPush-v0", do={"block_mass": m}) for m in (0.3, 0.9)]
    assert backend_for(bullet[0], "pybullet-push") is PybulletPushBackend
    with pytest.raises(ValueError, match="cannot run"):
        backend_for(bullet[0], "mujoco-push")
    two_plans = np.concatenate([plan, expand_plan(np.array([[[-2.0, 1.0, 0.015]]]), PUSH_FRAMES)])
    copies = [PybulletPushBackend.copy_env(e) for e in bullet]
    with PybulletPushBackend(copies, n_workers=2) as backend, PybulletPushBackend(copies, n_workers=1) as one:
        traj = backend.rollout(two_plans)
        np.testing.assert_array_equal(traj.obs, one.rollout(two_plans).obs)  # one plan per worker, or both here
    assert traj.valid.all() and traj.obs.shape == (2, 2, PUSH_FRAMES, 31)
    xy = traj.obs[0, :, :, 18:20]  # the cube's position in the envs' own observations
    light, heavy = np.linalg.norm(xy - xy[:, :1], axis=-1).max(axis=-1)
    assert light > 0.01 and heavy < 0.75 * light
