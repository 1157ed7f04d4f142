"""Transitions: the rows a passive detector fits on and scores, and a helper that collects them."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["Transitions", "RandomPolicy", "collect_transitions"]


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


def _matrix(x: Any, name: str) -> np.ndarray:
    try:  # a copy of its own: the caller may go on writing into its buffers
        a = np.array(x, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be a numeric array of shape (N, dim): {e}") from None
    if a.ndim != 2:
        raise ValueError(f"{name} must have shape (N, dim), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return _frozen(a)


def _vector(x: Any, name: str, n: int, dtype: type) -> np.ndarray | None:
    if x is None:
        return None
    a = np.asarray(x)
    if a.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {a.shape}")
    if dtype is bool:
        if a.dtype != np.bool_:
            raise ValueError(f"{name} must be booleans, got dtype {a.dtype}")
        return _frozen(a.copy())
    if not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{name} must be integers, got dtype {a.dtype}")
    return _frozen(a.astype(np.int64))


@dataclass(frozen=True, eq=False)
class Transitions:
    """N transitions ``(obs, action, next_obs)`` as float64 arrays, rows in time order.

    The arrays are copies of those given, and read-only: what the caller writes into its own
    buffers afterwards (a NaN, say) never reaches a fit or a score, and these rows cannot be
    changed once checked.

    Args:
        obs: Shape (N, obs_dim).
        actions: Shape (N, action_dim).
        next_obs: Shape (N, obs_dim): the observation each row's action led to.
        episode: Optional episode id per row, shape (N,) (rows of one episode are contiguous).
        step: Optional step index within the episode per row, shape (N,), counted from 0.
        shifted: Optional per-row label, shape (N,): whether the row's transition happened under
            shifted factors (``info["shifted"]`` of :class:`galilai_envs.ScheduledIntervention`).

    Raises:
        ValueError: A shape, length or dtype is wrong, or an array holds NaN or infinity.
    """

    obs: np.ndarray
    actions: np.ndarray
    next_obs: np.ndarray
    episode: np.ndarray | None = None
    step: np.ndarray | None = None
    shifted: np.ndarray | None = None

    def __post_init__(self) -> None:
        obs, actions, next_obs = (_matrix(self.obs, "obs"), _matrix(self.actions, "actions"),
                                  _matrix(self.next_obs, "next_obs"))
        n = len(obs)
        if len(actions) != n or len(next_obs) != n:
            raise ValueError(f"obs, actions and next_obs must have the same length, got {n}, "
                             f"{len(actions)} and {len(next_obs)}")
        if next_obs.shape[1] != obs.shape[1]:
            raise ValueError(f"next_obs must have obs's width {obs.shape[1]}, got {next_obs.shape[1]}")
        values = {"obs": obs, "actions": actions, "next_obs": next_obs,
                  "episode": _vector(self.episode, "episode", n, int),
                  "step": _vector(self.step, "step", n, int),
                  "shifted": _vector(self.shifted, "shifted", n, bool)}
        for name, value in values.items():
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return len(self.obs)

    @property
    def obs_dim(self) -> int:
        return self.obs.shape[1]

    @property
    def action_dim(self) -> int:
        return self.actions.shape[1]

    def features(self) -> np.ndarray:
        """``[obs, action, next_obs - obs]`` per row: shape (N, 2 obs_dim + action_dim)."""
        return np.concatenate([self.obs, self.actions, self.next_obs - self.obs], axis=1)

    def select(self, rows: Any) -> Transitions:
        """The rows picked by an index array, a boolean mask or a slice."""
        def pick(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[rows]

        return Transitions(self.obs[rows], self.actions[rows], self.next_obs[rows],
                           pick(self.episode), pick(self.step), pick(self.shifted))

    def episode_slices(self) -> list[slice]:
        """Slices of the contiguous runs of one episode id (ValueError without episode ids)."""
        if self.episode is None:
            raise ValueError("these transitions have no episode ids")
        if len(self) == 0:
            return []
        starts = np.flatnonzero(np.diff(self.episode)) + 1
        bounds = [0, *starts.tolist(), len(self)]
        return [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]

    def episodes(self) -> Iterator[Transitions]:
        """Each episode's rows, in order."""
        for s in self.episode_slices():
            yield self.select(s)

    @classmethod
    def concatenate(cls, parts: Sequence[Transitions]) -> Transitions:
        """The rows of ``parts`` one after another (optional fields kept only if all have them)."""
        if not parts:
            raise ValueError("nothing to concatenate")

        def cat(name: str) -> np.ndarray | None:
            values = [getattr(p, name) for p in parts]
            return None if any(v is None for v in values) else np.concatenate(values)

        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in ("obs", "actions", "next_obs")),
                   cat("episode"), cat("step"), cat("shifted"))


