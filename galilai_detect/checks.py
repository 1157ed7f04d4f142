"""Checks of the arguments the detectors and their search take (``ValueError`` on bad input)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["is_int", "is_real", "check_int", "check_optional_int", "check_bool"]


def is_int(value: object) -> bool:
    """Whether ``value`` is an integer (not a bool, which Python counts as one)."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def is_real(value: object) -> bool:
    """Whether ``value`` is a finite real number (not a bool)."""
    return (isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
            and math.isfinite(value))


def check_int(name: str, value: Any, minimum: int = 1) -> int:
    """``value`` as an int; ``ValueError`` unless it is an integer of at least ``minimum``."""
    if not is_int(value) or value < minimum:
        raise ValueError(f"{name} must be an int of at least {minimum}, got {value!r}")
    return int(value)


def check_optional_int(name: str, value: Any, minimum: int = 1) -> int | None:
    """As :func:`check_int`, ``None`` allowed."""
    return None if value is None else check_int(name, value, minimum)


def check_bool(name: str, value: Any) -> bool:
    """``value`` unless it is not a bool."""
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return bool(value)
