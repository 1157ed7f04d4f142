"""The results store: one SQLite file, one row per (sweep, cell, detector, seed).

Durability: the database runs in WAL mode with ``synchronous=FULL`` and every finished row is
committed in its own transaction, so a run killed at any moment (``SIGKILL`` included) loses at
most the cells that were being computed, never a committed row, and leaves a consistent file.
Only the driver process writes; workers hand their results to it.

Rows are keyed by the sweep's *task* (env, factors and values: :meth:`Sweep.task_identity`), the
detector's label and configuration (:meth:`DetectorSpec.config_id`), the seed and the cell. So
a rerun of a sweep finds the rows it already has, and so do runs of the same sweep with fewer
detectors or more seeds. Resume semantics: a rerun skips rows whose status is ``ok``; rows whose
status is ``error`` are computed again (and replaced, ``attempts`` counting the tries) unless
the run is asked to keep them.

Each protocol (:mod:`~galilai_detect.bench.protocols`) has a table of its own, derived from its
row class: ``results`` from :class:`~galilai_detect.bench.row.ResultRow`, ``passive_results``
from :class:`~galilai_detect.bench.row.PassiveRow`: one column per field, in field order (plus
the row number ``id``). Text, integer and float fields are
columns of those types, booleans 0/1 integers, the other fields (``params``, ``versions``,
``info``) JSON text. A field that may be ``None`` is a nullable column; a NaN in a nullable
float column (a score) is stored as NULL.

Claims: drivers that share a store claim the cells they are about to compute in a ``claims``
table (one row per cell, keyed like its result row, with the owner, its heartbeat and the
lease's expiry; :mod:`galilai_detect.bench.lease`): :meth:`ResultStore.claim` grants, in one
``BEGIN IMMEDIATE`` transaction, the cells that have no finished row and no live claim of another
driver, and :meth:`ResultStore.write` releases a cell's claim in the transaction that commits its
row. Claims are coordination, not results: the table is not part of the schema version. (Its
``unit_key`` column holds a cell's key, :meth:`SweepProtocol.cell_key
<galilai_detect.bench.protocol.SweepProtocol.cell_key>`; stored files fix the column's name.)

Versions: a store records its :data:`SCHEMA_VERSION`. Version 3 rows have a
``calibration_time`` column (sweeps may calibrate their detectors on probe envs); version 2
rows were computed under the ``SeedSequence`` seeding (:mod:`galilai_detect.seeding`) before
calibration probes existed, version 1 rows under the earlier SHA-256 seeds. An older store can be
read (``galilai bench report``; a column it lacks reads as ``None``) but not resumed or extended,
except a version 3 store: version 4 only adds the ``passive_results`` table (the rows of passive
sweeps, :class:`~galilai_detect.bench.row.PassiveRow`, keyed by task, detector, seed and
``(factor, shift, shift_value, aggregate)``), so a version 3 store is brought to version 4 on its
first write, its rows kept as they are.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import secrets
import sqlite3
import time
import typing
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from galilai_detect.bench.lease import JOURNAL_MODES, LeaseOwner, check_lease_seconds
from galilai_detect.bench.protocol import SweepProtocol
from galilai_detect.bench.protocols import DEFAULT_PROTOCOL, PROTOCOLS, protocol_named, protocol_of, protocol_of_row
from galilai_detect.bench.row import ResultRow, Row, RowStatus, utc_now
from galilai_detect.bench.sweep import AnySweep, canonical_json, sweep_from_dict
from galilai_detect.jsonable import to_jsonable

__all__ = ["ResultStore", "SCHEMA_VERSION", "RESULT_COLUMNS", "PASSIVE_COLUMNS", "JOURNAL_MODES", "RowKey", "Claims",
           "DB_NAME", "utc_now"]

#: The database file inside a run's output directory.
DB_NAME = "results.db"

#: ``(task_id, detector, detector_config, seed, *cell)``: a row's key (its row class's
#: :attr:`~galilai_detect.bench.row.Row.key_fields`: an active cell is ``(unseen_value,
#: seen_value)``, a passive one ``(factor, shift, shift_value, aggregate)``).
RowKey = tuple[Any, ...]

#: The store's format and the meaning of its rows (2: rows seeded by ``SeedSequence`` spawning;
#: 3: and a ``calibration_time`` column; 4: and a ``passive_results`` table).
SCHEMA_VERSION = 4

#: Stores of this version are brought to :data:`SCHEMA_VERSION` on their first write: their
#: rows mean what they meant (version 4 only adds the passive table).
_MIGRATABLE = 3



#: Column types by a field's type; ``object`` stands for every other type, stored as JSON text.
_SQL_TYPES: dict[type, str] = {str: "TEXT", int: "INTEGER", float: "REAL", bool: "INTEGER", RowStatus: "TEXT",
                               object: "TEXT"}


@dataclasses.dataclass(frozen=True)
class _Column:
    """How one row field is stored."""

    name: str
    python_type: type  # a key of _SQL_TYPES
    nullable: bool
    default: Any

    def ddl(self) -> str:
        parts = [self.name, _SQL_TYPES[self.python_type]]
        if not self.nullable:
            parts.append("NOT NULL")
        if self.default is not dataclasses.MISSING and self.default is not None:
            parts.append(f"DEFAULT {self.default!r}")
        if self.python_type is bool:
            parts.append(f"CHECK ({self.name} IN (0, 1))")
        if self.python_type is RowStatus:
            parts.append(f"CHECK ({self.name} IN ({', '.join(repr(s.value) for s in RowStatus)}))")
        return " ".join(parts)

    def to_sql(self, value: Any) -> Any:
        if value is None:
            return None
        if self.python_type is RowStatus:
            return RowStatus(value).value
        if self.python_type is bool:
            return int(bool(value))
        if self.python_type in (int, str):
            return self.python_type(value)
        if self.python_type is float:
            value = float(value)
            return None if self.nullable and math.isnan(value) else value
        if self.python_type is object:
            return json.dumps(to_jsonable(value, default=repr), sort_keys=True)
        return value

    def from_sql(self, value: Any) -> Any:
        if value is None:
            return None
        if self.python_type is bool:
            return bool(value)
        if self.python_type is object:
            return json.loads(value)
        return value


def _columns(row_class: type[Row]) -> tuple[_Column, ...]:
    hints = typing.get_type_hints(row_class)
    out = []
    for f in dataclasses.fields(row_class):
        args = typing.get_args(hints[f.name])
        nullable = type(None) in args
        base = next((a for a in args if a is not type(None)), hints[f.name]) if nullable else hints[f.name]
        python_type = base if base in _SQL_TYPES else object
        out.append(_Column(f.name, python_type, nullable, f.default))
    return tuple(out)


@dataclasses.dataclass(frozen=True)
class _Table:
    """A protocol's table: its columns, key, and the statements that find and upsert rows."""

    protocol: SweepProtocol
    columns: tuple[_Column, ...]

    @property
    def name(self) -> str:
        return self.protocol.table

    @property
    def key_fields(self) -> tuple[str, ...]:
        return self.protocol.key_fields

    @property
    def column_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.columns)

    @property
    def find(self) -> str:
        return f"SELECT status, attempts FROM {self.name} WHERE {' AND '.join(f'{k} = ?' for k in self.key_fields)}"

    @property
    def upsert(self) -> str:
        # A new row is inserted; an error row with the same key is replaced and its attempts counted.
        names = self.column_names
        return (f"INSERT INTO {self.name} ({', '.join(names)}) VALUES ({', '.join('?' for _ in names)}) "
                f"ON CONFLICT ({', '.join(self.key_fields)}) DO UPDATE SET "
                + ", ".join(f"{c} = excluded.{c}" for c in names if c not in self.key_fields and c != "attempts")
                + f", attempts = {self.name}.attempts + 1 WHERE {self.name}.status = '{RowStatus.ERROR.value}'")

    def ddl(self) -> str:
        checks = [*self.protocol.table_checks, _ERROR_HAS_TRACEBACK]
        body = ",\n    ".join([*(c.ddl() for c in self.columns), *checks, f"UNIQUE ({', '.join(self.key_fields)})"])
        return f"CREATE TABLE IF NOT EXISTS {self.name} (\n    id INTEGER PRIMARY KEY,\n    {body}\n);"


