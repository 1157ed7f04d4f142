"""The benchmark harness: the paper's heatmap protocol as sweeps, run into a SQLite store.

* :mod:`~galilai_detect.bench.sweep`: :class:`Sweep` (files and dataclasses), the shipped sweeps;
* :mod:`~galilai_detect.bench.work`: work units and what a worker does with one (fit, then detect);
* :mod:`~galilai_detect.bench.row`: :class:`ResultRow`, what one cell gives, and :class:`RowStatus`;
* :mod:`~galilai_detect.bench.executors`: inline, local process pool, Ray;
* :mod:`~galilai_detect.bench.runner`: :func:`run_sweep`, the driver;
* :mod:`~galilai_detect.bench.lease`: the claims that let several drivers share one store;
* :mod:`~galilai_detect.bench.store`: :class:`ResultStore`, one row per (sweep, cell, detector, seed);
* :mod:`~galilai_detect.bench.metrics`, :mod:`~galilai_detect.bench.plots`,
  :mod:`~galilai_detect.bench.report`: counts, rates, AUROC/AP/FPR@95TPR, heatmaps, CSV;
* :mod:`~galilai_detect.bench.passive_sweep`, :mod:`~galilai_detect.bench.passive_work`,
  :mod:`~galilai_detect.bench.passive_report`: passive sweeps (``protocol = "passive"``), the
  mid-episode protocol of passive detectors, their rows (:class:`PassiveRow`) and report lines.

Command line: ``galilai bench list | run | report``.
"""

from galilai_detect.bench.passive_sweep import PassiveSweep
from galilai_detect.bench.row import PassiveRow, ResultRow, RowStatus
from galilai_detect.bench.runner import RunSummary, run_sweep
from galilai_detect.bench.store import ResultStore
from galilai_detect.bench.sweep import DetectorSpec, Sweep, load_sweep, resolve_sweep, shipped_sweeps

__all__ = ["Sweep", "PassiveSweep", "DetectorSpec", "load_sweep", "resolve_sweep", "shipped_sweeps", "ResultStore",
           "ResultRow", "PassiveRow", "RowStatus", "run_sweep", "RunSummary"]
