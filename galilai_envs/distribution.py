"""``TaskDistribution``: one description of a transfer policy's training distribution.

The same object makes the randomised training env of the policy (``randomize=`` draws at every
reset) and the grid of training envs the detector is fitted on, so the two can never disagree.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, overload

import gymnasium as gym
import numpy as np

from galilai_envs.factors import env_factor_specs

__all__ = ["TaskDistribution", "LazyEnvs"]


class LazyEnvs(Sequence[gym.Env]):
    """Envs made on demand, one per point: ``envs[i]`` makes a fresh env each time and keeps none.

    For the many probe envs of a fit, examined one at a time: an env of a heavy engine holds a lot
    (a pybullet TriFinger runs a physics server of its own, about 50 MB), and a default fit's 158
    probes made at once, with their copies, took more than 15 GB. Use it like a list you read once.
    """

    def __init__(self, make: Callable[[Mapping[str, float]], gym.Env], points: Sequence[Mapping[str, float]]) -> None:
        self._make, self.points = make, [dict(p) for p in points]

    def __len__(self) -> int:
        return len(self.points)

    @overload
    def __getitem__(self, i: int) -> gym.Env: ...
    @overload
    def __getitem__(self, i: slice) -> "LazyEnvs": ...
    def __getitem__(self, i: int | slice) -> "gym.Env | LazyEnvs":
        if isinstance(i, slice):
            return LazyEnvs(self._make, self.points[i])
        return self._make(self.points[i])

    def __repr__(self) -> str:
        return f"LazyEnvs({len(self)} envs)"


@dataclass(frozen=True)
class TaskDistribution:
    """The seen causal factors of a training distribution and their ranges.

    Attributes:
        env_id: registered env id, e.g. ``"GalilAI/Hopper-v0"``.
        seen: factor name -> ``(low, high)`` range; the other factors stay nominal.
        env_kwargs: further keyword arguments for ``gym.make`` (e.g. ``{"do": {...}}`` for factors
            held at non-nominal values throughout training).

    Example::

        dist = TaskDistribution("GalilAI/Hopper-v0", {"mass": (0.2, 2.0)})
        venv = dist.make_vec_env(n_envs=4, seed=0)  # or make_vec_env(dist.env_id, env_kwargs=dist.training_kwargs())
        detector = GalilAIDetector().fit(dist.grid_envs(9))
    """

    env_id: str
    seen: Mapping[str, tuple[float, float]]
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.seen:
            raise ValueError("a task distribution needs at least one seen factor")
        if "randomize" in self.env_kwargs:
            raise ValueError("give the randomised factors as 'seen', not in env_kwargs['randomize']")
        clash = set(self.seen) & set(self.env_kwargs.get("do") or {})
        if clash:
            raise ValueError(f"factor(s) {sorted(clash)} are both seen (varied) and held fixed by 'do'")
        self.make().close()  # validates names and ranges against the env's factor specifications

    @property
    def importable_id(self) -> str:
        """``"galilai_envs:<env_id>"``: an id that also works in fresh processes (``SubprocVecEnv``),
        where ``gym.make`` must import the package that registers it."""
        return self.env_id if ":" in self.env_id else f"galilai_envs:{self.env_id}"

    def make_vec_env(self, n_envs: int = 1, seed: int | None = None, **kwargs: Any) -> Any:
        """Stable-Baselines3's ``make_vec_env`` of the randomised training env (any ``vec_env_cls``)."""
        from stable_baselines3.common.env_util import make_vec_env

        env_kwargs = {**self.training_kwargs(), **kwargs.pop("env_kwargs", {})}
        return make_vec_env(self.importable_id, n_envs=n_envs, seed=seed, env_kwargs=env_kwargs, **kwargs)

    def training_kwargs(self) -> dict[str, Any]:
        """``gym.make`` keyword arguments of the randomised training env."""
        return {**self.env_kwargs, "randomize": {k: (float(lo), float(hi)) for k, (lo, hi) in self.seen.items()}}

    def make(self, **overrides: Any) -> gym.Env:
        """The randomised training env (each reset draws the seen factors)."""
        return gym.make(self.env_id, **{**self.training_kwargs(), **overrides})

    def grid(self, n: int = 9) -> list[dict[str, float]]:
        """``n`` evenly spaced values of each seen factor, ends included (all combinations)."""
        if n < 2:
            raise ValueError("a grid needs at least two values per factor")
        axes = {k: np.linspace(lo, hi, n).round(10).tolist() for k, (lo, hi) in self.seen.items()}
        return [dict(zip(axes, values, strict=True)) for values in itertools.product(*axes.values())]

    @overload
    def envs_at(self, points: Sequence[Mapping[str, float]], lazy: Literal[False] = False,
                **make_kwargs: Any) -> list[gym.Env]: ...
    @overload
    def envs_at(self, points: Sequence[Mapping[str, float]], lazy: Literal[True], **make_kwargs: Any) -> LazyEnvs: ...
    def envs_at(self, points: Sequence[Mapping[str, float]], lazy: bool = False,
                **make_kwargs: Any) -> list[gym.Env] | LazyEnvs:
        """One env per point, its seen factors fixed there (the held ones as in training); with
        ``lazy``, a :class:`LazyEnvs` that makes each when it is read."""
        base_do = dict(self.env_kwargs.get("do") or {})
        kwargs = {k: v for k, v in self.env_kwargs.items() if k != "do"}

        def make(point: Mapping[str, float]) -> gym.Env:
            return gym.make(self.env_id, do={**base_do, **point}, **kwargs, **make_kwargs)

        envs = LazyEnvs(make, points)
        return envs if lazy else list(envs)

    def grid_envs(self, n: int = 9, **make_kwargs: Any) -> list[gym.Env]:
        """One env per grid point, the factors fixed there: the detector's training envs."""
        return self.envs_at(self.grid(n), **make_kwargs)

    def probe_points(self, n: int, seed: int, grid: int = 9,
                     axes: Mapping[str, Any] | None = None) -> list[dict[str, float]]:
        """``n`` points drawn uniformly from the seen ranges, none on the training grid.

        In-distribution envs as a real test env would be: between the grid values. A draw
        within a thousandth of a range of a grid value (of any seen factor) is drawn again. The
        grid is :meth:`grid`'s of ``grid`` values, or per seen factor the values in ``axes`` (a
        grid placed otherwise, e.g. ``GalilAIDetector(placement="outcome")``'s).
        """
        if n < 1:
            raise ValueError(f"n must be at least 1, got {n}")
        rng = np.random.default_rng(seed)
        points = []
        while len(points) < n:
            point = {}
            for name, (lo, hi) in self.seen.items():
                axis = np.asarray(axes[name], dtype=float) if axes is not None else np.linspace(lo, hi, grid)
                while True:
                    v = float(rng.uniform(lo, hi))
                    if hi == lo or np.abs(axis - v).min() > 1e-3 * (hi - lo):
                        break
                point[name] = v
            points.append(point)
        return points

    @overload
    def probe_envs(self, n: int, seed: int, grid: int = 9, axes: Mapping[str, Any] | None = None,
                   lazy: Literal[False] = False, **make_kwargs: Any) -> list[gym.Env]: ...
    @overload
    def probe_envs(self, n: int, seed: int, grid: int = 9, axes: Mapping[str, Any] | None = None, *,
                   lazy: Literal[True], **make_kwargs: Any) -> LazyEnvs: ...
    def probe_envs(self, n: int, seed: int, grid: int = 9, axes: Mapping[str, Any] | None = None,
                   lazy: bool = False, **make_kwargs: Any) -> list[gym.Env] | LazyEnvs:
        """One env per :meth:`probe_points` point: in-distribution probes for calibration (with
        ``lazy``, made as they are read: see :class:`LazyEnvs`)."""
        return self.envs_at(self.probe_points(n, seed, grid, axes), lazy, **make_kwargs)  # type: ignore[call-overload]

    def grid_from_axes(self, axes: Mapping[str, Any]) -> list[dict[str, float]]:
        """Every combination of the given values per seen factor (each within its range)."""
        if set(axes) != set(self.seen):
            raise ValueError(f"axes must give values for exactly the seen factors {sorted(self.seen)}, got {sorted(axes)}")
        for name, values in axes.items():
            lo, hi = self.seen[name]
            if len(values) < 2 or any(not lo <= v <= hi for v in values):
                raise ValueError(f"{name}: at least two values within [{lo}, {hi}] are needed, got {list(values)}")
        return [dict(zip(self.seen, (float(v) for v in values), strict=True))
                for values in itertools.product(*(axes[k] for k in self.seen))]

    def contains(self, factors: Mapping[str, float]) -> bool:
        """Whether factor values lie in the distribution (seen in range, held ones as in training)."""
        for name, (lo, hi) in self.seen.items():
            if not lo <= factors[name] <= hi:
                return False
        held = {s.name: s.nominal for s in env_factor_specs(self.env_id).values() if s.name not in self.seen}
        held.update(self.env_kwargs.get("do") or {})
        return all(np.isclose(factors[k], v) for k, v in held.items() if k in factors)

    def to_json(self) -> str:
        """A JSON description (stored next to a trained policy; no pickle needed)."""
        return json.dumps({"env_id": self.env_id, "seen": {k: list(v) for k, v in self.seen.items()},
                           "env_kwargs": dict(self.env_kwargs)}, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "TaskDistribution":
        d = json.loads(text)
        return cls(d["env_id"], {k: tuple(v) for k, v in d["seen"].items()}, d.get("env_kwargs", {}))