_ERROR_HAS_TRACEBACK = f"CHECK (status = '{RowStatus.OK.value}' OR traceback IS NOT NULL)"
#: Every protocol's table, by protocol name.
_TABLES = {name: _Table(p, _columns(p.row_class)) for name, p in PROTOCOLS.items()}

#: The columns of the ``results`` table, in table order (``id`` excluded): the ResultRow fields.
RESULT_COLUMNS = _TABLES["active"].column_names
#: The columns of the ``passive_results`` table: the :class:`PassiveRow` fields.
PASSIVE_COLUMNS = _TABLES["passive"].column_names

_SCHEMA = f"""
CREATE TABLE IF NOT EXISTS meta (
    key TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS sweeps (
    sweep_id TEXT PRIMARY KEY,
    task_id TEXT NOT NULL,
    name TEXT NOT NULL,
    spec TEXT NOT NULL,
    registered_at TEXT NOT NULL
);
{chr(10).join(t.ddl() for t in _TABLES.values())}
CREATE TABLE IF NOT EXISTS claims (
    unit_key TEXT PRIMARY KEY,
    owner TEXT NOT NULL,
    machine TEXT,
    pid INTEGER NOT NULL,
    claimed_at REAL NOT NULL,
    heartbeat REAL NOT NULL,
    expires REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS claims_owner ON claims (owner);
INSERT OR IGNORE INTO meta VALUES ('schema_version', '{SCHEMA_VERSION}');
"""


