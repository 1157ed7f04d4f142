"""Griffe extension for the API pages: what static analysis of this code base cannot see.

* The env classes build their docstrings at import time (``__doc__ = ...`` from the factor
  tables), so griffe finds none; they are read from the imported class instead.
* The docstrings are Google style with a few reStructuredText roles (``:class:`~pkg.Name```),
  which Markdown would show verbatim: ``:role:`~a.b.C``` becomes `` `C` `` (the tilde keeps the
  last name, as in Sphinx), ``:role:`a.b.C``` becomes `` `a.b.C` ``.

Only the rendered text changes, never the source.
"""

from __future__ import annotations

import importlib
import inspect
import re
from typing import Any

import griffe

ROLE = re.compile(r":(?:class|func|meth|mod|attr|data|exc|obj):`(~?)([^`]+)`")


def _code(match: re.Match[str]) -> str:
    target = match.group(2)
    return f"`{target.rsplit('.', 1)[-1] if match.group(1) else target}`"


def _runtime_env_docstring(obj: griffe.Object) -> str | None:
    """The docstring of an env class (one with causal factors) as Python sees it after import."""
    if not obj.is_class or not obj.path.startswith("galilai_envs."):
        return None
    try:
        cls = getattr(importlib.import_module(obj.module.path), obj.name)
    except (ImportError, AttributeError):
        return None
    doc = cls.__dict__.get("__doc__")
    return doc if isinstance(doc, str) and hasattr(cls, "factor_specs") else None


class GalilAIDocstrings(griffe.Extension):
    def on_instance(self, *, obj: griffe.Object, **kwargs: Any) -> None:
        if obj.docstring is None:
            doc = _runtime_env_docstring(obj)
            if doc is not None:
                obj.docstring = griffe.Docstring(inspect.cleandoc(doc), parent=obj)
        if obj.docstring is not None:
            obj.docstring.value = ROLE.sub(_code, obj.docstring.value)