class RandomPolicy:
    """Uniform random actions in a ``Box`` action space, from a generator of its own (seeded)."""

    def __init__(self, action_space: gym.spaces.Space, seed: int | None = 0) -> None:
        if not isinstance(action_space, gym.spaces.Box) or not (
                np.isfinite(action_space.low).all() and np.isfinite(action_space.high).all()):
            raise ValueError(f"RandomPolicy needs a bounded Box action space, got {action_space}")
        self.low, self.high = action_space.low, action_space.high
        self.rng = np.random.default_rng(seed)

    def __call__(self, obs: Any) -> np.ndarray:
        return self.rng.uniform(self.low, self.high).astype(np.float32)


def _as_policy(policy: Any, env: gym.Env, seed: int | None) -> Callable[[Any], Any]:
    if policy is None:
        return RandomPolicy(env.action_space, seed)
    predict = getattr(policy, "predict", None)
    if callable(predict):  # a Stable-Baselines3 model: predict(obs, deterministic) -> (action, state)
        return lambda obs: predict(obs, deterministic=True)[0]
    if callable(policy):
        return policy
    raise ValueError(f"policy must be None, a callable obs -> action or a model with predict(), got {policy!r}")


def collect_transitions(env: gym.Env, policy: Any = None, n_episodes: int = 10, *, seed: int | None = 0,
                        max_steps: int | None = None) -> Transitions:
    """Run ``policy`` in ``env`` for ``n_episodes`` episodes and return every transition.

    The first reset is ``env.reset(seed=seed)`` and the later ones ``env.reset()``, so one seed
    gives the same episodes. An episode ends on termination, truncation or after ``max_steps``.

    Args:
        env: A Gymnasium env with vector observations.
        policy: A callable ``obs -> action``, a model with SB3's ``predict(obs, deterministic=True)``,
            or None for :class:`RandomPolicy` seeded with ``seed``.
        n_episodes: Episodes to run (>= 1).
        seed: Seed of the first reset and of the default random policy.
        max_steps: Optional cap on the steps per episode.

    Returns:
        :class:`Transitions` with episode ids ``0..n_episodes-1``, step indices and, where the env
        labels its steps with ``info["shifted"]``, those labels.
    """
    if not isinstance(n_episodes, int) or isinstance(n_episodes, bool) or n_episodes < 1:
        raise ValueError(f"n_episodes must be a positive int, got {n_episodes!r}")
    if max_steps is not None and (not isinstance(max_steps, int) or max_steps < 1):
        raise ValueError(f"max_steps must be None or a positive int, got {max_steps!r}")
    act = _as_policy(policy, env, seed)
    rows: dict[str, list[Any]] = {k: [] for k in ("obs", "actions", "next_obs", "episode", "step", "shifted")}
    for e in range(n_episodes):
        obs, _ = env.reset(seed=seed) if e == 0 else env.reset()
        t = 0
        while max_steps is None or t < max_steps:
            action = np.asarray(act(obs), dtype=np.float64).reshape(-1)
            next_obs, _, terminated, truncated, info = env.step(action)
            for key, value in (("obs", np.ravel(obs)), ("actions", action), ("next_obs", np.ravel(next_obs)),
                               ("episode", e), ("step", t), ("shifted", info.get("shifted"))):
                rows[key].append(value)
            obs, t = next_obs, t + 1
            if terminated or truncated:
                break
    shifted = None if any(s is None for s in rows["shifted"]) else np.array(rows["shifted"], dtype=bool)
    return Transitions(np.array(rows["obs"]), np.array(rows["actions"]), np.array(rows["next_obs"]),
                       np.array(rows["episode"]), np.array(rows["step"]), shifted)
