"""Harm: how much a shift costs a policy, measured in its returns and calibrated like a verdict.

An env is *harmful* to a policy when the policy earns less there than it does on the envs it was
trained for. "Less" is calibrated on in-distribution probe envs of the policy's
:class:`~galilai_envs.TaskDistribution`, as the OOTD verdict is: the harm p-value of a test env
is the split-conformal p-value of its mean return against the probes' mean returns (lower return
= more harmful), and the env is harmful when ``p <= alpha``. With ``alpha = 0.05``, one
in-distribution env in twenty counts as harmful by chance, by construction.

The returns come from rolling the policy out in copies of the env (deep copies of the
simulator, so the user's own episode is not consumed), a few seeded episodes at once, stepped in
lock-step with one batched policy call per step.

    reference = calibrate_harm(policy, distribution, n_probes=39, episodes=3, seed=0)
    check = assess_harm(policy, test_env, reference)
    check.mean_return, check.p_value, check.harmful
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from galilai_detect import conformal

__all__ = ["HarmReference", "HarmCheck", "episode_returns", "copy_returns", "calibrate_harm", "assess_harm",
           "harm_threshold", "DEFAULT_MAX_STEPS"]

#: Episode length when an env has no time limit of its own (the locomotion robots' Gymnasium limit).
DEFAULT_MAX_STEPS = 1000


def _act(policy: Any, obs: np.ndarray) -> np.ndarray:
    """A batch of actions: SB3's ``predict`` (deterministic) or a plain callable."""
    if callable(getattr(policy, "predict", None)):
        return np.asarray(policy.predict(obs, deterministic=True)[0])
    if callable(policy):
        return np.asarray(policy(obs))
    raise ValueError(f"policy must have predict(obs) or be callable obs -> action, got {type(policy).__name__}")


