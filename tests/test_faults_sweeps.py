"""Fault injection on sweep drivers: doubled, tripled, killed and frozen drivers, orphaned workers.

Each test runs ``galilai bench run`` in subprocesses (each in its own session, so every process a
test starts can be cleaned up) on one store, with a fake detector that sleeps (long cells that
cost no CPU) and appends a line to a log file at the start of every detection: the log counts
computations, the store counts rows.
"""

from __future__ import annotations

import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from collections import Counter
from datetime import datetime
from pathlib import Path

import pytest
from bench_fakes import FAKE, tiny_sweep

from galilai_detect.bench import DetectorSpec

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="uses /proc and POSIX signals")

TESTS = Path(__file__).resolve().parent
N_ROWS = 3 * 2 * 4  # 3 unseen x 2 seen x 4 seeds
SUMMARY = re.compile(r": (\d+) ok, (\d+) errors of (\d+) rows to compute")


def _sweep_file(tmp_path: Path, sleep: float = 0.15) -> tuple[Path, Path]:
    log = tmp_path / "computed.log"
    sweep = tiny_sweep(name="faults", detectors=[DetectorSpec(FAKE, {"sleep": sleep, "log": str(log)})], seeds=4,
                       unseen=(0.0, 2.0, 5.0), seen=(0.4, 1.2))
    return sweep.save(tmp_path / "faults.toml"), log


def _start(sweep: Path, out: Path, *args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]))
    cmd = [sys.executable, "-m", "galilai_detect.cli", "bench", "run", str(sweep), "--out", str(out),
           "--no-progress", *args]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _query(db: Path, sql: str, *params: object) -> list[tuple]:
    conn = sqlite3.connect(db, timeout=30)
    try:
        return conn.execute(sql, params).fetchall()
    finally:
        conn.close()


def _wait_for(what, timeout: float = 60.0, procs: tuple[subprocess.Popen, ...] = ()) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if what():
                return
        except (sqlite3.OperationalError, FileNotFoundError):  # the store or the log is not there yet
            pass
        for proc in procs:
            if proc.poll() is not None:
                raise AssertionError(f"a driver ended early: {proc.communicate()}")
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s")


def _finish(proc: subprocess.Popen, timeout: float = 120.0) -> tuple[int, int, int, int]:
    """Wait for a driver; ``(ok, errors, planned, left to other drivers)`` of its summary."""
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err[-3000:]
    ok, errors, planned = map(int, SUMMARY.search(out).groups())
    others = re.search(r"(\d+) left to other drivers", out)
    return ok, errors, planned, int(others.group(1)) if others else 0


def _computations(log: Path) -> Counter:
    return Counter(tuple(line.split()[1:]) for line in log.read_text().splitlines())


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state not in ("Z", "X")


def _freeze(proc: subprocess.Popen, db: Path) -> None:
    """SIGSTOP ``proc`` outside a transaction (a process frozen inside one would hold the store's
    write lock, and block every driver until it is killed or resumed)."""
    while True:
        os.kill(proc.pid, signal.SIGSTOP)
        conn = sqlite3.connect(db, timeout=0.2, isolation_level=None)
        try:
            conn.execute("BEGIN IMMEDIATE")
            conn.execute("ROLLBACK")
            return
        except sqlite3.OperationalError:
            os.kill(proc.pid, signal.SIGCONT)
            time.sleep(0.05)
        finally:
            conn.close()


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def _all_ok(db: Path) -> None:
    assert _query(db, "PRAGMA integrity_check") == [("ok",)]
    assert _query(db, "SELECT COUNT(*), SUM(status = 'ok') FROM results") == [(N_ROWS, N_ROWS)]
    assert _query(db, "SELECT COUNT(*) FROM claims") == [(0,)]  # every lease released


@pytest.mark.parametrize(("n_drivers", "executor"), [(2, "local"), (3, "inline")])
def test_drivers_on_one_store_compute_every_cell_once(tmp_path, n_drivers, executor):
    sweep, log = _sweep_file(tmp_path)
    out = tmp_path / "out"
    procs = [_start(sweep, out, "--executor", executor, "--workers", "1", "--cells-per-unit", "2")
             for _ in range(n_drivers)]
    try:
        summaries = [_finish(p) for p in procs]
    finally:
        for p in procs:
            _kill(p)
    counts = _computations(log)
    assert len(counts) == N_ROWS and set(counts.values()) == {1}  # no cell computed twice
    _all_ok(out / "results.db")
    # each driver counts what it computed and what it left to the others
    assert sum(ok for ok, *_ in summaries) == N_ROWS
    assert all(ok + others == planned and errors == 0 for ok, errors, planned, others in summaries)
    assert sum(ok > 0 for ok, *_ in summaries) >= 2  # the drivers did run side by side


