"""Leases on cells: how several drivers share one results store without computing a cell twice.

A driver claims the cells of a work unit in the store (:meth:`ResultStore.claim
<galilai_detect.bench.store.ResultStore.claim>`) before it runs the unit, renews its claims from a
:class:`Heartbeat` thread while they run and releases each claim in the transaction that commits
the cell's row. A claim whose lease has expired, because its driver was killed or froze, goes to
whoever asks next. On one machine a claim also ends as soon as its driver's process is gone
(:meth:`LeaseOwner.is_dead`), so a driver restarted after ``kill -9`` does not wait for the lease.

The heartbeat knows the store only as something that renews claims (:class:`ClaimRenewer`),
opened by a function the driver gives it, so this module does not depend on the store's.
"""

from __future__ import annotations

import os
import secrets
import socket
import sqlite3
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

__all__ = ["LeaseOwner", "Heartbeat", "ClaimRenewer", "DEFAULT_LEASE_SECONDS", "JOURNAL_MODES", "machine_id",
           "check_lease_seconds"]

#: How long a claim lasts without a heartbeat (a driver renews it every sixth of that).
DEFAULT_LEASE_SECONDS = 60.0

#: SQLite journal modes a store may use: ``wal`` (default: drivers on one machine) or ``delete``
#: (a store on a network file system shared by several machines, where WAL's shared memory
#: cannot work).
JOURNAL_MODES = ("wal", "delete")


def machine_id() -> str | None:
    """An identity of this kernel's process-id space: two processes with the same value see the
    same pids (the boot id and the pid namespace, on Linux); ``None`` where it is unknown.

    A host name is not enough: machines and containers may share one, and a pid looked up in
    another pid namespace says nothing.
    """
    if not sys.platform.startswith("linux"):
        return None
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
        return f"{boot}/{os.readlink('/proc/self/ns/pid')}"
    except OSError:
        return None


def pid_is_gone(pid: int) -> bool:
    """Whether no live process ``pid`` exists here (a zombie counts as gone). Linux only: reads
    ``/proc`` rather than sending a signal, which on Windows would terminate the process."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return True
    except (OSError, IndexError):
        return False
    return state in ("Z", "X")


def check_lease_seconds(lease: float) -> float:
    """``lease`` as a float, or ``ValueError`` if it is not a positive finite number of seconds."""
    try:
        value = float(lease)
    except (TypeError, ValueError):
        raise ValueError(f"the lease must be a number of seconds, got {lease!r}") from None
    if not 0 < value < float("inf"):
        raise ValueError(f"the lease must be a positive number of seconds, got {lease!r}")
    return value


@dataclass(frozen=True)
class LeaseOwner:
    """A driver that holds claims: its host, pid, a random token (pids are reused) and
    :func:`machine_id`."""

    host: str
    pid: int
    token: str
    machine: str | None

    @classmethod
    def this_process(cls) -> "LeaseOwner":
        """A new owner for this process (each run gets its own token)."""
        return cls(socket.gethostname(), os.getpid(), secrets.token_hex(4), machine_id())

    @property
    def id(self) -> str:
        """``host:pid:token``, as the store records it."""
        return f"{self.host}:{self.pid}:{self.token}"

    def is_dead(self, machine: str | None, pid: int) -> bool:
        """Whether the owner of a claim recorded with ``machine`` and ``pid`` is known to be gone:
        only when it ran in this process-id space and its pid no longer exists. Elsewhere only
        its lease can tell."""
        return self.machine is not None and machine == self.machine and pid_is_gone(pid)


class ClaimRenewer(Protocol):
    """What the heartbeat needs of a store (:class:`~galilai_detect.bench.store.ResultStore` is one)."""

    def renew(self, owner: LeaseOwner, lease: float) -> int:
        """Extend every claim of ``owner`` to ``lease`` seconds from now; return how many it holds."""

    def close(self) -> None:
        """Close the connection."""


class Heartbeat(threading.Thread):
    """Renews every claim of ``owner`` every ``lease / 6`` seconds, on a store connection of its
    own (``open_store()``, opened at the first beat, in this thread), until :meth:`stop`. A
    thread rather than the driver's loop: the inline executor computes a whole cell inside that
    loop, which may take longer than a lease."""

    def __init__(self, open_store: Callable[[], ClaimRenewer], owner: LeaseOwner, lease: float) -> None:
        super().__init__(name="galilai-bench-heartbeat", daemon=True)
        self.open_store, self.owner, self.lease = open_store, owner, lease
        self._stopped = threading.Event()

    def run(self) -> None:
        store = None
        try:
            while not self._stopped.wait(self.lease / 6):
                try:
                    store = store or self.open_store()
                    store.renew(self.owner, self.lease)
                # busy beyond the store's timeout (opening it says so in a ValueError): next beat
                except (sqlite3.Error, RuntimeError, ValueError):
                    pass
        finally:
            if store is not None:
                store.close()

    def stop(self) -> None:
        """Stop renewing (and wait for the thread)."""
        self._stopped.set()
        self.join()
