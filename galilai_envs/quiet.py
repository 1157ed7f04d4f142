"""Imports of the optional simulators without the notices they print when imported.

``galilai envs`` prints Markdown tables, and a program that imports an env module should not find
stray lines in its output: pybullet's C code prints its build time on standard error, and
gymnasium-robotics prints a notice about its AdroitHand envs (which no GalilAI env uses) on
``sys.stderr``. Only the lines holding such a notice are dropped; anything else printed during
the import is passed on.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import os
import sys
import tempfile
from collections.abc import Iterator
from types import ModuleType

__all__ = ["import_without_notices"]


@contextlib.contextmanager
def _c_stderr_captured(out: list[str]) -> Iterator[None]:
    """File descriptor 2 (where C code writes) goes to a temporary file; its text lands in ``out``."""
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError, AttributeError):  # no descriptor 2 to redirect: nothing to capture
        yield
        return
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            out.append(tmp.read().decode(errors="replace"))


def import_without_notices(name: str, notices: tuple[str, ...]) -> ModuleType:
    """``importlib.import_module(name)``, dropping the lines printed on standard error during the
    import (by C code or on ``sys.stderr``) that contain one of ``notices``; the other lines are
    printed on ``sys.stderr`` afterwards. The import's exceptions propagate unchanged."""
    captured: list[str] = []
    python_side = io.StringIO()
    try:
        with _c_stderr_captured(captured), contextlib.redirect_stderr(python_side):
            return importlib.import_module(name)
    finally:
        text = "".join(captured) + python_side.getvalue()
        kept = [line for line in text.splitlines(keepends=True) if not any(n in line for n in notices)]
        if kept:
            sys.stderr.write("".join(kept))
