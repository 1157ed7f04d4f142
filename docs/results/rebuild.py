"""Put the published rows of ``docs/results/<group>/<pane>/`` back into results stores.

    python docs/results/rebuild.py RUNS [--groups quick full verdicts]
    python docs/results/collect.py RUNS --groups quick full verdicts

Each published pane keeps its rows (``results.csv``), each row's diagnostics (``info.jsonl``) and
its sweep (``sweep.toml``). This writes them into ``RUNS/<group>/<pane>/results.db`` and registers
the sweep on it without computing anything (every cell is already stored), so ``collect.py``
redraws the figures and tables with the current report from exactly the published rows.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from galilai_detect.bench import ResultRow, ResultStore, load_sweep, run_sweep
from galilai_detect.bench.executors import Event, Executor
from galilai_detect.bench.runner import DB_NAME

HERE = Path(__file__).resolve().parent
_FLOATS = {"unseen_value", "seen_value", "score", "fit_time", "calibration_time", "detect_time", "wall_time"}
_INTS = {"seed", "cell_seed", "attempts"}
_BOOLS = {"in_distribution", "is_ootd"}


def _value(column: str, text: str) -> object:
    if text == "":
        return None
    if column in _FLOATS:
        return float(text)
    if column in _INTS:
        return int(text)
    if column in _BOOLS:
        return {"True": True, "False": False}[text]
    return text


class _Nothing(Executor):
    """An executor that refuses work: a rebuilt store must hold every cell already."""

    name = "none"
    workers = 1

    def submit(self, unit: object) -> None:
        raise RuntimeError(f"a published pane is missing cells it should hold: {getattr(unit, 'cells', unit)}")

    def poll(self, timeout: float) -> list[Event]:
        return []


def rebuild(pane: Path, dest: Path) -> int:
    """The store of one published pane in ``dest``; the number of rows written."""
    with (pane / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    info = [json.loads(line) for line in (pane / "info.jsonl").read_text().splitlines()]
    dest.mkdir(parents=True, exist_ok=True)
    with ResultStore(dest / DB_NAME) as store:
        for text, diagnostics in zip(rows, info, strict=True):
            fields = {k: _value(k, v) for k, v in text.items()}
            store.write(ResultRow(**fields, params={}, versions={}, info=diagnostics["info"]))
    detectors = list(dict.fromkeys(r["detector"] for r in rows))
    run_sweep(load_sweep(pane / "sweep.toml"), dest, detectors=detectors, executor=_Nothing(), progress=False)
    return len(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path)
    parser.add_argument("--groups", nargs="+", default=["quick", "full", "verdicts"])
    args = parser.parse_args()
    for group in args.groups:
        for pane in sorted(p for p in (HERE / group).iterdir() if (p / "results.csv").exists()):
            n = rebuild(pane, args.runs / group / pane.name)
            print(f"{group}/{pane.name}: {n} rows", file=sys.stderr)


if __name__ == "__main__":
    main()
