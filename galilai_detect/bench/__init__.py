"""The benchmark harness: the paper's heatmap protocol as sweeps, run into a SQLite store.

* :mod:`~galilai_detect.bench.sweep`: :class:`Sweep` (files and dataclasses), the shipped sweeps;
* :mod:`~galilai_detect.bench.work`: work units and what a worker does with one (fit, then detect);
* :mod:`~galilai_detect.bench.row`: :class:`ResultRow`, what one cell gives, and :class:`RowStatus`;
* :mod:`~galilai_detect.bench.executors`: inline, local process pool, Ray;
* :mod:`~galilai_detect.bench.runner`: :func:`run_sweep`, the driver;
* :mod:`~galilai_detect.bench.lease`: the claims that let several drivers share one store;
* :mod:`~galilai_detect.bench.store`: :class:`ResultStore`, one row per (sweep, cell, detector, seed);
* :mod:`~galilai_detect.bench.metrics`, :mod:`~galilai_detect.bench.plots`,
  :mod:`~galilai_detect.bench.report`: counts, rates, AUROC/AP/FPR@95TPR, heatmaps, CSV.

Command line: ``galilai bench list | run | report``.
"""

from galilai_detect.bench.row import ResultRow, RowStatus
from galilai_detect.bench.runner import RunSummary, run_sweep
from galilai_detect.bench.store import ResultStore
from galilai_detect.bench.sweep import DetectorSpec, Sweep, load_sweep, resolve_sweep, shipped_sweeps

__all__ = ["Sweep", "DetectorSpec", "load_sweep", "resolve_sweep", "shipped_sweeps", "ResultStore", "ResultRow",
           "RowStatus", "run_sweep", "RunSummary"]
