"""A work unit lost with the machine running it (a Ray node that dies) is run again elsewhere:
no finished row lost, no error row for a cell that was not at fault, no cell computed twice but
the one in flight. First with an executor that loses units on cue, then on a real Ray cluster of
three ``ray start`` nodes on this machine whose worker node's raylet is killed mid-sweep."""

from __future__ import annotations

import collections
import os
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from bench_fakes import FAKE, THREADS, ok_rows, tiny_sweep

from galilai_detect.bench import DetectorSpec, run_sweep
from galilai_detect.bench.executors import CellResult, Executor, UnitDone, UnitLost
from galilai_detect.bench.runner import LOST_RETRIES
from galilai_detect.bench.store import ResultStore
from galilai_detect.bench.work import WorkUnit, run_unit

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent


class LosingExecutor(Executor):
    """Runs units in this process; a unit that reaches the cell seen at ``seen`` (the row
    computed, as a node would have before it died) is lost instead, ``times`` times in all."""

    name = "inline"

    def __init__(self, seen: float, times: int) -> None:
        self.seen, self.times = seen, times
        self.backlog: collections.deque[WorkUnit] = collections.deque()

    def submit(self, unit: WorkUnit) -> None:
        self.backlog.append(unit)

    def poll(self, timeout: float) -> list:
        if not self.backlog:
            return []
        unit = self.backlog.popleft()
        events: list = []
        rows: Iterator = run_unit(unit)
        for row in rows:
            if row.seen_value == self.seen and self.times > 0:
                self.times -= 1
                rows.close()
                return [*events, UnitLost(unit.unit_id, "the node running it died")]
            events.append(CellResult(unit.unit_id, row))
        return [*events, UnitDone(unit.unit_id)]


def _sweep(log: Path, sleep: float = 0.0, seeds: int = 1, detector: str = FAKE):
    return tiny_sweep(name="lost", detectors=[DetectorSpec(detector, {"log": str(log), "sleep": sleep})], seeds=seeds,
                      unseen=(0.0, 5.0), seen=(0.4, 0.8, 1.2))


def _starts(log: Path) -> collections.Counter:
    """How many times each cell (fitted seed, cell seed) was computed."""
    return collections.Counter(tuple(line.split()[1:]) for line in log.read_text().splitlines())


def test_a_lost_unit_runs_again_with_the_cell_in_flight(tmp_path):
    sweep = _sweep(tmp_path / "detections.log")
    summary = run_sweep(sweep, tmp_path / "lost", executor=LosingExecutor(seen=0.8, times=1), progress=False)
    # the cell in flight is not an error: it and the rest of its unit ran again, all ok
    assert (summary.ok, summary.errors, summary.units_lost) == (6, 0, 1)
    assert "1 units lost with their node and run again" in str(summary)
    starts = _starts(tmp_path / "detections.log")
    assert len(starts) == 6 and sorted(starts.values()) == [1] * 5 + [2]  # only the lost cell twice
    plain = _sweep(tmp_path / "plain.log")
    run_sweep(plain, tmp_path / "plain", executor="inline", progress=False)
    keyed = {(r["unseen_value"], r["seen_value"]): (r["is_ootd"], r["score"]) for r in ok_rows(tmp_path / "lost", sweep, 6)}
    assert keyed == {(r["unseen_value"], r["seen_value"]): (r["is_ootd"], r["score"])
                     for r in ok_rows(tmp_path / "plain", plain, 6)}


def test_a_cell_that_keeps_losing_its_node_becomes_an_error(tmp_path):
    sweep = _sweep(tmp_path / "detections.log")
    summary = run_sweep(sweep, tmp_path, executor=LosingExecutor(seen=0.8, times=100), progress=False)
    # lost LOST_RETRIES + 1 times, the first cell at seen 0.8 is given up (it may be what kills
    # the nodes); the unit's other cells still run, except the other cell at 0.8, lost as well
    assert summary.units_lost == 2 * (LOST_RETRIES + 1) and (summary.ok, summary.errors) == (4, 2)
    with ResultStore(tmp_path / "results.db") as store:
        errors = [r for r in store.rows(sweep) if r["status"] == "error"]
    assert {r["seen_value"] for r in errors} == {0.8}
    assert all(f"lost with its node {LOST_RETRIES + 1} times" in r["error"] for r in errors)


