"""Reference transfer policies: one trained Stable-Baselines3 policy per locomotion robot.

Each policy was trained with ``benchmarks/train_reference_policies.py`` (PPO, 1M steps; HalfCheetah
with RL Zoo's tuned hyperparameters, Hopper and Walker2d with SB3's PPO defaults, a linearly
annealed learning rate and the weights of their best evaluation over the training range; the
record of each is ``policy.training``) on the randomised training distribution of the shipped
panes: body masses drawn uniformly in 0.2-2.0 x nominal at every reset. The files ship in the package
(``galilai_detect/policies/data/<robot>/``), so loading needs no download::

    from galilai_detect import policies

    policy = policies.load("GalilAI/Hopper-v0")
    policy.model           # the SB3 PPO model (acts on normalised observations)
    policy.distribution    # its TaskDistribution: fit detectors on exactly this
    action, _ = policy.predict(obs)   # normalises the raw observation first, deterministic by default

The model was trained behind SB3's ``VecNormalize``; its observation statistics are stored beside
it (``obs_norm.npz``) and frozen here. :meth:`ReferencePolicy.predict` applies them, so it takes the
env's raw observations; :meth:`ReferencePolicy.vec_normalize` wraps a VecEnv for SB3 code that wants
the model itself (``evaluate_policy(policy.model, policy.vec_normalize(venv))``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from galilai_envs import TaskDistribution

__all__ = ["ReferencePolicy", "available", "load", "DATA"]

#: Where the policy directories live (one per robot).
DATA = Path(__file__).parent / "data"
_ROBOTS = {"GalilAI/Hopper-v0": "hopper", "GalilAI/Walker2d-v0": "walker2d", "GalilAI/HalfCheetah-v0": "halfcheetah"}


@dataclass(frozen=True)
class ReferencePolicy:
    """A trained policy, its observation normaliser and the distribution it was trained on.

    Attributes:
        model: The Stable-Baselines3 model (PPO); it expects normalised observations.
        distribution: The training distribution (:class:`~galilai_envs.TaskDistribution`).
        obs_mean: Running mean of the training observations.
        obs_var: Running variance of the training observations.
        clip_obs: Normalised observations are clipped to ``[-clip_obs, clip_obs]``.
        epsilon: Added to the variance before its square root.
        training: The training record (hyperparameters, seed, wall time, learning curve).
    """

    model: Any
    distribution: TaskDistribution
    obs_mean: np.ndarray
    obs_var: np.ndarray
    clip_obs: float
    epsilon: float
    training: dict[str, Any]

    @property
    def env_id(self) -> str:
        """The registered id of the robot the policy acts in."""
        return self.distribution.env_id

    def normalize(self, obs: np.ndarray) -> np.ndarray:
        """Raw observation(s) -> what the model was trained on (as SB3's VecNormalize, frozen)."""
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape[-1:] != self.obs_mean.shape:
            raise ValueError(f"{self.env_id}'s policy takes observations of shape {self.obs_mean.shape}, "
                             f"got {obs.shape}")
        x = (obs - self.obs_mean) / np.sqrt(self.obs_var + self.epsilon)
        return np.clip(x, -self.clip_obs, self.clip_obs).astype(np.float32)

    def predict(self, obs: np.ndarray, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, Any]:
        """SB3's ``predict`` on raw observations (one or a batch); deterministic unless asked."""
        return self.model.predict(self.normalize(obs), state=state, episode_start=episode_start,
                                  deterministic=deterministic)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """``obs -> action``, deterministic: the form the passive monitors' episode collection takes."""
        return self.predict(obs)[0]

    def vec_normalize(self, venv: Any) -> Any:
        """``venv`` behind a frozen SB3 ``VecNormalize`` holding this policy's statistics."""
        from stable_baselines3.common.vec_env import VecNormalize

        wrapped = VecNormalize(venv, training=False, norm_obs=True, norm_reward=False, clip_obs=self.clip_obs,
                               epsilon=self.epsilon)
        wrapped.obs_rms.mean = self.obs_mean.copy()
        wrapped.obs_rms.var = self.obs_var.copy()
        return wrapped


def available() -> list[str]:
    """The env ids with a shipped reference policy."""
    return [env_id for env_id, robot in _ROBOTS.items() if (DATA / robot / "policy.zip").is_file()]


def load(env_id: str) -> ReferencePolicy:
    """The shipped reference policy of ``env_id`` (e.g. ``"GalilAI/Hopper-v0"``), on the CPU.

    Each call loads a fresh copy (about 0.1 s), so training or editing one leaves the others alone.

    Raises:
        ValueError: ``env_id`` has no reference policy (the message lists the ones that do).
        ImportError: stable-baselines3 is not installed (``pip install "galilai[sb3]"``).
    """
    if env_id not in _ROBOTS or not (DATA / _ROBOTS[env_id] / "policy.zip").is_file():
        raise ValueError(f"no reference policy for {env_id!r}; available: {available()}")
    return _load(_ROBOTS[env_id])


def _load(robot: str) -> ReferencePolicy:
    try:
        from stable_baselines3 import PPO
    except ImportError as e:  # an optional dependency
        raise ImportError('the reference policies need stable-baselines3: pip install "galilai[sb3]"') from e
    folder = DATA / robot
    model = PPO.load(folder / "policy.zip", device="cpu")
    norm = np.load(folder / "obs_norm.npz")
    dist = TaskDistribution.from_json((folder / "distribution.json").read_text())
    training = json.loads((folder / "training.json").read_text())
    return ReferencePolicy(model, dist, norm["mean"].astype(np.float64), norm["var"].astype(np.float64),
                           float(norm["clip_obs"]), float(norm["epsilon"]), training)
