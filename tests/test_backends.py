"""Experiment backends: batched rollouts equal stepping the env; instability is marked, not fatal."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import galilai_envs  # noqa: F401
from galilai_detect.backends import MujocoBackend, StepLoopBackend, backend_for


def hopper(**do) -> gym.Env:
    return gym.make("GalilAI/Hopper-v0", do=do, reset_noise_scale=0.0, terminate_when_unhealthy=False)


def actions(plans: int = 3, steps: int = 25, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1, 1, (plans, steps, 3))


def test_backend_choice():
    assert backend_for(gym.make("GalilAI/Hopper-v0")) is MujocoBackend
    assert backend_for(gym.make("Pendulum-v1")) is StepLoopBackend
    with pytest.raises(ValueError, match="Box"):
        backend_for(gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match="unknown backend"):
        backend_for(gym.make("Pendulum-v1"), "warp")
    with pytest.raises(ValueError, match="cannot run"):
        backend_for(gym.make("Pendulum-v1"), "mujoco")


def test_mujoco_rollout_equals_stepping_the_env():
    envs = [hopper(), hopper(mass=1.7, gravity_x=3.0)]
    acts = actions()
    with MujocoBackend([MujocoBackend.copy_env(e) for e in envs]) as backend:
        traj = backend.rollout(acts)
    assert traj.obs.shape == (3, 2, 25, 12) and traj.valid.all() and traj.initial.shape == (3, 2, 12)
    for e, env in enumerate(envs):
        for p in range(3):
            env.reset(seed=0)
            base = env.unwrapped
            np.testing.assert_array_equal(traj.initial[p, e], np.concatenate([base.data.qpos, base.data.qvel]))
            for t in range(25):
                base.step(acts[p, t].astype(np.float32))
                np.testing.assert_array_equal(traj.obs[p, e, t], np.concatenate([base.data.qpos, base.data.qvel]))


def test_copies_are_independent_of_the_env_and_its_episode():
    env = hopper(gravity=-5.0)
    env.reset(seed=0)
    copy_ = MujocoBackend.copy_env(env)
    before = env.unwrapped.data.qpos.copy()
    env.unwrapped.model.opt.gravity[2] = -1.0  # later changes to the env do not leak into the copy
    assert copy_.model.opt.gravity[2] == -5.0
    with MujocoBackend([copy_]) as backend:
        backend.rollout(actions(1))
    np.testing.assert_array_equal(env.unwrapped.data.qpos, before)


def test_results_do_not_depend_on_the_thread_count():
    copies = [MujocoBackend.copy_env(hopper(mass=m)) for m in (0.5, 1.0, 1.5)]
    with MujocoBackend(copies, n_workers=1) as one, MujocoBackend(copies, n_workers=2) as two:
        np.testing.assert_array_equal(one.rollout(actions(5)).obs, two.rollout(actions(5)).obs)


def test_diverging_rollout_is_marked_invalid_not_raised(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo logs the divergence warning to MUJOCO_LOG.TXT in the cwd
    good, bad = MujocoBackend.copy_env(hopper()), MujocoBackend.copy_env(hopper())
    bad.model.opt.timestep = 0.5  # far beyond stability: MuJoCo resets the simulation mid-rollout
    with MujocoBackend([good, bad]) as backend:
        traj = backend.rollout(actions(2, 40))
    assert traj.valid[:, 0].all() and not traj.valid[:, 1].any()


def test_mismatched_envs_and_actions_raise():
    with pytest.raises(ValueError, match="differ"):
        MujocoBackend([MujocoBackend.copy_env(gym.make("GalilAI/Hopper-v0")),
                       MujocoBackend.copy_env(gym.make("GalilAI/Walker2d-v0"))])
    with MujocoBackend([MujocoBackend.copy_env(hopper())]) as backend:
        with pytest.raises(ValueError, match="shape"):
            backend.rollout(np.zeros((2, 10, 4)))
        with pytest.raises(ValueError, match="finite"):
            backend.rollout(np.full((1, 10, 3), np.nan))


def test_step_loop_backend_runs_any_box_env():
    envs = [gym.make("Pendulum-v1", g=g) for g in (5.0, 10.0)]
    with StepLoopBackend([StepLoopBackend.copy_env(e) for e in envs]) as backend:
        traj = backend.rollout(np.random.default_rng(0).uniform(-2, 2, (2, 15, 1)))
        again = backend.rollout(np.random.default_rng(0).uniform(-2, 2, (2, 15, 1)))
    assert traj.obs.shape == (2, 2, 15, 3) and traj.valid.all()
    np.testing.assert_array_equal(traj.obs, again.obs)  # every experiment starts from the same reset
    assert not np.allclose(traj.obs[:, 0], traj.obs[:, 1])  # gravity shows


def test_step_loop_holds_the_last_observation_after_termination():
    env = gym.make("GalilAI/Hopper-v0")  # terminates when it falls
    with StepLoopBackend([StepLoopBackend.copy_env(env)]) as backend:
        traj = backend.rollout(np.ones((1, 200, 3)))
    obs = traj.obs[0, 0]
    assert np.array_equal(obs[-1], obs[-2]) and traj.valid.all()


def test_process_pool_equals_the_step_loop_whatever_the_split():
    from galilai_detect.backends import ProcessPoolBackend
    envs = [gym.make("Pendulum-v1", g=g) for g in (5.0, 10.0, 15.0)]
    acts = np.random.default_rng(1).uniform(-2, 2, (5, 12, 1))
    with StepLoopBackend([StepLoopBackend.copy_env(e) for e in envs]) as loop:
        expected = loop.rollout(acts)
    for workers in (1, 2):
        with ProcessPoolBackend([ProcessPoolBackend.copy_env(e) for e in envs], n_workers=workers) as pool:
            got = pool.rollout(acts)
            np.testing.assert_array_equal(got.obs, expected.obs)
            np.testing.assert_array_equal(got.initial, expected.initial)
            np.testing.assert_array_equal(pool.rollout(acts[:1]).obs, expected.obs[:1])  # pool is reused


def test_pybullet_envs_run_in_the_process_pool_like_the_step_loop():
    pytest.importorskip("pybullet")
    from galilai_detect.backends import ProcessPoolBackend
    envs = [gym.make("GalilAI/TriFingerPush-v0", do={"damping": d}) for d in (0.1, 1.5)]
    assert backend_for(envs[0]) is ProcessPoolBackend
    acts = np.random.default_rng(2).uniform(-1, 1, (3, 8, 9))
    with StepLoopBackend([StepLoopBackend.copy_env(e) for e in envs]) as loop:
        expected = loop.rollout(acts)
    with ProcessPoolBackend([ProcessPoolBackend.copy_env(e) for e in envs], n_workers=2) as pool:
        got = pool.rollout(acts)
    np.testing.assert_array_equal(got.obs, expected.obs)
    assert got.valid.all() and not np.array_equal(got.obs[:, 0], got.obs[:, 1])


@pytest.mark.parametrize("backend", [MujocoBackend, StepLoopBackend])
def test_a_signature_mismatch_names_the_fields_that_differ(backend):
    from galilai_detect.backends.base import signature_mismatch

    hopper, walker = (backend.signature(backend.copy_env(gym.make(f"GalilAI/{robot}-v0"))) for robot in ("Hopper", "Walker2d"))
    message = signature_mismatch(walker, hopper)
    assert message.startswith("the test env's spaces differ from those of the training envs: ")
    assert "action low (-1.0, -1.0, -1.0, -1.0, -1.0, -1.0) vs (-1.0, -1.0, -1.0)" in message
    assert ("nu (actuators) 6 vs 3" if backend is MujocoBackend else "action shape (6,) vs (3,)") in message
    assert "backend" not in message and "control timing" not in message  # only what differs
    assert str(hopper) not in message  # no unlabelled tuple