@dataclasses.dataclass(frozen=True)
class Claims:
    """What :meth:`ResultStore.claim` found for the keys asked about (each in one list, in order)."""

    granted: list[RowKey]
    """Now held by the caller."""
    elsewhere: list[RowKey]
    """Held by another driver whose lease runs."""
    done: list[RowKey]
    """Finished: an ``ok`` row, or an ``error`` row the caller does not retry."""



#: Seconds a store waits for another connection's lock (SQLite's busy timeout, and the retries
#: of a journal-mode switch, for which SQLite does not wait).
LOCK_TIMEOUT = 60.0


class ResultStore:
    """A results database (created on first use). Use as a context manager or call :meth:`close`.

    Args:
        path: The SQLite file.
        journal_mode: ``"wal"`` or ``"delete"`` (:data:`JOURNAL_MODES`), or None (default): the
            one the store was created with (``"wal"`` for a new store). A store keeps the mode it
            was created with: every process that opens it uses that one.

    A new store is made whole beside ``path`` and linked into place, so another process never
    sees it part-made. An existing file is checked before anything is written to it: one that is
    empty (0 bytes), that SQLite cannot read or that fails its ``quick_check``, or an SQLite
    database without the store's tables, is refused and left as it is.

    Raises:
        ValueError: The file is not a sound results store (see above), was written by a newer
            galilai (a higher schema version), cannot be opened or created (a read-only
            directory), or ``journal_mode`` is unknown or not the store's.
    """

    def __init__(self, path: str | Path, journal_mode: str | None = None) -> None:
        if journal_mode is not None and journal_mode not in JOURNAL_MODES:
            raise ValueError(f"unknown journal mode {journal_mode!r}; use one of {JOURNAL_MODES}")
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ValueError(f"cannot make the directory of results store {self.path}: {_os_reason(e)}") from None
        _create_if_absent(self.path, journal_mode or "wal")
        # Autocommit mode: transactions are explicit, one per written row.
        self._conn = sqlite3.connect(self.path, isolation_level=None, timeout=LOCK_TIMEOUT)
        self._conn.row_factory = sqlite3.Row
        try:
            self._open(journal_mode)
        except BaseException:
            self._conn.close()
            raise

    def _open(self, journal_mode: str | None) -> None:
        """Check that the file is a sound store (before anything is written to it), then set its
        journal mode and bring its tables up to date."""
        _check_is_store(self.path, self._conn)
        try:
            recorded = self._recorded_journal_mode()
            if journal_mode is not None and recorded is not None and journal_mode != recorded:
                raise ValueError(f"{self.path} uses journal mode {recorded!r}, not {journal_mode!r}: every driver "
                                 "of a store uses the mode the store was created with")
            #: The SQLite journal mode in use (one of :data:`JOURNAL_MODES`).
            self.journal_mode = journal_mode or recorded or "wal"
            mode = self._switch_journal_mode()
            if mode.lower() != self.journal_mode:
                raise RuntimeError(f"{self.path}: SQLite refused journal mode {self.journal_mode!r} ({mode}; is the "
                                   "file open elsewhere in another journal mode?)")
            self._conn.execute("PRAGMA synchronous=FULL")
            # One transaction: the tables a store of an older version lacks (none of a new store's)
            self._conn.executescript(f"BEGIN IMMEDIATE; {_SCHEMA} INSERT OR IGNORE INTO meta VALUES "
                                     f"('journal_mode', '{self.journal_mode}'); COMMIT;")
            row = self._conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
        except sqlite3.OperationalError as e:  # a read-only file or directory, a lock held too long
            raise ValueError(f"cannot open results store {self.path}: {e}") from None
        if row is None:
            raise ValueError(f"results store {self.path} is corrupt (it records no schema version); it is left as "
                             "it is: restore it from a copy, or run into another directory")
        #: The schema version of the file (lower than :data:`SCHEMA_VERSION`: read-only).
        self.schema_version = int(row[0])
        if self.schema_version > SCHEMA_VERSION:
            raise ValueError(f"{self.path} has schema version {self.schema_version}; "
                             f"this galilai reads up to {SCHEMA_VERSION}")

    def _switch_journal_mode(self) -> str:
        """``PRAGMA journal_mode`` to :attr:`journal_mode`: the mode SQLite reports, or its error.

        A store is created in its journal mode (:func:`_create_if_absent`), so this is a no-op
        except on a store of another mode (refused above unless it recorded none). A real switch
        needs an exclusive lock, and while another connection is mid-write SQLite answers
        "database is locked" at once instead of waiting, to rule out a deadlock: retry that for up to :data:`LOCK_TIMEOUT`
        (a lock that outlasts it, as when another process keeps the file open in the other mode,
        is then reported). Any other error is returned at once.
        """
        deadline = time.monotonic() + LOCK_TIMEOUT
        while True:
            try:
                return self._conn.execute(f"PRAGMA journal_mode={self.journal_mode.upper()}").fetchone()[0]
            except sqlite3.OperationalError as e:
                if "locked" not in str(e) or time.monotonic() > deadline:
                    return str(e)
            time.sleep(0.05)

    def _recorded_journal_mode(self) -> str | None:
        """The journal mode the store was created with (None: a new file, or one from before
        stores recorded it, which used WAL)."""
        try:
            row = self._conn.execute("SELECT value FROM meta WHERE key = 'journal_mode'").fetchone()
        except sqlite3.OperationalError:  # no meta table (not a store: refused before this)
            return None
        return None if row is None else str(row[0])

    # -- lifecycle -------------------------------------------------------------------------------
    def close(self) -> None:
        self._conn.close()

    def __enter__(self) -> "ResultStore":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- sweeps ----------------------------------------------------------------------------------
    def register_sweep(self, sweep: AnySweep) -> str:
        """Remember ``sweep`` as the latest registered (a sweep registered before moves to the
        end of :meth:`sweeps`, its ``registered_at`` now); return its identity."""
        self._check_writable()
        sweep_id = sweep.identity()
        with self._transaction():
            # REPLACE: a new rowid, so the order of sweeps() is that of their latest runs even
            # within a millisecond
            self._conn.execute(
                "INSERT OR REPLACE INTO sweeps VALUES (?, ?, ?, ?, ?)",
                (sweep_id, sweep.task_identity(), sweep.name, canonical_json(sweep.to_dict()), utc_now()),
            )
        return sweep_id

    def sweeps(self) -> list[AnySweep]:
        """The sweeps registered, by their latest registration, the latest last (active
        :class:`Sweep`, :class:`PassiveSweep` and harm sweeps alike): a run registers its sweep
        each time it starts, so the last of a name is the one last run."""
        rows = self._conn.execute("SELECT spec FROM sweeps ORDER BY registered_at, rowid").fetchall()
        return [sweep_from_dict(json.loads(r["spec"])) for r in rows]

    # -- rows ------------------------------------------------------------------------------------
    def write(self, row: Row | Mapping[str, Any], owner: LeaseOwner | None = None) -> bool:
        """Commit one finished row in its own transaction.

        A new row is inserted; an ``error`` row with the same key is replaced (``attempts``
        incremented); an ``ok`` row is never overwritten. Returns whether the row was written.

        Args:
            row: The row (it goes to its protocol's table: a :class:`PassiveRow` to
                ``passive_results``), or a dict of an active row's fields (:meth:`ResultRow.from_dict`).
            owner: Release this driver's claim on the row's cell in the same transaction (so a
                kill between the two cannot leave a finished cell claimed, nor a released one unwritten).

        Raises:
            ValueError: A dict that is not a valid row, or a store of an older schema version.
        """
        self._check_writable()
        if not isinstance(row, Row):
            row = ResultRow.from_dict(row)
        table = _TABLES[protocol_of_row(row).name]
        values = [c.to_sql(getattr(row, c.name)) for c in table.columns]
        with self._transaction():
            cur = self._conn.execute(table.upsert, values)
            written = cur.rowcount > 0
            if owner is not None:
                self._conn.execute("DELETE FROM claims WHERE unit_key = ? AND owner = ?",
                                   (table.protocol.cell_key(row.key), owner.id))
        return written

    # -- claims ----------------------------------------------------------------------------------
    def claim(self, owner: LeaseOwner, keys: Sequence[RowKey], lease: float,
              retry: Mapping[RowKey, int] | None = None, protocol: str = DEFAULT_PROTOCOL) -> Claims:
        """Claim for ``owner``, for ``lease`` seconds, those of the cells ``keys`` that are to do
        and not held by another driver, in one ``BEGIN IMMEDIATE`` transaction (so two drivers
        never both get a cell).

        A cell is to do when it has no row, or an ``error`` row whose ``attempts`` equal
        ``retry[key]`` (the count the caller saw when it planned: an error row written or retried
        since is done for it). Another driver's claim is taken over when its lease has expired,
        or at once when that driver ran on this machine and its process is gone. The keys are
        row keys of ``protocol``'s table.

        Raises:
            ValueError: A lease that is not a positive number of seconds, or a store of an older
                schema version.
        """
        self._check_writable()
        lease = check_lease_seconds(lease)
        table = _table(protocol)
        retry = retry or {}
        granted, elsewhere, done = [], [], []
        with self._transaction():
            now = time.time()
            for key in keys:
                found = self._conn.execute(table.find, key).fetchone()
                if found is not None and not (found["status"] == RowStatus.ERROR.value
                                              and retry.get(key) == found["attempts"]):
                    done.append(key)
                    continue
                name = table.protocol.cell_key(key)
                held = self._conn.execute("SELECT owner, machine, pid, expires FROM claims WHERE unit_key = ?",
                                          (name,)).fetchone()
                if (held is not None and held["owner"] != owner.id and held["expires"] > now
                        and not owner.is_dead(held["machine"], held["pid"])):
                    elsewhere.append(key)
                    continue
                self._conn.execute("INSERT OR REPLACE INTO claims VALUES (?, ?, ?, ?, ?, ?, ?)",
                                   (name, owner.id, owner.machine, owner.pid, now, now, now + lease))
                granted.append(key)
        return Claims(granted, elsewhere, done)

    def renew(self, owner: LeaseOwner, lease: float) -> int:
        """Extend every claim of ``owner`` to ``lease`` seconds from now; return how many it holds."""
        lease = check_lease_seconds(lease)
        with self._transaction():
            now = time.time()
            cur = self._conn.execute("UPDATE claims SET heartbeat = ?, expires = ? WHERE owner = ?",
                                     (now, now + lease, owner.id))
        return cur.rowcount

    def release(self, owner: LeaseOwner) -> int:
        """Drop every claim of ``owner`` (a driver leaving); return how many there were."""
        with self._transaction():
            cur = self._conn.execute("DELETE FROM claims WHERE owner = ?", (owner.id,))
        return cur.rowcount

    def claims(self) -> list[dict[str, Any]]:
        """The claims held, as dicts: ``key`` (a :data:`RowKey`), ``owner``, ``machine``, ``pid``
        and the ``claimed_at``, ``heartbeat`` and ``expires`` times (Unix seconds)."""
        rows = self._conn.execute("SELECT * FROM claims ORDER BY claimed_at, unit_key").fetchall()
        return [{"key": tuple(json.loads(r["unit_key"])), **{k: r[k] for k in r.keys() if k != "unit_key"}}
                for r in rows]

    def error_attempts(self, sweep: AnySweep) -> dict[RowKey, int]:
        """``attempts`` of each of the sweep's ``error`` rows, by key (what :meth:`claim` retries)."""
        fields = _table_of(sweep).key_fields
        return {tuple(r[k] for k in fields): r["attempts"] for r in self._rows_of(sweep, (RowStatus.ERROR,))}

    def stored_params(self, sweep: AnySweep, spec: Any) -> Any:
        """The resolved parameters (``params`` field) of one finished row of ``spec`` (a
        :class:`~galilai_detect.bench.sweep_base.DetectorSpec`) in ``sweep``, or ``None`` if it has none."""
        table = _table_of(sweep)
        row = self._conn.execute(
            f"SELECT params FROM {table.name} WHERE task_id = ? AND detector = ? AND detector_config = ? "
            "AND status = ? ORDER BY id LIMIT 1",
            (sweep.task_identity(), spec.key, spec.config_id(), RowStatus.OK.value)).fetchone()
        return None if row is None or row["params"] is None else json.loads(row["params"])

    def done_keys(self, sweep: AnySweep, include_errors: bool = False) -> set[tuple[Any, ...]]:
        """``(detector label, seed, *cell)`` of the sweep's rows that a run skips: those with status
        ``ok`` (and ``error`` ones too if ``include_errors``). An active cell is ``(unseen value,
        seen value)``, a passive one ``(factor, shift, shift value, aggregate)``."""
        statuses = (RowStatus.OK, RowStatus.ERROR) if include_errors else (RowStatus.OK,)
        cell = _table_of(sweep).protocol.row_class.cell_fields
        return {(r["detector"], r["seed"], *(r[c] for c in cell)) for r in self._rows_of(sweep, statuses)}

    def rows(self, sweep: AnySweep | None = None, status: RowStatus | str | None = None,
             protocol: str = DEFAULT_PROTOCOL) -> list[dict[str, Any]]:
        """Rows as dicts: ``id`` and every row field, JSON decoded, ``status`` a string; those of
        ``sweep`` (its task, its detectors' labels and configurations, its seeds) if given, and of
        one ``status`` if given. Without a sweep, ``protocol`` chooses the table: ``"active"``
        (:class:`ResultRow`) or ``"passive"`` (:class:`PassiveRow`); a sweep chooses its own."""
        statuses = (RowStatus(status),) if status else tuple(RowStatus)
        table = _table(protocol) if sweep is None else _table_of(sweep)
        if sweep is None:
            marks = ", ".join("?" for _ in statuses)
            raw = self._conn.execute(f"SELECT * FROM {table.name} WHERE status IN ({marks}) ORDER BY id",
                                     [s.value for s in statuses]).fetchall()
        else:
            raw = self._rows_of(sweep, statuses)
        return [_decode(r, table) for r in raw]

    def column_names(self, protocol: str = DEFAULT_PROTOCOL) -> tuple[str, ...]:
        """The columns of ``protocol``'s table, in order (``id`` excluded): its row class's fields."""
        return _table(protocol).column_names

    def count(self, protocol: str | None = None) -> int:
        """How many rows the store holds (of one ``protocol``'s table, ``"active"`` or ``"passive"``, if given)."""
        tables = _TABLES.values() if protocol is None else [_table(protocol)]
        return sum(int(self._conn.execute(f"SELECT COUNT(*) FROM {t.name}").fetchone()[0]) for t in tables)

    def _rows_of(self, sweep: AnySweep, statuses: Iterable[RowStatus]) -> list[sqlite3.Row]:
        statuses = tuple(statuses)
        table = _table_of(sweep)
        pairs = [(d.key, d.config_id()) for d in sweep.detectors]
        raw = self._conn.execute(
            f"SELECT * FROM {table.name} WHERE task_id = ? AND status IN ({', '.join('?' for _ in statuses)}) "
            "ORDER BY id",
            (sweep.task_identity(), *(s.value for s in statuses)),
        ).fetchall()
        seeds = set(sweep.seeds)
        return [r for r in raw if (r["detector"], r["detector_config"]) in pairs and r["seed"] in seeds]

    def _check_writable(self) -> None:
        if self.schema_version == _MIGRATABLE:
            # version 3 rows mean what version 4 rows mean; the passive table already exists (the
            # schema script creates missing tables at every open): only the version changes
            with self._transaction():
                self._conn.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION),))
            self.schema_version = SCHEMA_VERSION
        if self.schema_version < SCHEMA_VERSION:
            raise ValueError(
                f"{self.path} is a version {self.schema_version} results store, written by an earlier galilai "
                f"whose rows differ from this version's (version {SCHEMA_VERSION}): they cannot be resumed or "
                "extended. Run into a new directory (`galilai bench report` still reads this one)")

    @contextlib.contextmanager
    def _transaction(self) -> Iterator[None]:
        self._conn.execute("BEGIN IMMEDIATE")
        try:
            yield
        except BaseException:
            self._conn.execute("ROLLBACK")
            raise
        self._conn.execute("COMMIT")


