"""Tables of both protocols' reports: plain-text tables for the terminal, CSVs of raw rows.

The printed tables (:mod:`~galilai_detect.bench.active_report`,
:mod:`~galilai_detect.bench.passive_report`) are laid out by :func:`format_columns`; a store's
rows go to CSV by :func:`write_rows_csv`.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["format_columns", "write_rows_csv"]

#: Row columns the raw-row CSVs leave out (bulky: the store has them).
_LEFT_OUT = ("info", "traceback")


def format_columns(header: Sequence[str], lines: Sequence[Sequence[str]]) -> list[str]:
    """The header, a rule of dashes and ``lines``, each cell left-aligned in its column and two
    spaces between columns (trailing blanks stripped). A line may be shorter than the header."""
    widths = [max(len(r[i]) for r in [header, *lines] if i < len(r)) for i in range(len(header))]

    def fmt(row: Sequence[str]) -> str:
        return "  ".join(c.ljust(w) for c, w in zip(row, widths, strict=False)).rstrip()

    return [fmt(header), fmt(["-" * w for w in widths]), *(fmt(r) for r in lines)]


def write_rows_csv(store: Any, path: Path, protocol: str) -> Path:
    """Every row of ``protocol``'s table of ``store`` (a
    :class:`~galilai_detect.bench.store.ResultStore`) as CSV, without ``info`` and ``traceback``;
    ``params`` and ``versions`` as compact JSON."""
    columns = ["id"] + [c for c in store.column_names(protocol) if c not in _LEFT_OUT]
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for row in store.rows(protocol=protocol):
            row = dict(row)
            for col in ("params", "versions"):
                row[col] = _compact(row[col])
            writer.writerow(row)
    return path


def _compact(value: object) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"))
