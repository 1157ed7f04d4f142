"""A run directory published under docs/results/ still resumes and reports bit for bit.

The published pane (a calibrated quick pane: its rows carry calibration times) keeps its rows (``results.csv``, the diagnostics in ``info.jsonl``), its sweep
(``sweep.toml``) and its metrics (``metrics.csv``). Its rows go back into a store, the sweep is
run again on it, and nothing may be computed: the sweep's identities, the rows' keys and the
cells' seeds are those the rows were stored under. The report of that store must then give the
published metrics byte for byte, and the published rows field for field.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import shutil
from pathlib import Path

import pytest

from galilai_detect.bench import ResultRow, ResultStore, load_sweep, run_sweep
from galilai_detect.bench.executors import Executor, Event
from galilai_detect.bench.report import make_report
from galilai_detect.bench.work import cell_seed
from galilai_detect.bench.runner import DB_NAME

PANE = Path(__file__).resolve().parent.parent / "docs" / "results" / "verdicts" / "hopper-gravity-mass-quick"


def _rebuild_module():
    """``docs/results/rebuild.py``, which puts published rows back into a store (what this test checks)."""
    path = PANE.parent.parent / "rebuild.py"
    spec = importlib.util.spec_from_file_location("published_rebuild", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_value = _rebuild_module()._value


class _NoWork(Executor):
    """An executor that fails the test if the driver gives it anything to compute."""

    name = "none"
    workers = 2

    def submit(self, unit) -> None:
        raise AssertionError(f"a stored cell was planned again: {unit.cells}")

    def poll(self, timeout: float) -> list[Event]:
        return []


def _published_detectors(published: list[dict]) -> list[str]:
    """The detectors the pane publishes (the sweep has one more, whose seeds were not complete)."""
    return list(dict.fromkeys(r["detector"] for r in published))


@pytest.fixture
def pane(tmp_path):
    """A copy of the published pane with its rows back in a results store."""
    run = tmp_path / PANE.name
    shutil.copytree(PANE, run)
    with (run / "results.csv").open() as f:
        published = list(csv.DictReader(f))
    info = [json.loads(line) for line in (run / "info.jsonl").read_text().splitlines()]
    assert len(info) == len(published)
    with ResultStore(run / DB_NAME) as store:
        for text, diagnostics in zip(published, info, strict=True):
            fields = {k: _value(k, v) for k, v in text.items()}
            assert {k: fields[k] for k in ("detector", "seed", "unseen_value", "seen_value")} == {
                k: diagnostics[k] for k in ("detector", "seed", "unseen_value", "seen_value")}
            assert store.write(ResultRow(**fields, params={}, versions={}, info=diagnostics["info"]))
    return run, published


def test_a_published_pane_resumes_without_computing_anything(pane):
    run, published = pane
    sweep = load_sweep(run / "sweep.toml")
    # the identities and seeds the rows were stored under
    assert {r["sweep_id"] for r in published} == {sweep.identity()}
    assert {r["task_id"] for r in published} == {sweep.task_identity()}
    for r in published:
        assert int(r["cell_seed"]) == cell_seed(int(r["seed"]), float(r["unseen_value"]), float(r["seen_value"]))
    summary = run_sweep(sweep, run, detectors=_published_detectors(published), executor=_NoWork(), progress=False)
    assert (summary.planned, summary.units, summary.ok, summary.errors) == (0, 0, 0, 0)
    assert summary.already_done == len(published)


def test_a_published_pane_reports_its_metrics_and_rows_bit_for_bit(pane):
    run, published = pane
    expected_metrics = (PANE / "metrics.csv").read_bytes()
    run_sweep(load_sweep(run / "sweep.toml"), run, detectors=_published_detectors(published), executor=_NoWork(),
              progress=False)
    report = make_report(run, plots=False)
    assert (run / "metrics.csv").read_bytes() == expected_metrics
    with (run / "results.csv").open() as f:
        reported = list(csv.DictReader(f))
    assert [{k: r[k] for k in published[0]} for r in reported] == published
    with (PANE / "metrics.csv").open() as f:
        assert [m.detector for m in report.metrics] == [r["detector"] for r in csv.DictReader(f)]