# -- a real cluster --------------------------------------------------------------------------------
def _query(db: Path, sql: str) -> list[tuple]:
    if not db.exists():  # the driver has not created it yet (connecting would)
        return []
    conn = sqlite3.connect(db, timeout=30)
    try:
        return conn.execute(sql).fetchall()
    except sqlite3.OperationalError:  # the schema is not there yet
        return []
    finally:
        conn.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="finds the nodes' processes in /proc")
def test_a_worker_node_killed_mid_sweep(tmp_path):
    """Head (no CPUs) and two worker nodes of one CPU; ``kill -9`` of one worker node's raylet
    while both run a unit: the sweep finishes with every row ok, the rows stored before the
    kill untouched, the cell in flight on the dead node computed again on the other. Each task
    runs with one BLAS/OpenMP thread, as local workers do."""
    pytest.importorskip("ray")
    from ray_cluster import LocalRayCluster

    log = tmp_path / "detections.log"
    sweep = _sweep(log, sleep=0.6, seeds=2, detector=THREADS)  # 2 units of 6 cells, long enough to overlap
    path = sweep.save(tmp_path / "sweep.toml")
    pythonpath = os.pathsep.join([str(ROOT), str(TESTS)])
    db = tmp_path / "out" / "results.db"
    with LocalRayCluster(env={"PYTHONPATH": pythonpath}) as cluster:
        cluster.start_head()
        cluster.add_worker(1)
        cluster.add_worker(1)
        cluster.wait_for_nodes(timeout=90)
        cmd = [sys.executable, "-m", "galilai_detect.cli", "bench", "run", str(path), "--out", str(db.parent),
               "--no-progress", "--executor", "ray", "--address", cluster.address]
        driver = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  env={**os.environ, "PYTHONPATH": pythonpath})
        try:
            deadline = time.monotonic() + 90
            while not (_query(db, "SELECT COUNT(*) FROM results") >= [(1,)] and all(n.busy() for n in cluster.workers)):
                assert driver.poll() is None and time.monotonic() < deadline, driver.communicate()
                time.sleep(0.05)
            victim = cluster.workers[0]
            victim_pids = set(victim.processes())
            before = _query(db, "SELECT id, finished_at FROM results")
            victim.kill_raylet()
            out, err = driver.communicate(timeout=120)
        finally:
            if driver.poll() is None:
                driver.kill()
                driver.communicate()
    assert driver.returncode == 0, err[-3000:]
    assert "12 ok, 0 errors of 12 rows" in out and "1 units lost with their node and run again" in out, out
    rows = _query(db, "SELECT id, finished_at, worker, seed, cell_seed FROM results")
    assert set(before) <= {(i, f) for i, f, *_ in rows}  # no stored row lost or rewritten
    starts = [line.split() for line in log.read_text().splitlines()]  # pid fitted_seed cell_seed
    counts = collections.Counter((int(s), int(c)) for _, s, c in starts)
    assert len(counts) == 12 and sorted(counts.values())[:-1] == [1] * 11 and max(counts.values()) <= 2
    for cell in (cell for cell, n in counts.items() if n == 2):  # the cell in flight when its node died
        first = next(int(pid) for pid, s, c in starts if (int(s), int(c)) == cell)
        stored_by = next(int(w.rsplit(":", 1)[1]) for *_, w, s, c in rows if (s, c) == cell)
        assert first in victim_pids and stored_by not in victim_pids
    with ResultStore(db) as store:
        threads = [r["info"]["threads"] for r in store.rows(sweep)]
    assert threads == [dict.fromkeys(("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"), "1")] * 12
    assert not cluster.leftovers()
