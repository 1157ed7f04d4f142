"""The sweep protocols the harness knows, by name: the one place that lists them.

:data:`PROTOCOLS` maps a sweep file's ``protocol`` (default ``"active"``) to its
:class:`~galilai_detect.bench.protocol.SweepProtocol`; :func:`protocol_of` finds a sweep's, a
unit's or a row's. Their order is the store's table order and the report's section order.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from galilai_detect.bench.active_protocol import ActiveProtocol
from galilai_detect.bench.harm_protocol import HarmProtocol
from galilai_detect.bench.passive_protocol import PassiveProtocol
from galilai_detect.bench.protocol import SweepProtocol

__all__ = ["PROTOCOLS", "DEFAULT_PROTOCOL", "protocol_named", "protocol_of", "protocol_of_row", "run_unit"]

#: Every protocol by name, the default first.
PROTOCOLS: dict[str, SweepProtocol] = {p.name: p for p in (ActiveProtocol(), PassiveProtocol(), HarmProtocol())}

#: The protocol of a sweep file without a ``protocol`` key.
DEFAULT_PROTOCOL = "active"


def protocol_named(name: str) -> SweepProtocol:
    """The protocol called ``name`` (``ValueError`` naming the known ones otherwise)."""
    try:
        return PROTOCOLS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown protocol {name!r}; use one of {tuple(PROTOCOLS)}") from None


def protocol_of(sweep_or_unit: Any) -> SweepProtocol:
    """The protocol of a sweep or a work unit (both name theirs in ``protocol``)."""
    return protocol_named(sweep_or_unit.protocol)


def protocol_of_row(row: Any) -> SweepProtocol:
    """The protocol whose row class ``row`` is an instance of (``TypeError``: none)."""
    for protocol in PROTOCOLS.values():
        if isinstance(row, protocol.row_class):
            return protocol
    raise TypeError(f"not a row of any protocol: {type(row).__name__}")


def run_unit(unit: Any) -> Iterator[Any]:
    """Run a work unit of any protocol: what an executor's worker calls (its protocol's
    :meth:`~galilai_detect.bench.protocol.SweepProtocol.run_unit`)."""
    return protocol_of(unit).run_unit(unit)