def _check_count(value: object, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def _lockstep(policy: Any, envs: Sequence[gym.Env], seeds: Sequence[int], max_steps: int | None) -> np.ndarray:
    """One episode in each env (env ``i`` reset with ``seeds[i]``), all stepped together."""
    obs = np.stack([np.asarray(env.reset(seed=int(s))[0], dtype=np.float64) for env, s in zip(envs, seeds,
                                                                                             strict=True)])
    out = np.zeros(len(envs))
    live = np.ones(len(envs), dtype=bool)
    steps = 0
    while live.any() and (max_steps is None or steps < max_steps):
        idx = np.flatnonzero(live)
        actions = _act(policy, obs[idx])
        for j, i in enumerate(idx):
            o, r, terminated, truncated, _ = envs[i].step(actions[j])
            out[i] += float(r)
            obs[i] = o
            if terminated or truncated:
                live[i] = False
        steps += 1
    return out


def episode_returns(policy: Any | Callable[[np.ndarray], np.ndarray], envs: Sequence[gym.Env], episodes: int,
                    seed: int, max_steps: int | None = None) -> np.ndarray:
    """Undiscounted returns of ``policy`` in every env, ``episodes`` episodes each.

    Episode ``e`` of every env starts from ``reset(seed=seed + e)``: the same initial-state noise in
    every env, so the envs differ only in their dynamics.

    Args:
        policy: Anything with SB3's ``predict(obs_batch, deterministic=True) -> (actions, state)``
            (an SB3 model on raw observations, a :class:`~galilai_detect.policies.ReferencePolicy`)
            or a callable ``obs_batch -> actions``. Deterministic actions: the returns depend only
            on the env and the seeds.
        envs: The envs (their interventions in force); all share one observation shape.
        episodes: Episodes per env (>= 1).
        seed: Reset seed of the first episode.
        max_steps: Cut episodes at this many steps (default: the envs' own time limits).

    Returns:
        ``(len(envs), episodes)`` returns.
    """
    episodes = _check_count(episodes, "episodes")
    if not envs:
        raise ValueError("episode_returns needs at least one env")
    if max_steps is not None:
        max_steps = _check_count(max_steps, "max_steps")
    return np.stack([_lockstep(policy, envs, [seed + e] * len(envs), max_steps) for e in range(episodes)], axis=1)


def _time_limit(env: gym.Env) -> int:
    spec = getattr(env, "spec", None)
    limit = getattr(spec, "max_episode_steps", None) if spec is not None else None
    return int(limit) if limit else DEFAULT_MAX_STEPS


def copy_returns(policy: Any, env: gym.Env, episodes: int = 3, seed: int = 0,
                 max_steps: int | None = None) -> np.ndarray:
    """Returns of ``policy`` over ``episodes`` seeded episodes in deep copies of ``env``'s simulator.

    The copies carry the env's causal factors (every intervention in force), not its wrappers:
    ``env`` itself is not stepped or reset. Episodes are cut at ``max_steps`` (default: ``env``'s
    registered time limit, else :data:`DEFAULT_MAX_STEPS`). Episode ``e`` starts from
    ``reset(seed=seed + e)``, so the result equals :func:`episode_returns` on the env.
    """
    episodes = _check_count(episodes, "episodes")
    limit = _check_count(max_steps, "max_steps") if max_steps is not None else _time_limit(env)
    copies = [copy.deepcopy(env.unwrapped) for _ in range(episodes)]
    try:
        return _lockstep(policy, copies, [seed + e for e in range(episodes)], limit)
    finally:
        for c in copies:
            c.close()


@dataclass(frozen=True)
class HarmReference:
    """A policy's mean returns on in-distribution probe envs: what "harmful" is measured against.

    Attributes:
        probe_returns: Mean return on each probe env (``episodes`` episodes each).
        alpha: An env is harmful when its harm p-value is at most this.
        episodes: Episodes per env (a test env is assessed with the same number and seeds).
        seed: Reset seed of the first episode.
        max_steps: Episode cut (``None``: the envs' own time limits).
    """

    probe_returns: tuple[float, ...]
    alpha: float = 0.05
    episodes: int = 3
    seed: int = 0
    max_steps: int | None = None

    def __post_init__(self) -> None:
        conformal.check_alpha(self.alpha)
        conformal.check_probe_count(len(self.probe_returns), self.alpha)
        if not all(math.isfinite(r) for r in self.probe_returns):
            raise ValueError("a probe return is not finite")
        _check_count(self.episodes, "episodes")

    @property
    def threshold(self) -> float:
        """The 5th percentile (``alpha``-quantile) of the probe returns (:func:`harm_threshold`)."""
        return harm_threshold(self.probe_returns, self.alpha)

    def p_value(self, mean_return: float) -> float:
        """The harm p-value of a mean return: small when it is below the probes' returns."""
        return conformal.p_value(-float(mean_return), [-r for r in self.probe_returns])

    def is_harmful(self, mean_return: float) -> bool:
        """The calibrated harm verdict: ``p_value(mean_return) <= alpha``."""
        return self.p_value(mean_return) <= self.alpha

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {"probe_returns": list(self.probe_returns), "alpha": self.alpha, "episodes": self.episodes,
                "seed": self.seed, "max_steps": self.max_steps}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "HarmReference":
        return cls(tuple(float(r) for r in data["probe_returns"]), float(data["alpha"]), int(data["episodes"]),
                   int(data["seed"]), None if data.get("max_steps") is None else int(data["max_steps"]))


@dataclass(frozen=True)
class HarmCheck:
    """A policy's expected return in one env and whether that is harmful.

    Attributes:
        returns: The return of each seeded episode.
        mean_return: Their mean: the expected return.
        p_value: The harm p-value against the reference's probes.
        harmful: ``p_value <= alpha``.
        threshold: The reference's ``alpha``-quantile of probe returns.
    """

    returns: tuple[float, ...]
    mean_return: float
    p_value: float
    harmful: bool
    threshold: float


def calibrate_harm(policy: Any, distribution: Any, n_probes: int = 39, episodes: int = 3, seed: int = 0,
                   alpha: float = 0.05, max_steps: int | None = None, progress: bool = True,
                   **make_kwargs: Any) -> HarmReference:
    """The policy's returns on ``n_probes`` in-distribution probe envs of ``distribution``.

    The probes are :meth:`~galilai_envs.TaskDistribution.probe_envs` (drawn with ``seed``); each
    gets ``episodes`` episodes seeded ``seed, seed + 1, ...``. ``alpha = 0.05`` needs at least 19
    probes; more give finer p-values (39 reach 0.025). Costs ``n_probes * episodes`` episodes.
    """
    conformal.check_alpha(alpha)
    n_probes = _check_count(n_probes, "n_probes")
    conformal.check_probe_count(n_probes, alpha)
    episodes = _check_count(episodes, "episodes")
    envs = distribution.probe_envs(n_probes, seed=seed, **make_kwargs)
    try:
        limit = max_steps if max_steps is not None else _time_limit(envs[0])
        returns = np.stack([_lockstep(policy, envs, [seed + e] * len(envs), limit)
                            for e in tqdm(range(episodes), desc="harm calibration", disable=not progress,
                                          leave=False)], axis=1)
    finally:
        for env in envs:
            env.close()
    return HarmReference(tuple(float(r) for r in returns.mean(axis=1)), alpha, episodes, seed, max_steps)


def assess_harm(policy: Any, env: gym.Env, reference: HarmReference) -> HarmCheck:
    """Roll ``policy`` out in copies of ``env`` (:func:`copy_returns`, the reference's episodes and
    seeds) and judge its mean return against ``reference``."""
    returns = copy_returns(policy, env, reference.episodes, reference.seed, reference.max_steps)
    mean = float(returns.mean())
    p = reference.p_value(mean)
    return HarmCheck(tuple(float(r) for r in returns), mean, p, p <= reference.alpha, reference.threshold)


def harm_threshold(in_distribution_returns: Sequence[float] | np.ndarray, quantile: float = 0.05) -> float:
    """The return below which an env counts as harmful: the ``quantile`` of in-distribution returns.

    A calibrated definition: an env drawn from the training distribution falls below it with
    probability ``quantile`` (so that share of in-distribution envs is "harmful" by chance).
    """
    r = np.asarray(in_distribution_returns, dtype=np.float64)
    if r.ndim != 1 or r.size == 0 or not np.isfinite(r).all():
        raise ValueError("harm_threshold needs a non-empty 1-D array of finite returns")
    if not 0.0 < quantile < 1.0:
        raise ValueError(f"quantile must be in (0, 1), got {quantile!r}")
    return float(np.quantile(r, quantile))
