"""Scripted policies for passive monitoring: ``policy(obs) -> action``, built from an env.

A passive detector can only see a shift in the states the policy visits. A uniformly random
policy makes a MuJoCo robot fall within a few dozen steps and lie on the floor, where contacts
dominate the dynamics and a heavier body or a stronger gravity barely changes a transition. The
policies here keep the robot in states where the causal factors act on every step:

* ``"standing"`` (:func:`standing_policy`): a PD controller holding every actuated joint at its
  standing pose, plus Gaussian action noise. The robot stands on its feet, its joints carry the
  body's weight (so mass and gravity set the torques and the sag), and the noise moves it around
  that pose enough for a dynamics model to learn how it responds.
* ``"reference"`` (:func:`reference_policy`): the robot's shipped reference transfer policy
  (:mod:`galilai_detect.policies`, PPO trained on mass 0.2-2.0 x nominal), deterministic plus
  Gaussian action noise. The robot walks or runs, as it would under a user's policy: the states
  a monitor sees in deployment. Needs stable-baselines3.
* ``"random"`` (:func:`random_policy`): :class:`~galilai_detect.passive.RandomPolicy`, uniform
  actions, for reference.

Every factory takes the env and keyword settings and returns the policy, so a factory is also a
``"package.module:factory"`` spec for anything that builds a policy from an env. Build one by name
with :func:`make_policy`. Policies draw their noise from a generator of their own, seeded by
``seed``: the same seed and the same episodes give the same actions.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from galilai_detect.passive.transitions import RandomPolicy

__all__ = ["Policy", "PDPosePolicy", "NoisyPolicy", "POLICIES", "standing_policy", "reference_policy",
           "random_policy", "resolve_policy", "takes_seed", "make_policy"]

#: What a policy is: a callable from an observation to an action.
Policy = Callable[[Any], Any]


def _joint_indices(env: gym.Env) -> tuple[np.ndarray, np.ndarray]:
    """Observation indices of the actuated joints' positions and velocities of a MuJoCo env.

    The locomotion envs observe ``qpos`` without its first ``k`` entries (the x position, unless
    the env was made with ``exclude_current_positions_from_observation=False``) followed by ``qvel``.
    """
    u = env.unwrapped
    model = getattr(u, "model", None)
    if model is None or not hasattr(model, "actuator_trnid"):
        raise ValueError(f"a PD policy needs a MuJoCo env, got {type(u).__name__}")
    skip = 1 if getattr(u, "_exclude_current_positions_from_observation", True) else 0
    shape = getattr(env.observation_space, "shape", None)
    if shape != (model.nq - skip + model.nv,):
        raise ValueError(f"a PD policy needs observations of joint positions then velocities "
                         f"({model.nq - skip + model.nv} numbers), got shape {shape}")
    joints = model.actuator_trnid[:, 0]
    qpos, dof = model.jnt_qposadr[joints], model.jnt_dofadr[joints]
    if (qpos < skip).any():
        raise ValueError("an actuated joint's position is not in the observation")
    return qpos - skip, model.nq - skip + dof


def _nonnegative(name: str, value: Any) -> float:
    if not isinstance(value, (int, float, np.floating)) or isinstance(value, bool) or not np.isfinite(value) \
            or value < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return float(value)


class PDPosePolicy:
    """PD control of a MuJoCo robot's actuated joints towards a fixed pose, plus Gaussian noise.

    ``action = clip(kp (pose - q) - kd q' + noise * N(0, 1), low, high)`` with ``q`` and ``q'`` the
    actuated joints' angles and angular velocities read from the observation. Gains are in the
    actuator's control units per radian (Hopper's actuators multiply a control by 200 N m, so
    ``kp = 5`` is 1000 N m per radian). The noise is drawn from a generator of the policy's own.

    There is no balance feedback: the pose holds where the robot's feet support it. Hopper (whose
    foot reaches both behind and in front of the ankle) and HalfCheetah stand for whole episodes;
    Walker2d's feet reach only forward of the ankle, and it tips over after one to a few hundred
    steps.

    Args:
        env: A MuJoCo env observing joint positions then velocities (the locomotion robots).
        pose: Target angle of each actuated joint (default: all zero, the robots' standing pose).
        kp: Proportional gain (>= 0).
        kd: Derivative gain (>= 0).
        noise: Standard deviation of the Gaussian added to every control (>= 0).
        seed: Seed of the noise.

    Raises:
        ValueError: The env is not such an env, or a setting is out of range.
    """

    def __init__(self, env: gym.Env, *, pose: Sequence[float] | None = None, kp: float = 5.0, kd: float = 0.5,
                 noise: float = 0.1, seed: int | None = 0) -> None:
        space = env.action_space
        if not isinstance(space, gym.spaces.Box) or not (np.isfinite(space.low).all() and np.isfinite(space.high).all()):
            raise ValueError(f"a PD policy needs a bounded Box action space, got {space}")
        self.pos_index, self.vel_index = _joint_indices(env)
        n = len(self.pos_index)
        if space.shape != (n,):
            raise ValueError(f"{n} actuated joints but an action space of shape {space.shape}")
        target = np.zeros(n) if pose is None else np.asarray(pose, dtype=np.float64)
        if target.shape != (n,) or not np.isfinite(target).all():
            raise ValueError(f"pose must be {n} finite joint angles, got {pose!r}")
        self.pose = target
        self.kp, self.kd, self.noise = _nonnegative("kp", kp), _nonnegative("kd", kd), _nonnegative("noise", noise)
        self.low, self.high, self.dtype = space.low, space.high, space.dtype
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: Any) -> np.ndarray:
        o = np.asarray(obs, dtype=np.float64).reshape(-1)
        q, qd = o[self.pos_index], o[self.vel_index]
        u = self.kp * (self.pose - q) - self.kd * qd + self.noise * self.rng.standard_normal(len(q))
        return np.clip(u, self.low, self.high).astype(self.dtype)


def standing_policy(env: gym.Env, *, kp: float = 5.0, kd: float = 0.5, noise: float = 0.1,
                    seed: int | None = 0) -> PDPosePolicy:
    """A :class:`PDPosePolicy` holding the standing pose (every joint at 0) with noise 0.1."""
    return PDPosePolicy(env, kp=kp, kd=kd, noise=noise, seed=seed)


class NoisyPolicy:
    """A deterministic policy's action plus Gaussian noise, clipped to the action space.

    Args:
        act: The policy, ``obs -> action``.
        space: The env's (bounded ``Box``) action space.
        noise: Standard deviation of the Gaussian added to every action component (>= 0).
        seed: Seed of the noise.
    """

    def __init__(self, act: Callable[[Any], Any], space: gym.spaces.Box, noise: float, seed: int | None) -> None:
        self.act = act
        self.noise = _nonnegative("noise", noise)
        self.low, self.high, self.dtype = space.low, space.high, space.dtype
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: Any) -> np.ndarray:
        a = np.asarray(self.act(obs), dtype=np.float64)
        return np.clip(a + self.noise * self.rng.standard_normal(a.shape), self.low, self.high).astype(self.dtype)


def reference_policy(env: gym.Env, *, noise: float = 0.1, seed: int | None = 0) -> NoisyPolicy:
    """The shipped reference policy of ``env``'s robot (:func:`galilai_detect.policies.load`), with
    Gaussian action noise of standard deviation ``noise`` (0: the deterministic policy).

    Raises:
        ValueError: ``env`` is not one of the robots with a reference policy.
    """
    from galilai_detect import policies

    spec = getattr(env, "spec", None) or getattr(env.unwrapped, "spec", None)
    env_id = getattr(spec, "id", None)
    if env_id not in policies.available():
        raise ValueError(f"no reference policy for {env_id!r}; available: {policies.available()}")
    model = policies.load(env_id)
    return NoisyPolicy(lambda obs: model.predict(obs)[0], env.action_space, noise, seed)


def random_policy(env: gym.Env, *, seed: int | None = 0) -> RandomPolicy:
    """Uniform random actions in the env's action space (:class:`~galilai_detect.passive.RandomPolicy`)."""
    return RandomPolicy(env.action_space, seed=seed)


#: Built-in policies: name -> factory ``(env, **settings) -> policy``.
POLICIES: dict[str, Callable[..., Policy]] = {"standing": standing_policy, "reference": reference_policy,
                                              "random": random_policy}


def resolve_policy(name: str) -> Callable[..., Policy]:
    """The factory ``(env, **settings) -> policy`` that ``name`` names: a :data:`POLICIES` name or a
    ``"package.module:factory"`` (what sweep files name; the one rule for both).

    Raises:
        ValueError: Not a non-empty string, an unknown name, or a factory that cannot be imported.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"a policy name must be a non-empty string, got {name!r}")
    if name in POLICIES:
        return POLICIES[name]
    if ":" not in name:
        raise ValueError(f"unknown policy {name!r}; valid: {sorted(POLICIES)} or 'package.module:factory'")
    from galilai_detect.registry import DetectorImportError, import_named

    module, _, attr = name.partition(":")
    try:
        factory = import_named(name, f"the policy factory {name!r}")
    except DetectorImportError as e:  # a policy is not a detector: a plain ValueError, not one a sweep skips
        raise ValueError(str(e)) from None
    except ValueError:  # no such attribute
        factory = None
    if not callable(factory):
        raise ValueError(f"cannot import the policy factory {name!r}: {module} has no callable {attr!r}")
    return factory


def takes_seed(factory: Callable[..., Any]) -> bool:
    """Whether ``factory`` takes a ``seed`` keyword (or any keyword): then a collection passes its seed."""
    try:
        parameters = inspect.signature(factory).parameters.values()
    except (TypeError, ValueError):  # no signature to read: do not guess
        return False
    return any(p.name == "seed" or p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters)


def make_policy(name: str, env: gym.Env, **settings: Any) -> Policy:
    """The policy called ``name`` for ``env``: a :data:`POLICIES` name or a ``"package.module:factory"``.

    A factory is called as ``factory(env, **settings)`` and must return a callable ``obs -> action``.

    Raises:
        ValueError: Unknown name, a factory that cannot be imported, or one that returns no callable.
    """
    policy = resolve_policy(name)(env, **settings)
    if not callable(policy):
        raise ValueError(f"the policy factory {name!r} returned {policy!r}, not a callable obs -> action")
    return policy
