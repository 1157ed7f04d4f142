"""Per-step detection quality of passive detectors, with checked inputs."""

from __future__ import annotations

from typing import Any

import numpy as np

from galilai_detect.passive.aggregates import as_scores

__all__ = ["auroc"]


def auroc(scores: Any, labels: Any) -> float:
    """Area under the ROC curve of ``scores`` for boolean ``labels`` (True = anomalous).

    The Mann-Whitney form: the probability that a random positive scores above a random negative,
    ties counting one half (average ranks), as ``sklearn.metrics.roc_auc_score`` computes it;
    the benchmark's :func:`galilai_detect.bench.metrics.auroc`, with its inputs checked (finite
    scores, boolean labels of their shape, both classes present: ``ValueError`` otherwise).
    """
    x = as_scores(scores)
    y = np.asarray(labels)
    if y.shape != x.shape or y.dtype != np.bool_:
        raise ValueError(f"labels must be booleans of shape {x.shape}, got {y.dtype} {y.shape}")
    if y.all() or not y.any():
        raise ValueError("AUROC needs both positive and negative labels")
    from galilai_detect.bench.metrics import auroc as mann_whitney  # the one AUROC of the package

    return mann_whitney(x, y)
