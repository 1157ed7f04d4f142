"""How many threads torch uses while our detectors train and score their small networks.

Torch starts with one intra-op thread per core. The networks here are small (ensembles of 2 x 200
units, minibatches of 256): a matrix product of that size is split into pieces too small to pay
for the threads' synchronisation, and on a machine whose cores are busy with other work the
threads wait for each other at every operation. On a shared two-core machine a PEDM fit took
77-137 s with torch's default threads and 9.6 s with one; an SB3 PPO training of 8,000 steps
(``examples/train_transfer_policy.py``) took 4 min 10 s against 10 s. So the detectors that run
torch (:class:`~galilai_detect.PNNDetector`, :class:`~galilai_detect.passive.PEDMDetector`,
:class:`~galilai_detect.passive.KNNDetector`) take ``torch_threads`` (default
:data:`DEFAULT_TORCH_THREADS`, 1) and run their fits and batched scores inside
:func:`torch_threads`, which restores torch's setting afterwards. ``torch_threads=None`` leaves
torch's own setting (``torch.set_num_threads``) in force.

The thread count changes results only in the last bits of float32 sums (a matrix product's
pieces are added in another order), never more.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

__all__ = ["DEFAULT_TORCH_THREADS", "check_torch_threads", "torch_threads"]

#: Torch threads of our fits and scores unless a detector is told otherwise (see the module's docstring).
DEFAULT_TORCH_THREADS = 1

# torch's thread count is one setting for the whole process. The blocks in force (nested, or in
# several threads sharing a detector) are kept in order of entry: when one ends, the count of
# the latest one still running is set again, and when the last ends, the count before the first.
_lock = threading.Lock()
_blocks: list[tuple[object, int]] = []
_saved: int | None = None


def check_torch_threads(value: Any) -> int | None:
    """``value`` as a positive int or ``None``; ``ValueError`` otherwise."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"torch_threads must be a positive int or None (torch's own setting), got {value!r}")
    return int(value)


@contextmanager
def torch_threads(n: int | None = DEFAULT_TORCH_THREADS) -> Iterator[None]:
    """Run the block with ``torch.set_num_threads(n)``, then restore the count in force before.

    ``n=None`` changes nothing. Blocks may nest and may run in several threads at once: when a
    block ends, the latest block still running gets its count back, and when the last ends, the
    count in force before the first is restored.

    Example::

        with torch_threads(1):
            ensemble.fit(states, actions, next_states, seed=0)
    """
    n = check_torch_threads(n)
    if n is None:
        yield
        return
    import torch  # here: the rest of the package does not need torch

    global _saved
    token = object()
    with _lock:
        if not _blocks:
            _saved = torch.get_num_threads()
        _blocks.append((token, n))
        _set(torch, n)
    try:
        yield
    finally:
        with _lock:
            _blocks[:] = [b for b in _blocks if b[0] is not token]
            if _blocks:
                _set(torch, _blocks[-1][1])
            elif _saved is not None:
                _set(torch, _saved)
                _saved = None


def _set(torch: Any, n: int) -> None:
    if torch.get_num_threads() != n:  # setting it costs more than asking
        torch.set_num_threads(n)
