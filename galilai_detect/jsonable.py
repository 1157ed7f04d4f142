"""Plain data from the values detectors and sweeps hold: one conversion for every JSON writer.

Sweep identities (canonical JSON), the results store's JSON columns and the PNN's saved
``fit_info`` all need values made only of ``dict``, ``list``, ``str``, ``int``, ``float``,
``bool`` and ``None``. :func:`to_jsonable` makes them.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["to_jsonable"]

#: Scalar types, each with the call that makes a subclass instance one of exactly that type
#: (``str.__str__``, not ``str``: ``str()`` of a ``(str, Enum)`` member is its qualified name).
_SCALARS: tuple[tuple[type, Callable[[Any], Any]], ...] = (
    (bool, bool), (int, int), (float, float), (str, str.__str__),  # bool before int: a bool is an int
)


def to_jsonable(value: Any, default: Callable[[Any], Any] | None = None) -> Any:
    """``value`` as plain JSON-able data.

    * ``None`` stays; ``bool``, ``int``, ``float`` and ``str`` (subclasses included: enums,
      NumPy's ``float64``) become exactly those types; NaN and infinities are kept;
    * a dataclass instance becomes a dict of its fields;
    * a mapping becomes a ``dict`` with ``str`` keys;
    * a list or tuple becomes a list; a set or frozenset a list sorted by its items' JSON text
      (so equal sets always give equal lists);
    * anything with a ``tolist()`` method (NumPy arrays and scalars, torch tensors) becomes
      what that returns;
    * anything else is ``default(value)`` (converted in turn), or an error without ``default``.

    Args:
        value: The value to convert (not modified).
        default: Called on values of other types, as ``json.dumps`` calls its ``default``
            (``repr`` keeps any value, as a string). ``None``: such values are an error.

    Returns:
        A new value made of ``dict``, ``list``, ``str``, ``int``, ``float``, ``bool`` and ``None``.

    Raises:
        ValueError: A value has no plain form and ``default`` is ``None``.
    """
    if value is None:
        return None
    for kind, exact in _SCALARS:
        if isinstance(value, kind):
            return exact(value)
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name), default) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v, default) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v, default) for v in value]
    if isinstance(value, (set, frozenset)):
        items = [to_jsonable(v, default) for v in value]
        return sorted(items, key=lambda item: json.dumps(item, sort_keys=True))
    if not isinstance(value, type) and callable(getattr(value, "tolist", None)):
        return to_jsonable(value.tolist(), default)
    if default is None:
        raise ValueError(f"cannot turn {type(value).__name__} {value!r} into plain data (JSON)")
    return to_jsonable(default(value))  # without default again: a default must give plain data
