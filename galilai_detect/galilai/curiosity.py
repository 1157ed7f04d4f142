"""The causal-curiosity objective: how well the best binary clustering separates the envs.

For a bipartition ``(C1, C2)`` of the envs under one experiment, the paper's reward is

    min{d(o, o') : o in C1, o' in C2} - max{d(o, o'') : o, o'' in C1} - max{d(o', o''') : o', o''' in C2}

(the gap between the clusters minus both cluster diameters; a singleton has diameter 0). The
reward of an experiment is that of its best bipartition. Up to :data:`EXACT_MAX_ENVS` envs the
best one is found exactly, by enumerating all ``2**(n-1) - 1`` bipartitions; beyond, among a
documented set of candidates (see :func:`candidate_bipartitions`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

__all__ = ["EXACT_MAX_ENVS", "isolation_masks", "Clustering", "all_bipartitions", "candidate_bipartitions",
           "bipartition_rewards", "best_bipartitions"]

EXACT_MAX_ENVS = 16
#: Bipartitions scored at once; bounds memory at about plans * chunk * envs^2 floats.
_CHUNK = 2048


@dataclass(frozen=True)
class Clustering:
    """The best bipartition of each plan.

    Attributes:
        reward: ``(plans,)`` curiosity reward; ``-inf`` for plans with an unstable rollout.
        labels: ``(plans, envs)`` 0/1 cluster labels (env 0 always has label 0).
    """

    reward: np.ndarray
    labels: np.ndarray


@lru_cache(maxsize=EXACT_MAX_ENVS + 1)
def all_bipartitions(n: int) -> np.ndarray:
    """Every bipartition of ``n`` items into two non-empty sets, as ``(2**(n-1) - 1, n)`` bools.

    Item 0 is always in the False set, so each bipartition appears once.
    """
    if n < 2:
        raise ValueError("a bipartition needs at least two environments")
    codes = np.arange(1, 2 ** (n - 1), dtype=np.int64)
    bits = (codes[:, None] >> np.arange(n - 1)) & 1
    masks = np.zeros((len(codes), n), dtype=bool)
    masks[:, 1:] = bits.astype(bool)
    masks.setflags(write=False)
    return masks


def candidate_bipartitions(distances: np.ndarray) -> np.ndarray:
    """Candidate bipartitions for more than :data:`EXACT_MAX_ENVS` envs, from distances ``(n, n)``.

    The heuristic: every single env against the rest, and every threshold cut of the envs
    ordered along the leading axis of classical multidimensional scaling (the 1-D embedding that
    best preserves the distances). A well-separated bipartition is one of the latter whenever
    the clusters are separated along that axis, which they are when the gap dominates.
    """
    n = distances.shape[0]
    d2 = distances**2
    centring = np.eye(n) - 1.0 / n
    gram = -0.5 * centring @ d2 @ centring
    _, vecs = np.linalg.eigh(gram)
    order = np.argsort(vecs[:, -1], kind="stable")
    cuts = np.zeros((n - 1, n), dtype=bool)
    for k in range(1, n):
        cuts[k - 1, order[k:]] = True
    singles = np.eye(n, dtype=bool)
    masks = np.concatenate([cuts, singles])
    masks[masks[:, 0]] = ~masks[masks[:, 0]]  # canonical form: env 0 in the False set
    return np.unique(masks, axis=0)


def bipartition_rewards(distances: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """The reward of each bipartition ``masks (k, n)`` under each plan's ``distances (plans, n, n)``."""
    d = distances[:, None]  # (plans, 1, n, n)
    out = np.empty((distances.shape[0], len(masks)))
    for start in range(0, len(masks), _CHUNK):
        m = masks[start : start + _CHUNK]
        a, b = m[:, :, None], m[:, None, :]
        across = (a != b)[None]
        inter = np.where(across, d, np.inf).min(axis=(2, 3))
        diam_true = np.where((a & b)[None], d, 0.0).max(axis=(2, 3))
        diam_false = np.where((~a & ~b)[None], d, 0.0).max(axis=(2, 3))
        out[:, start : start + len(m)] = inter - diam_true - diam_false
    return out


def best_bipartitions(distances: np.ndarray, valid: np.ndarray | None = None) -> Clustering:
    """The best bipartition of every plan (exact up to :data:`EXACT_MAX_ENVS` envs).

    Args:
        distances: ``(plans, envs, envs)`` pairwise trajectory distances.
        valid: optional ``(plans, envs)``; a plan with any invalid (unstable) rollout gets
            reward ``-inf`` so the search never prefers it.
    """
    plans, n, _ = distances.shape
    rewards = np.full(plans, -np.inf)
    labels = np.zeros((plans, n), dtype=np.int8)
    ok = np.ones(plans, dtype=bool) if valid is None else valid.all(axis=1)
    ok &= np.isfinite(distances).all(axis=(1, 2))
    if n <= EXACT_MAX_ENVS:
        masks = all_bipartitions(n)
        r = bipartition_rewards(distances[ok], masks)
        best = r.argmax(axis=1)
        rewards[ok] = r[np.arange(len(best)), best]
        labels[ok] = masks[best]
        return Clustering(rewards, labels)
    for p in np.flatnonzero(ok):
        masks = candidate_bipartitions(distances[p])
        r = bipartition_rewards(distances[p : p + 1], masks)[0]
        rewards[p], labels[p] = r.max(), masks[r.argmax()]
    return Clustering(rewards, labels)


def isolation_masks(n: int) -> np.ndarray:
    """``(n, n)``: row ``i`` is the bipartition ``{i}`` vs the rest, in this module's canonical form
    (what the paper's verdict tests: is one env alone?)."""
    masks = np.eye(n, dtype=bool)
    masks[0] = ~masks[0]
    return masks
