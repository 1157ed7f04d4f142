"""Distances between the observation trajectories of every pair of envs, for a batch of plans.

A distance function maps trajectories ``(plans, envs, frames, obs_dim)`` to pairwise distance
matrices ``(plans, envs, envs)`` (symmetric, zero diagonal). Pass a name from
:data:`DISTANCES` or any callable of that shape.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["DistanceFn", "DISTANCES", "euclidean", "standardized_euclidean", "resolve_distance"]

DistanceFn = Callable[[np.ndarray], np.ndarray]

#: Dimensions whose spread is below this are treated as constant (not amplified to unit scale).
_MIN_STD = 1e-8


def _pairwise(x: np.ndarray) -> np.ndarray:
    """Euclidean distances between the flattened trajectories, per plan, divided by sqrt(frames)."""
    plans, envs, frames = x.shape[:3]
    flat = x.reshape(plans, envs, -1)
    sq = np.einsum("pef,pef->pe", flat, flat)
    gram = np.einsum("pef,pgf->peg", flat, flat)
    d2 = np.maximum(sq[:, :, None] + sq[:, None, :] - 2.0 * gram, 0.0)
    d = np.sqrt(d2 / frames)
    idx = np.arange(envs)
    d[:, idx, idx] = 0.0
    return d


def euclidean(trajectories: np.ndarray) -> np.ndarray:
    """Plain Euclidean distance in observation units (root-mean-square over frames)."""
    return _pairwise(trajectories)


def standardized_euclidean(trajectories: np.ndarray) -> np.ndarray:
    """Euclidean distance after scaling each observation dimension to unit spread.

    The spread of a dimension is its standard deviation over all envs and frames of the plan, so
    a joint angle and a root position count alike, and a dimension that no env moves stays out.
    """
    x = trajectories
    std = x.std(axis=(1, 2), keepdims=True)
    mean = x.mean(axis=(1, 2), keepdims=True)
    z = np.where(std > _MIN_STD, (x - mean) / np.maximum(std, _MIN_STD), 0.0)
    return _pairwise(z)


DISTANCES: dict[str, DistanceFn] = {
    "standardized": standardized_euclidean,
    "euclidean": euclidean,
}


def resolve_distance(distance: str | DistanceFn) -> DistanceFn:
    """A distance function from its name, or the callable itself."""
    if callable(distance):
        return distance
    if not isinstance(distance, str) or distance not in DISTANCES:
        raise ValueError(f"unknown distance {distance!r}; known: {sorted(DISTANCES)} or a callable")
    return DISTANCES[distance]