def test_a_killed_drivers_cells_are_finished_by_another(tmp_path):
    sweep, log = _sweep_file(tmp_path)
    out = tmp_path / "out"
    db = out / "results.db"
    args = ("--executor", "inline", "--cells-per-unit", "2", "--lease-seconds", "2")
    victim, survivor = _start(sweep, out, *args), _start(sweep, out, *args)
    try:
        mine = f"%:{victim.pid}"
        _wait_for(lambda: _query(db, "SELECT COUNT(*) FROM results WHERE worker LIKE ?", mine)[0][0] >= 3,
                  procs=(victim, survivor))
        os.killpg(victim.pid, signal.SIGKILL)
        victim.wait()
        stored_by_victim = _query(db, "SELECT COUNT(*) FROM results WHERE worker LIKE ?", mine)[0][0]
        ok, _, planned, _ = _finish(survivor)
    finally:
        _kill(victim)
        _kill(survivor)
    _all_ok(db)  # no row lost; the victim's leases were taken over and released
    assert _query(db, "SELECT COUNT(*) FROM results WHERE worker LIKE ?", mine)[0][0] == stored_by_victim
    assert ok == N_ROWS - stored_by_victim
    counts = _computations(log)
    assert len(counts) == N_ROWS and sum(counts.values()) <= N_ROWS + 1  # at most the cell in flight


def test_a_frozen_drivers_leases_expire_and_return(tmp_path):
    """A driver that stops heartbeating (here SIGSTOP: a hung machine, a partitioned mount) keeps
    its cells for one lease, then another driver takes them over."""
    sweep, _ = _sweep_file(tmp_path)
    out = tmp_path / "out"
    db = out / "results.db"
    lease = 2.0
    args = ("--executor", "inline", "--cells-per-unit", "2", "--lease-seconds", str(lease))
    frozen, survivor = _start(sweep, out, *args), _start(sweep, out, *args)
    try:
        mine = f"%:{frozen.pid}:%"
        _wait_for(lambda: _query(db, "SELECT COUNT(*) FROM claims WHERE owner LIKE ?", mine)[0][0] > 0
                  and _query(db, "SELECT COUNT(*) FROM results")[0][0] >= 2, procs=(frozen, survivor))
        _freeze(frozen, db)
        stopped = time.time()
        held = _query(db, "SELECT unit_key FROM claims WHERE owner LIKE ?", mine)
        ok, _, _, _ = _finish(survivor)
        rows = _query(db, "SELECT started_at, worker FROM results")
    finally:
        _kill(frozen)  # SIGKILL ends a stopped process too
        _kill(survivor)
    assert held and len(rows) == N_ROWS and ok >= len(held)
    # the held cells were computed by the survivor, and not before the lease ran out (the frozen
    # driver's last heartbeat was at most lease / 6 before it stopped)
    taken = sorted(datetime.fromisoformat(s).timestamp() for s, w in rows if w.endswith(f":{survivor.pid}"))
    assert sum(t >= stopped + lease * 5 / 6 - 0.1 for t in taken) >= len(held)


def _children(pid: int) -> set[int]:
    out = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (FileNotFoundError, ProcessLookupError):
            continue
        if int(fields[1]) == pid:
            out.add(int(stat.parent.name))
    return out


def test_orphaned_workers_exit_within_seconds(tmp_path):
    """kill -9 of the driver's process group mid-cell: the workers (in process groups of their own)
    notice and exit long before their 30 s cells would end."""
    sweep, log = _sweep_file(tmp_path, sleep=30.0)
    out = tmp_path / "out"
    driver = _start(sweep, out, "--workers", "2")
    try:
        _wait_for(lambda: len(log.read_text().splitlines()) >= 2, procs=(driver,))  # both workers mid-cell
        workers = {int(line.split()[0]) for line in log.read_text().splitlines()}
        assert len(workers) == 2 and workers <= _children(driver.pid)
        os.killpg(driver.pid, signal.SIGKILL)
        killed = time.monotonic()
        driver.wait()
        while any(_alive(p) for p in workers) and time.monotonic() - killed < 10:
            time.sleep(0.05)
        seconds = time.monotonic() - killed
    finally:
        _kill(driver)
        for p in workers:
            if _alive(p):
                os.kill(p, signal.SIGKILL)
    assert seconds < 3.0, f"workers still alive {seconds:.1f} s after the driver died"
