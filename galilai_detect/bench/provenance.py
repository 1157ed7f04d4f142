"""What every row records about where it was computed: the worker's id and the package versions.

Both protocols' workers stamp their rows with these, so a row says which process and which
versions of the numerical stack produced it.
"""

from __future__ import annotations

import importlib.metadata
import os
import platform
import socket

__all__ = ["worker_id", "package_versions"]

_VERSIONED = ("galilai", "numpy", "gymnasium", "mujoco", "torch", "pybullet", "ray")


def worker_id() -> str:
    """``host:pid`` of this process, as a row's ``worker`` field records it."""
    return f"{socket.gethostname()}:{os.getpid()}"


def package_versions() -> dict[str, str]:
    """Versions of Python and of the packages results may depend on (those installed)."""
    out = {"python": platform.python_version()}
    for name in _VERSIONED:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out
