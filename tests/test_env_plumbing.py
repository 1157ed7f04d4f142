"""The plumbing every env shares: the mixin's reset and its episode hook, MuJoCo's full-state copies."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

import galilai_envs
from galilai_envs.factors import CausalFactorsMixin, FactorSpec, specs_by_name
from galilai_envs.locomotion import CausalHalfCheetahEnv, CausalHopperEnv, CausalMujocoMixin, CausalWalker2dEnv
from galilai_envs.mujoco_env import MujocoFactorsMixin


class NoisyStart(gym.Env):
    """A base env whose reset draws its start from ``np_random`` and counts its calls."""

    observation_space = spaces.Box(-np.inf, np.inf, (1,))
    action_space = spaces.Box(-1.0, 1.0, (1,))

    def __init__(self) -> None:
        self.resets: list[int | None] = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.resets.append(seed)
        return self.np_random.uniform(size=1), {"base": True}


class ToyEnv(CausalFactorsMixin, NoisyStart):
    """Causal factors written into a dict: the smallest simulator the mixin can drive."""

    factor_specs = specs_by_name(FactorSpec("gain", 1.0, 0.0, 2.0, "1", "a gain"))

    def __init__(self, **kwargs) -> None:
        super().__init__()
        self.sim: dict[str, float] = {}
        self._init_factors(**kwargs)

    def _write_factors(self, values):
        self.sim = dict(values)

    def _read_factors(self):
        return dict(self.sim)


def test_default_episode_hook_is_the_base_reset_unseeded_after_the_factor_draws():
    env = ToyEnv(do=None, randomize={"gain": (0.0, 2.0)})
    obs, info = env.reset(seed=3)
    assert env.resets == [None]  # the mixin seeded the generator; the base env must not reseed it
    assert info == {"base": True, "causal_factors": env.causal_factors}
    rng = np.random.default_rng(3)  # one stream: the factor draw first, then the base env's noise
    assert env.causal_factors["gain"] == rng.uniform(0.0, 2.0)
    np.testing.assert_array_equal(obs, rng.uniform(size=1))


def test_bad_options_raise_before_the_episode_starts():
    env = ToyEnv(do={"gain": 0.5}, randomize=None)
    with pytest.raises(ValueError, match="bounds"):
        env.reset(options={"do": {"gain": 9.0}})
    assert env.resets == [] and env.sim == {"gain": 0.5}


@pytest.mark.parametrize("cls", [CausalHopperEnv, CausalWalker2dEnv, CausalHalfCheetahEnv, *(
    getattr(galilai_envs.robots, f"Causal{name}Env") for name in galilai_envs.ROBOTS)], ids=lambda c: c.__name__)
def test_locomotion_envs_use_the_shared_plumbing(cls):
    assert issubclass(cls, CausalMujocoMixin) and issubclass(CausalMujocoMixin, MujocoFactorsMixin)
    assert cls.reset is CausalFactorsMixin.reset
    assert cls._get_sim_state is MujocoFactorsMixin._get_sim_state


def test_manipulation_envs_use_the_shared_reset():
    pytest.importorskip("pybullet", reason="the manipulation extra is not installed")
    pytest.importorskip("gymnasium_robotics", reason="the manipulation extra is not installed")
    from galilai_envs.fetch import CausalFetchPushEnv
    from galilai_envs.trifinger import TRIFINGER_FACTORS, CausalTriFingerPushEnv
    from galilai_envs.trifinger_factors import TRIFINGER_FACTORS as TABLE

    assert TRIFINGER_FACTORS is TABLE and CausalTriFingerPushEnv.factor_specs is TABLE
    for cls in (CausalFetchPushEnv, CausalTriFingerPushEnv):
        assert cls.reset is CausalFactorsMixin.reset
    assert issubclass(CausalFetchPushEnv, MujocoFactorsMixin)


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_fetch_copies_restore_the_mocap_target():
    pytest.importorskip("gymnasium_robotics", reason="the manipulation extra is not installed")
    import galilai_envs  # noqa: F401  (registers the ids)

    env = gym.make("GalilAI/FetchPush-v0").unwrapped
    env.reset(seed=2)
    for _ in range(3):
        env.step(np.array([1.0, -0.5, 0.3, 0.0], np.float32))  # moves the gripper's mocap body
    twin = copy.deepcopy(env)
    np.testing.assert_array_equal(twin.data.mocap_pos, env.data.mocap_pos)
    np.testing.assert_array_equal(twin.data.mocap_quat, env.data.mocap_quat)
