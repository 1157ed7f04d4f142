"""The belief set: the training envs that lie near the test env under the learned experiment.

Three rules (the paper's ``B = {p_i : d(z(p'), z(p_i)) < epsilon}`` and two practical forms):

* ``"knn"``: the ``k`` training envs nearest to the test env;
* ``"cluster"``: the training cluster (of the first search's bipartition) nearest on average,
  what the authors' code did;
* ``"epsilon"``: the training envs within ``epsilon`` of the test env.

A belief set of one env would make the verdict trivial (two envs always split into two
singletons), so a set smaller than ``min_size`` is topped up with the nearest remaining envs.
"""

from __future__ import annotations

import numpy as np

__all__ = ["BELIEF_RULES", "belief_set"]

BELIEF_RULES = ("knn", "cluster", "epsilon")


def belief_set(
    distances: np.ndarray,
    train_labels: np.ndarray,
    rule: str = "knn",
    k: int = 3,
    epsilon: float | None = None,
    min_size: int = 2,
) -> np.ndarray:
    """Indices of the training envs in the belief set, nearest first.

    Args:
        distances: ``(n_train,)`` distance of each training env to the test env.
        train_labels: ``(n_train,)`` cluster labels from the first search.
        rule: one of :data:`BELIEF_RULES`.
        k: size for ``"knn"``.
        epsilon: radius for ``"epsilon"``.
        min_size: smallest belief set; smaller ones are topped up by nearness.

    Raises:
        ValueError: unknown rule, bad ``k``/``epsilon``, or no training env within ``epsilon``.
    """
    n = len(distances)
    order = np.argsort(distances, kind="stable")
    if rule == "knn":
        if not 1 <= k <= n:
            raise ValueError(f"k must be between 1 and the number of training envs ({n}), got {k}")
        chosen = order[:k]
    elif rule == "cluster":
        means = {lab: distances[train_labels == lab].mean() for lab in np.unique(train_labels)}
        nearest = min(means, key=lambda lab: (means[lab], lab))
        chosen = order[train_labels[order] == nearest]
    elif rule == "epsilon":
        if epsilon is None or not epsilon > 0:
            raise ValueError("the 'epsilon' belief rule needs a positive epsilon")
        chosen = order[distances[order] < epsilon]
        if chosen.size == 0:
            raise ValueError(
                f"empty belief set: no training env lies within epsilon={epsilon} of the test env "
                f"(nearest at {distances.min():.4g}); raise epsilon or use belief='knn'")
    else:
        raise ValueError(f"unknown belief rule {rule!r}; known: {list(BELIEF_RULES)}")
    if chosen.size < min(min_size, n):
        chosen = np.concatenate([chosen, [i for i in order if i not in set(chosen)][: min_size - chosen.size]])
    return np.asarray(chosen, dtype=np.int64)
