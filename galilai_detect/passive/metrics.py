"""Per-step detection quality without extra dependencies."""

from __future__ import annotations

from typing import Any

import numpy as np

from galilai_detect.passive.aggregates import as_scores

__all__ = ["auroc"]


def auroc(scores: Any, labels: Any) -> float:
    """Area under the ROC curve of ``scores`` for boolean ``labels`` (True = anomalous).

    The Mann-Whitney form: the probability that a random positive scores above a random negative,
    ties counting one half (average ranks), as ``sklearn.metrics.roc_auc_score`` computes it.
    """
    x = as_scores(scores)
    y = np.asarray(labels)
    if y.shape != x.shape or y.dtype != np.bool_:
        raise ValueError(f"labels must be booleans of shape {x.shape}, got {y.dtype} {y.shape}")
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        raise ValueError("AUROC needs both positive and negative labels")
    order = np.argsort(x, kind="mergesort")
    ranks = np.empty(len(x))
    sorted_x = x[order]
    # average rank of every run of ties (1-based)
    starts = np.flatnonzero(np.concatenate([[True], sorted_x[1:] != sorted_x[:-1]]))
    ends = np.concatenate([starts[1:], [len(x)]])
    run_rank = (starts + ends + 1) / 2.0
    ranks[order] = np.repeat(run_rank, ends - starts)
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))
