"""Which torch device our detectors' networks live on: ``device=`` of the PNN and PEDM detectors.

A detector given ``device`` builds its models there, moves their data there, and trains and
scores them there; everything random (initial weights, bootstrap resamples, minibatch orders) is
drawn on the CPU from the detector's seeded generator first, so the same seed gives the same
models on every device, up to float32 roundoff of the device's kernels. Saved states hold CPU
arrays whatever the device; a load may put the models elsewhere (``load(..., device="cpu")``).

The device is checked when the detector is built: a string torch cannot read, or a device this
machine has not got (``"cuda"`` without a GPU), is a ``ValueError`` before anything is fitted.
"""

from __future__ import annotations

from typing import Any

import torch

__all__ = ["check_device", "device_name"]


def check_device(device: Any) -> torch.device:
    """``device`` (a string such as ``"cpu"`` or ``"cuda:0"``, or a :class:`torch.device`) as a
    :class:`torch.device` this machine can hold tensors on.

    Raises:
        ValueError: ``device`` is not a device torch can read, or not one available here (the
            message says which, and what torch said).
    """
    if isinstance(device, bool) or not isinstance(device, (str, torch.device)):
        raise ValueError(f"device must be a torch device or its name (e.g. 'cpu', 'cuda:0'), got {device!r}")
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError, TypeError) as exc:
        raise ValueError(f"device {device!r} is not a torch device ({' '.join(str(exc).split())})") from None
    try:
        torch.empty(0, device=dev)
    except Exception as exc:  # torch raises RuntimeError or AssertionError ("not compiled with CUDA")
        raise ValueError(f"device {str(dev)!r} is not available on this machine ({type(exc).__name__}: "
                         f"{' '.join(str(exc).split())})") from None
    return dev


def device_name(device: torch.device) -> str:
    """The device as the string its detector's ``get_params`` records (JSON-ready, what
    :func:`check_device` reads back)."""
    return str(device)
