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
import typing
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

from galilai_detect.bench.row import KEY_FIELDS, ResultRow, RowStatus, utc_now
from galilai_detect.bench.sweep import Sweep, canonical_json
from galilai_detect.jsonable import to_jsonable

__all__ = ["ResultStore", "SCHEMA_VERSION", "RESULT_COLUMNS", "utc_now"]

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
INSERT OR IGNORE INTO meta VALUES ('schema_version', '{SCHEMA_VERSION}');
"""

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

    Raises:
        ValueError: The file was written by a newer galilai (a higher schema version).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # Autocommit mode: transactions are explicit, one per written row.
        self._conn = sqlite3.connect(self.path, isolation_level=None, timeout=60.0)
        self._conn.row_factory = sqlite3.Row
        mode = self._conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        if mode.lower() != "wal":
            raise RuntimeError(f"{self.path}: SQLite refused WAL mode (got {mode!r})")
        self._conn.execute("PRAGMA synchronous=FULL")
        # One transaction: a new file gets its tables and its version together (an old one neither)
        self._conn.executescript(f"BEGIN IMMEDIATE; {_SCHEMA} COMMIT;")
        row = self._conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
        #: The schema version of the file (lower than :data:`SCHEMA_VERSION`: read-only).
        self.schema_version = int(row[0])
        if self.schema_version > SCHEMA_VERSION:
            self._conn.close()
            raise ValueError(f"{self.path} has schema version {self.schema_version}; "
                             f"this galilai reads up to {SCHEMA_VERSION}")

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
    def write(self, row: ResultRow | Mapping[str, Any]) -> bool:
        """Commit one finished row in its own transaction.

        A new row is inserted; an ``error`` row with the same key is replaced (``attempts``
        incremented); an ``ok`` row is never overwritten. Returns whether the row was written.

        Args:
            row: The row, or a dict of its fields (:meth:`ResultRow.from_dict`).

        Raises:
            ValueError: A dict that is not a valid row, or a store of an older schema version.
        """
        self._check_writable()
        if not isinstance(row, ResultRow):
            row = ResultRow.from_dict(row)
        values = [c.to_sql(getattr(row, c.name)) for c in _COLUMNS]
        with self._transaction():
            cur = self._conn.execute(_UPSERT, values)
        return cur.rowcount > 0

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
