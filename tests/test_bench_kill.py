"""Kill-safety, for real: SIGKILL a worker, or the driver, in the middle of a sweep.

Each test runs ``galilai bench run`` in a subprocess (its own session, so the test can clean up
every process it started), waits until some rows are committed, kills, then checks that the
database opens, passes ``PRAGMA integrity_check``, holds only complete rows, and that a rerun
completes the rest without duplicating a row.
"""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from bench_fakes import FAKE, tiny_sweep

from galilai_detect.bench import DetectorSpec

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="uses /proc and POSIX signals")

TESTS = Path(__file__).resolve().parent
N_ROWS = 3 * 4 * 3  # 3 unseen x 4 seen x 3 seeds


def _sweep_file(tmp_path: Path) -> Path:
    sweep = tiny_sweep(name="kill", detectors=[DetectorSpec(FAKE, {"sleep": 0.15})], seeds=3,
                       unseen=(0.0, 2.0, 5.0), seen=(0.4, 0.8, 1.2, 1.6))
    return sweep.save(tmp_path / "kill.toml")


def _start(sweep: Path, out: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]))
    cmd = [sys.executable, "-m", "galilai_detect.cli", "bench", "run", str(sweep), "--out", str(out),
           "--workers", "2", "--no-progress"]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)


def _query(db: Path, sql: str) -> list[tuple]:
    conn = sqlite3.connect(db, timeout=30)
    try:
        return conn.execute(sql).fetchall()
    finally:
        conn.close()


def _wait_rows(db: Path, proc: subprocess.Popen, n: int, timeout: float = 90.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if db.exists():
            try:
                if _query(db, "SELECT COUNT(*) FROM results")[0][0] >= n:
                    return
            except sqlite3.OperationalError:  # the schema is being created
                pass
        if proc.poll() is not None:
            raise AssertionError(f"the run ended early: {proc.communicate()}")
        time.sleep(0.05)
    raise AssertionError(f"fewer than {n} rows after {timeout} s")


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state not in ("Z", "X")


def _worker_pids(db: Path) -> set[int]:
    return {int(w.rsplit(":", 1)[1]) for (w,) in _query(db, "SELECT DISTINCT worker FROM results") if w}


def _check_store(db: Path) -> list[tuple]:
    assert _query(db, "PRAGMA integrity_check") == [("ok",)]
    rows = _query(db, "SELECT status, is_ootd, score, traceback, finished_at, wall_time FROM results")
    for status, is_ootd, _score, tb, finished, wall in rows:
        assert finished and wall is not None
        assert (status == "ok" and is_ootd in (0, 1)) or (status == "error" and tb)
    keys = _query(db, "SELECT COUNT(*), COUNT(DISTINCT detector || seed || unseen_value || '/' || seen_value) "
                      "FROM results")[0]
    assert keys[0] == keys[1]
    return rows


def _rerun_completes(sweep: Path, out: Path, before: dict) -> None:
    proc = _start(sweep, out)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err.decode()
    db = out / "results.db"
    _check_store(db)
    assert _query(db, "SELECT COUNT(*), SUM(status = 'ok') FROM results")[0] == (N_ROWS, N_ROWS)
    after = dict(_query(db, "SELECT id, finished_at FROM results"))
    assert all(after[i] == f for i, f in before.items() if i in after)  # committed ok rows untouched


def _cleanup(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def test_sigkill_a_worker(tmp_path):
    sweep, out = _sweep_file(tmp_path), tmp_path / "out"
    db = out / "results.db"
    proc = _start(sweep, out)
    try:
        _wait_rows(db, proc, 4)
        victim = next(pid for pid in _worker_pids(db) if _alive(pid))
        os.kill(victim, signal.SIGKILL)
        _, err = proc.communicate(timeout=120)
        # the driver replaced the worker and finished; the killed worker's cell is an error row
        assert proc.returncode in (0, 1), err.decode()
        rows = _check_store(db)
        assert len(rows) == N_ROWS
        errors = [r for r in rows if r[0] == "error"]
        assert len(errors) <= 1 and all("SIGKILL" in r[3] for r in errors)
        before = dict(_query(db, "SELECT id, finished_at FROM results WHERE status = 'ok'"))
    finally:
        _cleanup(proc)
    _rerun_completes(sweep, out, before)


def test_sigkill_the_driver(tmp_path):
    sweep, out = _sweep_file(tmp_path), tmp_path / "out"
    db = out / "results.db"
    proc = _start(sweep, out)
    try:
        _wait_rows(db, proc, 6)
        workers = _worker_pids(db)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        # orphaned workers notice the driver is gone and exit after at most their current cell
        deadline = time.monotonic() + 30
        while any(_alive(p) for p in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_alive(p) for p in workers)
        rows = _check_store(db)
        assert 6 <= len(rows) < N_ROWS
        before = dict(_query(db, "SELECT id, finished_at FROM results"))
    finally:
        with_group = proc.pid
        try:
            os.killpg(with_group, signal.SIGKILL)
        except ProcessLookupError:
            pass
    _rerun_completes(sweep, out, before)
