"""The verdict of belief verification: is the test env alone in its own cluster?"""

from __future__ import annotations

import numpy as np

__all__ = ["is_alone", "isolation_mask", "isolation_masks"]


def is_alone(labels: np.ndarray, index: int) -> bool:
    """True when env ``index`` has one label and every other env the other (the paper's Is_OOTD)."""
    labels = np.asarray(labels)
    others = np.delete(labels, index)
    return bool(others.size > 0 and np.all(others == others[0]) and labels[index] != others[0])


def isolation_mask(n: int, index: int) -> np.ndarray:
    """The bipartition ``{index}`` vs the rest, in the canonical form of :mod:`curiosity`."""
    mask = np.zeros((1, n), dtype=bool)
    mask[0, index] = True
    if mask[0, 0]:
        mask = ~mask
    return mask


def isolation_masks(n: int) -> np.ndarray:
    """``(n, n)``: row ``i`` is the bipartition ``{i}`` vs the rest, in canonical form."""
    masks = np.eye(n, dtype=bool)
    masks[0] = ~masks[0]
    return masks
