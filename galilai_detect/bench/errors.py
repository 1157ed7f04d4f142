"""The error rows of a run directory, with their tracebacks: what ``galilai bench errors DIR`` prints.

A cell whose fit, calibration or detection raised is stored as an ``error`` row holding the
exception's last line (``error``) and its whole traceback (``traceback``); a rerun of the same
command retries it. :func:`error_rows` reads them from every protocol's table of the store and
:func:`format_error_rows` lays them out for a terminal, most recent last.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from galilai_detect.bench.protocols import PROTOCOLS
from galilai_detect.bench.store import DB_NAME, ResultStore

__all__ = ["error_rows", "format_error_rows"]


def error_rows(directory: str | Path, detectors: Sequence[str] | None = None,
               sweep: str | None = None) -> list[dict[str, Any]]:
    """The ``error`` rows of the store in ``directory``, oldest first, each a dict of its fields
    plus ``protocol`` and ``sweep`` (the sweep's name).

    Args:
        directory: A run directory (holding ``results.db``).
        detectors: Only rows of these detector labels or names.
        sweep: Only rows of the sweep of this name.

    Raises:
        ValueError: ``directory`` holds no results store (nothing is created), or it is not a sound one.
    """
    db = Path(directory) / DB_NAME
    if not db.is_file():
        raise ValueError(f"no {DB_NAME} in {directory}: run `galilai bench run SWEEP --out {directory}` first")
    wanted = set(detectors or ())
    out: list[dict[str, Any]] = []
    with ResultStore(db) as store:
        names = {s.identity(): s.name for s in store.sweeps()}
        for protocol in PROTOCOLS:
            for row in store.rows(status="error", protocol=protocol):
                row = {**row, "protocol": protocol, "sweep": names.get(row["sweep_id"], row["sweep_id"][:12])}
                if wanted and not wanted & {row["detector"], row["detector_name"]}:
                    continue
                if sweep is not None and row["sweep"] != sweep:
                    continue
                out.append(row)
    out.sort(key=lambda r: (r["finished_at"] or "", r["protocol"], r["id"]))
    return out


def _cell(row: dict[str, Any]) -> str:
    protocol = PROTOCOLS[row["protocol"]]
    return ", ".join(f"{name}={row[name]}" for name in protocol.row_class.cell_fields)


def format_error_rows(rows: Sequence[dict[str, Any]], tracebacks: bool = True) -> str:
    """``rows`` of :func:`error_rows` as text: one heading line per row (sweep, detector, seed,
    cell, attempts, when), its error, then its traceback indented (unless ``tracebacks=False``)."""
    if not rows:
        return "no error rows"
    parts = []
    for row in rows:
        named = f" ({row['detector_name']})" if row["detector_name"] != row["detector"] else ""
        head = (f"{row['sweep']}: detector {row['detector']!r}{named}, seed {row['seed']}, {_cell(row)}; "
                f"attempt {row['attempts']}, {row['finished_at']}")
        text = f"{head}\n  {row['error']}"
        if tracebacks and row.get("traceback"):
            text += "\n" + "\n".join("    " + line for line in row["traceback"].rstrip().splitlines())
        parts.append(text)
    errors = "error row" if len(rows) == 1 else "error rows"
    return "\n\n".join(parts) + f"\n\n{len(rows)} {errors} (a rerun of the same `galilai bench run` retries them)"