def _os_reason(e: OSError) -> str:
    """An ``OSError`` in a few words: ``"Permission denied"``, ``"Not a directory"``."""
    return e.strerror or str(e)


def _create_if_absent(path: Path, journal_mode: str) -> None:
    """Create the store ``path`` names, whole, if there is no file there.

    The tables and version are written into a hidden sibling file in ``journal_mode``, which is
    then hard-linked to ``path`` (an atomic step that fails if ``path`` exists: a driver that
    loses the race to another uses the other's store). So a file at ``path`` is never one a store
    is still being made in: an empty or part-made ``results.db`` is not one this code wrote, and
    :func:`_check_is_store` refuses it.
    """
    if path.exists() or path.is_symlink():
        return
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.new")
    try:
        conn = sqlite3.connect(tmp, isolation_level=None, timeout=LOCK_TIMEOUT)
        try:
            conn.execute(f"PRAGMA journal_mode={journal_mode.upper()}")
            conn.execute("PRAGMA synchronous=FULL")
            conn.executescript(f"BEGIN IMMEDIATE; {_SCHEMA} INSERT INTO meta VALUES ('journal_mode', "
                               f"'{journal_mode}'); COMMIT;")
        finally:
            conn.close()  # a WAL file is checkpointed into tmp and removed
        try:
            os.link(tmp, path)
        except FileExistsError:
            pass  # another driver made the store first: this one uses it
        except OSError:  # a file system without hard links: a rename, unless the store appeared meanwhile
            if not path.exists():
                os.replace(tmp, path)
    except sqlite3.OperationalError as e:
        raise ValueError(f"cannot create results store {path}: {e} (is {path.parent} writable?)") from None
    except OSError as e:
        raise ValueError(f"cannot create results store {path}: {_os_reason(e)}") from None
    finally:
        for leftover in (tmp, *(tmp.with_name(tmp.name + end) for end in ("-journal", "-wal", "-shm"))):
            with contextlib.suppress(OSError):
                leftover.unlink()


