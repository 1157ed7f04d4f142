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

The ``results`` table is derived from :class:`~galilai_detect.bench.row.ResultRow`: one column
per field, in field order (plus the row number ``id``). Text, integer and float fields are
columns of those types, booleans 0/1 integers, the other fields (``params``, ``versions``,
``info``) JSON text. A field that may be ``None`` is a nullable column; a NaN in a nullable
float column (a score) is stored as NULL.

Claims: drivers that share a store claim the cells they are about to compute in a ``claims``
table (one row per cell, keyed like its result row, with the owner, its heartbeat and the
lease's expiry; :mod:`galilai_detect.bench.lease`): :meth:`ResultStore.claim` grants, in one
``BEGIN IMMEDIATE`` transaction, the cells that have no finished row and no live claim of another
driver, and :meth:`ResultStore.write` releases a cell's claim in the transaction that commits its
row. Claims are coordination, not results: the table is not part of the schema version.

Versions: a store records its :data:`SCHEMA_VERSION`. Version 3 rows have a
``calibration_time`` column (sweeps may calibrate their detectors on probe envs); version 2
rows were computed under the ``SeedSequence`` seeding (:mod:`galilai_detect.seeding`) before
calibration probes existed, version 1 rows under the earlier SHA-256 seeds. An older store can be
read (``galilai bench report``; a column it lacks reads as ``None``) but not resumed or extended.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import sqlite3
import time
import typing
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from galilai_detect.bench.lease import LeaseOwner, check_lease_seconds
from galilai_detect.bench.row import KEY_FIELDS, ResultRow, RowStatus, utc_now
from galilai_detect.bench.sweep import Sweep, canonical_json
from galilai_detect.jsonable import to_jsonable

__all__ = ["ResultStore", "SCHEMA_VERSION", "RESULT_COLUMNS", "JOURNAL_MODES", "RowKey", "Claims", "row_key",
           "utc_now"]

#: ``(task_id, detector, detector_config, seed, unseen_value, seen_value)``: a row's key (:data:`KEY_FIELDS`).
RowKey = tuple[str, str, str, int, float, float]

#: SQLite journal modes a store may use: ``wal`` (default: one machine) or ``delete`` (a store
#: on a network file system shared by several machines, where WAL's shared memory cannot work).
JOURNAL_MODES = ("wal", "delete")

#: The store's format and the meaning of its rows (2: rows seeded by ``SeedSequence`` spawning;
#: 3: and a ``calibration_time`` column).
SCHEMA_VERSION = 3

#: The columns a result row carries, in table order (``id`` excluded): the ResultRow fields.
RESULT_COLUMNS = tuple(f.name for f in dataclasses.fields(ResultRow))


#: Column types by a field's type; ``object`` stands for every other type, stored as JSON text.
_SQL_TYPES: dict[type, str] = {str: "TEXT", int: "INTEGER", float: "REAL", bool: "INTEGER", RowStatus: "TEXT",
                               object: "TEXT"}


@dataclasses.dataclass(frozen=True)
class _Column:
    """How one ResultRow field is stored."""

    name: str
    kind: type  # a key of _SQL_TYPES
    nullable: bool
    default: Any

    def ddl(self) -> str:
        parts = [self.name, _SQL_TYPES[self.kind]]
        if not self.nullable:
            parts.append("NOT NULL")
        if self.default is not dataclasses.MISSING and self.default is not None:
            parts.append(f"DEFAULT {self.default!r}")
        if self.kind is bool:
            parts.append(f"CHECK ({self.name} IN (0, 1))")
        if self.kind is RowStatus:
            parts.append(f"CHECK ({self.name} IN ({', '.join(repr(s.value) for s in RowStatus)}))")
        return " ".join(parts)

    def to_sql(self, value: Any) -> Any:
        if value is None:
            return None
        if self.kind is RowStatus:
            return RowStatus(value).value
        if self.kind is bool:
            return int(bool(value))
        if self.kind in (int, str):
            return self.kind(value)
        if self.kind is float:
            value = float(value)
            return None if self.nullable and math.isnan(value) else value
        if self.kind is object:
            return json.dumps(to_jsonable(value, default=repr), sort_keys=True)
        return value

    def from_sql(self, value: Any) -> Any:
        if value is None:
            return None
        if self.kind is bool:
            return bool(value)
        if self.kind is object:
            return json.loads(value)
        return value


def _columns() -> tuple[_Column, ...]:
    hints = typing.get_type_hints(ResultRow)
    out = []
    for f in dataclasses.fields(ResultRow):
        args = typing.get_args(hints[f.name])
        nullable = type(None) in args
        base = next((a for a in args if a is not type(None)), hints[f.name]) if nullable else hints[f.name]
        kind = base if base in _SQL_TYPES else object
        out.append(_Column(f.name, kind, nullable, f.default))
    return tuple(out)


_COLUMNS = _columns()
_COLUMNS_DDL = ",\n    ".join(c.ddl() for c in _COLUMNS)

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
CREATE TABLE IF NOT EXISTS results (
    id INTEGER PRIMARY KEY,
    {_COLUMNS_DDL},
    CHECK (status = '{RowStatus.ERROR.value}' OR is_ootd IS NOT NULL),
    CHECK (status = '{RowStatus.OK.value}' OR traceback IS NOT NULL),
    UNIQUE ({', '.join(KEY_FIELDS)})
);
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

_FIND_ROW = f"SELECT status, attempts FROM results WHERE {' AND '.join(f'{k} = ?' for k in KEY_FIELDS)}"


def row_key(row: ResultRow | Mapping[str, Any] | sqlite3.Row) -> RowKey:
    """The key of a row (a :class:`ResultRow`, or a dict or database row of its fields)."""
    if isinstance(row, ResultRow):
        return row.key  # type: ignore[return-value]
    return tuple(row[k] for k in KEY_FIELDS)  # type: ignore[return-value]


def unit_key(key: RowKey) -> str:
    """How the claims table names the cell of row key ``key``."""
    task, detector, config, seed, unseen, seen = key
    return json.dumps([task, detector, config, int(seed), float(unseen), float(seen)])


@dataclasses.dataclass(frozen=True)
class Claims:
    """What :meth:`ResultStore.claim` found for the keys asked about (each in one list, in order)."""

    granted: list[RowKey]
    """Now held by the caller."""
    elsewhere: list[RowKey]
    """Held by another driver whose lease runs."""
    done: list[RowKey]
    """Finished: an ``ok`` row, or an ``error`` row the caller does not retry."""

# A new row is inserted; an error row with the same key is replaced and its attempts counted.
_UPSERT = (
    f"INSERT INTO results ({', '.join(RESULT_COLUMNS)}) VALUES ({', '.join('?' for _ in RESULT_COLUMNS)}) "
    f"ON CONFLICT ({', '.join(KEY_FIELDS)}) DO UPDATE SET "
    + ", ".join(f"{c} = excluded.{c}" for c in RESULT_COLUMNS if c not in KEY_FIELDS and c != "attempts")
    + f", attempts = results.attempts + 1 WHERE results.status = '{RowStatus.ERROR.value}'"
)


class ResultStore:
    """A results database (created on first use). Use as a context manager or call :meth:`close`.

    Args:
        path: The SQLite file.
        journal_mode: ``"wal"`` or ``"delete"`` (:data:`JOURNAL_MODES`), or None (default): the
            one the store was created with (``"wal"`` for a new store). A store keeps the mode it
            was created with: every process that opens it uses that one.

    Raises:
        ValueError: The file was written by a newer galilai (a higher schema version), or
            ``journal_mode`` is unknown or not the store's.
    """

    def __init__(self, path: str | Path, journal_mode: str | None = None) -> None:
        if journal_mode is not None and journal_mode not in JOURNAL_MODES:
            raise ValueError(f"unknown journal mode {journal_mode!r}; use one of {JOURNAL_MODES}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # Autocommit mode: transactions are explicit, one per written row.
        self._conn = sqlite3.connect(self.path, isolation_level=None, timeout=60.0)
        self._conn.row_factory = sqlite3.Row
        recorded = self._recorded_journal_mode()
        if journal_mode is not None and recorded is not None and journal_mode != recorded:
            self._conn.close()
            raise ValueError(f"{self.path} uses journal mode {recorded!r}, not {journal_mode!r}: every driver "
                             "of a store uses the mode the store was created with")
        #: The SQLite journal mode in use (one of :data:`JOURNAL_MODES`).
        self.journal_mode = journal_mode or recorded or "wal"
        try:
            mode = self._conn.execute(f"PRAGMA journal_mode={self.journal_mode.upper()}").fetchone()[0]
        except sqlite3.OperationalError as e:  # another process has the file open in the other mode
            mode = str(e)
        if mode.lower() != self.journal_mode:
            self._conn.close()
            raise RuntimeError(f"{self.path}: SQLite refused journal mode {self.journal_mode!r} ({mode}; is the "
                               "file open elsewhere in another journal mode?)")
        self._conn.execute("PRAGMA synchronous=FULL")
        # One transaction: a new file gets its tables and its version together (an old one neither)
        self._conn.executescript(f"BEGIN IMMEDIATE; {_SCHEMA} INSERT OR IGNORE INTO meta VALUES "
                                 f"('journal_mode', '{self.journal_mode}'); COMMIT;")
        row = self._conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
        #: The schema version of the file (lower than :data:`SCHEMA_VERSION`: read-only).
        self.schema_version = int(row[0])
        if self.schema_version > SCHEMA_VERSION:
            self._conn.close()
            raise ValueError(f"{self.path} has schema version {self.schema_version}; "
                             f"this galilai reads up to {SCHEMA_VERSION}")

    def _recorded_journal_mode(self) -> str | None:
        """The journal mode the store was created with (None: a new file, or one from before
        stores recorded it, which used WAL)."""
        try:
            row = self._conn.execute("SELECT value FROM meta WHERE key = 'journal_mode'").fetchone()
        except sqlite3.OperationalError:  # no meta table: a new file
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
    def register_sweep(self, sweep: Sweep) -> str:
        """Remember ``sweep`` (idempotent); return its identity."""
        self._check_writable()
        sweep_id = sweep.identity()
        with self._transaction():
            self._conn.execute(
                "INSERT OR IGNORE INTO sweeps VALUES (?, ?, ?, ?, ?)",
                (sweep_id, sweep.task_identity(), sweep.name, canonical_json(sweep.to_dict()), utc_now()),
            )
        return sweep_id

    def sweeps(self) -> list[Sweep]:
        """The sweeps registered, oldest first."""
        rows = self._conn.execute("SELECT spec FROM sweeps ORDER BY registered_at, rowid").fetchall()
        return [Sweep.from_dict(json.loads(r["spec"])) for r in rows]

    # -- rows ------------------------------------------------------------------------------------
    def write(self, row: ResultRow | Mapping[str, Any], owner: LeaseOwner | None = None) -> bool:
        """Commit one finished row in its own transaction.

        A new row is inserted; an ``error`` row with the same key is replaced (``attempts``
        incremented); an ``ok`` row is never overwritten. Returns whether the row was written.

        Args:
            row: The row, or a dict of its fields (:meth:`ResultRow.from_dict`).
            owner: Release this driver's claim on the row's cell in the same transaction (so a
                kill between the two cannot leave a finished cell claimed, nor a released one unwritten).

        Raises:
            ValueError: A dict that is not a valid row, or a store of an older schema version.
        """
        self._check_writable()
        if not isinstance(row, ResultRow):
            row = ResultRow.from_dict(row)
        values = [c.to_sql(getattr(row, c.name)) for c in _COLUMNS]
        with self._transaction():
            cur = self._conn.execute(_UPSERT, values)
            written = cur.rowcount > 0
            if owner is not None:
                self._conn.execute("DELETE FROM claims WHERE unit_key = ? AND owner = ?",
                                   (unit_key(row_key(row)), owner.id))
        return written

    # -- claims ----------------------------------------------------------------------------------
    def claim(self, owner: LeaseOwner, keys: Sequence[RowKey], lease: float,
              retry: Mapping[RowKey, int] | None = None) -> Claims:
        """Claim for ``owner``, for ``lease`` seconds, those of the cells ``keys`` that are to do
        and not held by another driver, in one ``BEGIN IMMEDIATE`` transaction (so two drivers
        never both get a cell).

        A cell is to do when it has no row, or an ``error`` row whose ``attempts`` equal
        ``retry[key]`` (the count the caller saw when it planned: an error row written or retried
        since is done for it). Another driver's claim is taken over when its lease has expired,
        or at once when that driver ran on this machine and its process is gone.

        Raises:
            ValueError: A lease that is not a positive number of seconds, or a store of an older
                schema version.
        """
        self._check_writable()
        lease = check_lease_seconds(lease)
        retry = retry or {}
        granted, elsewhere, done = [], [], []
        with self._transaction():
            now = time.time()
            for key in keys:
                found = self._conn.execute(_FIND_ROW, key).fetchone()
                if found is not None and not (found["status"] == RowStatus.ERROR.value
                                              and retry.get(key) == found["attempts"]):
                    done.append(key)
                    continue
                name = unit_key(key)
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

    def error_attempts(self, sweep: Sweep) -> dict[RowKey, int]:
        """``attempts`` of each of the sweep's ``error`` rows, by key (what :meth:`claim` retries)."""
        return {row_key(r): r["attempts"] for r in self._rows_of(sweep, (RowStatus.ERROR,))}

    def done_keys(self, sweep: Sweep, include_errors: bool = False) -> set[tuple[str, int, float, float]]:
        """``(detector label, seed, unseen value, seen value)`` of the sweep's rows that a run skips:
        those with status ``ok`` (and ``error`` ones too if ``include_errors``)."""
        statuses = (RowStatus.OK, RowStatus.ERROR) if include_errors else (RowStatus.OK,)
        return {(r["detector"], r["seed"], r["unseen_value"], r["seen_value"]) for r in self._rows_of(sweep, statuses)}

    def rows(self, sweep: Sweep | None = None, status: RowStatus | str | None = None) -> list[dict[str, Any]]:
        """Rows as dicts: ``id`` and every :class:`ResultRow` field, JSON decoded, ``status`` a
        string; those of ``sweep`` (its task, its detectors' labels and configurations, its
        seeds) if given, and of one ``status`` if given."""
        statuses = (RowStatus(status),) if status else tuple(RowStatus)
        if sweep is None:
            marks = ", ".join("?" for _ in statuses)
            raw = self._conn.execute(f"SELECT * FROM results WHERE status IN ({marks}) ORDER BY id",
                                     [s.value for s in statuses]).fetchall()
        else:
            raw = self._rows_of(sweep, statuses)
        return [_decode(r) for r in raw]

    def count(self) -> int:
        """How many rows the store holds."""
        return int(self._conn.execute("SELECT COUNT(*) FROM results").fetchone()[0])

    def _rows_of(self, sweep: Sweep, statuses: Iterable[RowStatus]) -> list[sqlite3.Row]:
        statuses = tuple(statuses)
        pairs = [(d.key, d.config_id()) for d in sweep.detectors]
        raw = self._conn.execute(
            f"SELECT * FROM results WHERE task_id = ? AND status IN ({', '.join('?' for _ in statuses)}) ORDER BY id",
            (sweep.task_identity(), *(s.value for s in statuses)),
        ).fetchall()
        seeds = set(sweep.seeds)
        return [r for r in raw if (r["detector"], r["detector_config"]) in pairs and r["seed"] in seeds]

    def _check_writable(self) -> None:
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


def _decode(row: sqlite3.Row) -> dict[str, Any]:
    present = set(row.keys())  # an older store lacks the newer columns: they read as None
    out = {"id": row["id"]}
    out.update((c.name, c.from_sql(row[c.name]) if c.name in present else None) for c in _COLUMNS)
    return out
