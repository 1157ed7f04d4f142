"""The benchmark harness: sweeps of detectors over test envs, run into a SQLite store, reported.

Three protocols (:mod:`~galilai_detect.bench.protocol`, :mod:`~galilai_detect.bench.protocols`):
the paper's heatmaps of active detectors (:mod:`~galilai_detect.bench.active_protocol`),
passive detectors watching episodes shifted mid-way (:mod:`~galilai_detect.bench.passive_protocol`)
and the harm a pane's cells do to a policy's return (:mod:`~galilai_detect.bench.harm_protocol`).

* :mod:`~galilai_detect.bench.sweep`: sweep files and the shipped sweeps; the sweeps themselves
  in :mod:`~galilai_detect.bench.sweep_base` (what all share), :mod:`~galilai_detect.bench.active_sweep`
  (:class:`Sweep`), :mod:`~galilai_detect.bench.passive_sweep` (:class:`PassiveSweep`) and
  :mod:`~galilai_detect.bench.harm_sweep` (:class:`HarmSweep`);
* :mod:`~galilai_detect.bench.work`, :mod:`~galilai_detect.bench.passive_work`,
  :mod:`~galilai_detect.bench.harm_work`: work units and
  what a worker does with one; :mod:`~galilai_detect.bench.seeds`: every seed they derive;
  :mod:`~galilai_detect.bench.provenance`: what a row records of its worker;
* :mod:`~galilai_detect.bench.row`: :class:`ResultRow`, :class:`PassiveRow`, :class:`HarmRow` and their base;
* :mod:`~galilai_detect.bench.executors`: inline, local process pool, Ray;
* :mod:`~galilai_detect.bench.runner`: :func:`run_sweep`, the driver;
* :mod:`~galilai_detect.bench.lease`: the claims that let several drivers share one store;
* :mod:`~galilai_detect.bench.store`: :class:`ResultStore`, one row per (sweep, cell, detector, seed);
* :mod:`~galilai_detect.bench.report` (:mod:`~galilai_detect.bench.active_report`,
  :mod:`~galilai_detect.bench.passive_report`, :mod:`~galilai_detect.bench.harm_report`),
  :mod:`~galilai_detect.bench.metrics`,
  :mod:`~galilai_detect.bench.plots`, :mod:`~galilai_detect.bench.tables`: metrics, tables,
  heatmaps, CSV; :mod:`~galilai_detect.bench.plan`: what a sweep will cost.

Command line: ``galilai bench list | run | plan | report``. The names below are imported on
first use, so importing the package (as the command line does) loads none of the harness.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from galilai_detect.bench.harm_sweep import HarmSweep
    from galilai_detect.bench.passive_sweep import PassiveSweep
    from galilai_detect.bench.row import HarmRow, PassiveRow, ResultRow, RowStatus
    from galilai_detect.bench.runner import RunSummary, run_sweep
    from galilai_detect.bench.store import ResultStore
    from galilai_detect.bench.sweep import DetectorSpec, Sweep, load_sweep, resolve_sweep, shipped_sweeps

#: Where each public name lives.
_HOMES = {"Sweep": "sweep", "PassiveSweep": "passive_sweep", "HarmSweep": "harm_sweep", "DetectorSpec": "sweep", "load_sweep": "sweep",
          "resolve_sweep": "sweep", "shipped_sweeps": "sweep", "ResultStore": "store", "ResultRow": "row",
          "PassiveRow": "row", "HarmRow": "row", "RowStatus": "row", "run_sweep": "runner", "RunSummary": "runner"}

__all__ = ["Sweep", "PassiveSweep", "HarmSweep", "DetectorSpec", "load_sweep", "resolve_sweep", "shipped_sweeps",
           "ResultStore", "ResultRow", "PassiveRow", "HarmRow", "RowStatus", "run_sweep", "RunSummary"]


def __getattr__(name: str) -> Any:
    if name in _HOMES:
        return getattr(importlib.import_module(f"galilai_detect.bench.{_HOMES[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
