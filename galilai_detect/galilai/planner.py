"""The cross-entropy method over piecewise-constant open-loop action sequences.

Defaults are the paper's protocol: 20 plans per iteration, 20 iterations, the top 10% as elites,
6 actions each held for ``hold`` frames, a uniform initial distribution over the action bounds.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from tqdm.auto import tqdm

from galilai_detect.checks import is_int, is_real

__all__ = ["CEMConfig", "CEMResult", "cem_search", "expand_plan"]


@dataclass(frozen=True)
class CEMConfig:
    """Parameters of the search.

    Attributes:
        n_plans: Plans sampled per iteration.
        n_iterations: Iterations (the paper: 20, a budget of 400 plans).
        elite_fraction: Share of plans that refit the sampling distribution (at least one).
        n_actions: Piecewise-constant actions per plan.
        hold: Frames each action is held (None: the env's default, 10 for MuJoCo envs).
        widen: How far the uniform box refitted to the elites is widened on each side, as a
            fraction of the action range (keeps the search from collapsing on two elites).
    """

    n_plans: int = 20
    n_iterations: int = 20
    elite_fraction: float = 0.1
    n_actions: int = 6
    hold: int | None = None
    widen: float = 0.05

    def __post_init__(self) -> None:
        for name in ("n_plans", "n_iterations", "n_actions", "hold"):
            value = getattr(self, name)
            if name == "hold" and value is None:
                continue
            if not is_int(value) or value < 1:
                raise ValueError(f"{name} must be an int of at least 1, got {value!r}")
            object.__setattr__(self, name, int(value))  # a numpy int would not go into a saved JSON
        if not is_real(self.elite_fraction) or not 0.0 < self.elite_fraction <= 1.0:
            raise ValueError(f"elite_fraction must be a number in (0, 1], got {self.elite_fraction!r}")
        if not is_real(self.widen) or self.widen < 0:
            raise ValueError(f"widen must be a finite number >= 0 (a fraction of the action range), got {self.widen!r}")
        object.__setattr__(self, "elite_fraction", float(self.elite_fraction))
        object.__setattr__(self, "widen", float(self.widen))

    @property
    def n_elites(self) -> int:
        return max(1, int(round(self.elite_fraction * self.n_plans)))


@dataclass
class CEMResult:
    """Outcome of a search.

    Attributes:
        best_plan: ``(n_actions, action_dim)``, the best plan evaluated in any iteration.
        best_reward: Its reward.
        best_rewards: Best reward of each iteration.
        mean_rewards: Mean finite reward of each iteration.
        plans: Every plan evaluated, ``(iterations, n_plans, n_actions, action_dim)``.
        rewards: Their rewards, ``(iterations, n_plans)``.
    """

    best_plan: np.ndarray
    best_reward: float
    best_rewards: list[float] = field(default_factory=list)
    mean_rewards: list[float] = field(default_factory=list)
    plans: np.ndarray | None = None
    rewards: np.ndarray | None = None


def expand_plan(plans: np.ndarray, hold: int) -> np.ndarray:
    """``(..., n_actions, action_dim)`` piecewise-constant plans to per-frame actions."""
    return np.repeat(plans, hold, axis=-2)


def cem_search(
    evaluate: Callable[[np.ndarray], np.ndarray],
    low: np.ndarray,
    high: np.ndarray,
    config: CEMConfig,
    rng: np.random.Generator,
    progress: bool | str = False,
    start: np.ndarray | None = None,
) -> CEMResult:
    """Maximise ``evaluate`` over plans ``(n_plans, n_actions, action_dim) -> (n_plans,)`` rewards.

    The sampling distribution is a uniform box per (action, dimension), refitted after each
    iteration to the range of the elites, widened by ``config.widen`` of the action range on both
    sides and clipped to the bounds. ``start``: plans ``(k, n_actions, action_dim)`` to fit the
    first box to as if they were elites (default: the whole action range).
    """
    low, high = np.asarray(low, np.float64), np.asarray(high, np.float64)
    shape = (config.n_actions, low.shape[0])
    box_low, box_high = np.broadcast_to(low, shape).copy(), np.broadcast_to(high, shape).copy()
    margin = config.widen * (high - low)
    if start is not None:
        start = np.asarray(start, np.float64)
        if start.ndim != 3 or start.shape[1:] != shape or len(start) == 0:
            raise ValueError(f"start must hold plans of shape (k, {shape[0]}, {shape[1]}), got {start.shape}")
        box_low = np.clip(start.min(axis=0) - margin, low, high)
        box_high = np.clip(start.max(axis=0) + margin, low, high)
    all_plans, all_rewards, best_rewards, mean_rewards = [], [], [], []
    desc = progress if isinstance(progress, str) else "CEM"
    bar = tqdm(range(config.n_iterations), desc=desc, disable=not progress, leave=False)
    for _ in bar:
        plans = rng.uniform(box_low, box_high, size=(config.n_plans, *shape))
        rewards = np.asarray(evaluate(plans), dtype=np.float64)
        if rewards.shape != (config.n_plans,):
            raise ValueError(f"evaluate must return ({config.n_plans},) rewards, got {rewards.shape}")
        rewards = np.where(np.isnan(rewards), -np.inf, rewards)
        all_plans.append(plans)
        all_rewards.append(rewards)
        finite = rewards[np.isfinite(rewards)]
        best_rewards.append(float(rewards.max()))
        mean_rewards.append(float(finite.mean()) if finite.size else float("-inf"))
        elites = plans[np.argsort(-rewards, kind="stable")[: config.n_elites]]
        box_low = np.clip(elites.min(axis=0) - margin, low, high)
        box_high = np.clip(elites.max(axis=0) + margin, low, high)
        bar.set_postfix(best=f"{max(best_rewards):.3f}")
    plans_arr, rewards_arr = np.stack(all_plans), np.stack(all_rewards)
    flat = int(np.argmax(rewards_arr))  # first maximum: deterministic tie-breaking
    it, p = divmod(flat, config.n_plans)
    return CEMResult(plans_arr[it, p].copy(), float(rewards_arr[it, p]), best_rewards, mean_rewards,
                     plans_arr, rewards_arr)
