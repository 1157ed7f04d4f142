"""Old import paths that keep working for a release, with a ``DeprecationWarning``."""

from __future__ import annotations

import importlib
import sys
import warnings

__all__ = ["alias_module"]


def alias_module(old: str, new: str) -> None:
    """Make the module being imported as ``old`` the module ``new`` (one object, two names).

    Called from the body of the module ``old``: the import system hands out whatever
    ``sys.modules[old]`` holds once that body has run, so ``old`` and ``new`` are the same module.
    """
    warnings.warn(f"{old} moved to {new}; the old path goes away in galilai 0.3", DeprecationWarning, stacklevel=3)
    sys.modules[old] = importlib.import_module(new)