def _check_is_store(path: Path, conn: sqlite3.Connection) -> None:
    """``ValueError`` unless ``path`` (open on ``conn``) is a sound results store; only reads it.

    Refused, and left as they are: a file of zero bytes (SQLite would take it for a new database;
    a store is never left empty, :func:`_create_if_absent`), a file SQLite cannot read, an SQLite
    database without the store's ``meta`` table, and one that fails SQLite's ``quick_check``.
    """
    if not path.is_file():
        raise ValueError(f"results store {path} is not a file")
    if path.stat().st_size == 0:
        raise ValueError(f"results store {path} is empty (0 bytes), which no galilai store is; it is left as it "
                         "is: remove it to start a new store there, or run into another directory")
    try:
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        problems = [] if "meta" not in tables else [r[0] for r in conn.execute("PRAGMA quick_check(1)")]
    except sqlite3.OperationalError as e:
        raise ValueError(f"cannot open results store {path}: {e}") from None
    except sqlite3.DatabaseError as e:  # not a database at all, or pages SQLite cannot read
        raise ValueError(f"results store {path} is corrupt ({e}); it is left as it is: restore it from a copy, "
                         "or run into another directory") from None
    if not tables:
        raise ValueError(f"results store {path} holds no tables (a store an earlier galilai began and did not "
                         "finish, or none); it is left as it is: remove it to start a new store there, or run "
                         "into another directory")
    if "meta" not in tables:
        raise ValueError(f"{path} is an SQLite database but not a galilai results store (it has no meta table); "
                         "it is left as it is: run into another directory")
    if problems != ["ok"]:
        raise ValueError(f"results store {path} is corrupt (SQLite's check: {problems[0]}); it is left as it is: "
                         "restore it from a copy, or run into another directory")


def _table(protocol: str) -> _Table:
    """The table of the protocol called ``protocol`` (``ValueError``: no such protocol)."""
    return _TABLES[protocol_named(protocol).name]


def _table_of(sweep: AnySweep) -> _Table:
    return _TABLES[protocol_of(sweep).name]


def _decode(row: sqlite3.Row, table: _Table) -> dict[str, Any]:
    present = set(row.keys())  # an older store lacks the newer columns: they read as None
    out = {"id": row["id"]}
    out.update((c.name, c.from_sql(row[c.name]) if c.name in present else None) for c in table.columns)
    return out
