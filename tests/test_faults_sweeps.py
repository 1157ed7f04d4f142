"""Fault injection on sweep drivers: doubled, tripled, killed and frozen drivers, orphaned workers.

Each test runs ``galilai bench run`` in subprocesses (each in its own session, so every process a
test starts can be cleaned up) on one store, with a fake detector that sleeps (long cells that
cost no CPU) and appends a line to a log file at the start of every detection: the log counts
computations, the store counts rows.
"""

from __future__ import annotations

import contextlib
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
    # mode=rw: an OperationalError if the store is not there yet, rather than an empty file
    # (which the drivers would refuse: an empty results.db is no store)
    conn = sqlite3.connect(f"{db.resolve().as_uri()}?mode=rw", uri=True, timeout=30)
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
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        _kill(proc)
        out, err = proc.communicate()
        raise AssertionError(f"a driver ran past {timeout} s; its output:\n{out[-2000:]}\n{err[-3000:]}") from None
    assert proc.returncode == 0, err[-3000:]
    ok, errors, planned = map(int, SUMMARY.search(out).groups())
    others = re.search(r"(\d+) left to other drivers", out)
    return ok, errors, planned, int(others.group(1)) if others else 0


def _computations(log: Path) -> Counter:
    return Counter(tuple(line.split()[1:]) for line in log.read_text().splitlines())


def _state(stat: Path) -> str:
    """The state letter of a ``/proc/.../stat`` file (after the command name, which may hold spaces)."""
    return stat.read_text().rsplit(")", 1)[1].split()[0]


def _alive(pid: int) -> bool:
    try:
        state = _state(Path(f"/proc/{pid}/stat"))
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state not in ("Z", "X")


def _stopped(pid: int) -> bool:
    """Every thread of ``pid`` is stopped (state ``T`` in ``/proc/PID/task/*/stat``)."""
    states = [_state(stat) for stat in Path(f"/proc/{pid}/task").glob("*/stat")]
    return bool(states) and all(s == "T" for s in states)


def _stop(pid: int) -> None:
    """SIGSTOP ``pid`` and wait until all its threads have stopped: the kill returns before the
    signal is acted on, and a thread that runs on meanwhile could take a lock after the caller
    checked for one."""
    os.kill(pid, signal.SIGSTOP)
    deadline = time.monotonic() + 30
    while not _stopped(pid):
        if time.monotonic() > deadline:
            raise AssertionError(f"process {pid} did not stop within 30 s")
        time.sleep(0.001)


def _freeze(proc: subprocess.Popen, db: Path) -> None:
    """SIGSTOP ``proc`` outside a transaction (a process frozen inside one would hold the store's
    write lock, and block every driver until it is killed or resumed)."""
    while True:
        _stop(proc.pid)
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


# -- bad input to `galilai bench run`: one line on stderr, exit code 2, nothing computed or written --
def _cli(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run([sys.executable, "-m", "galilai_detect.cli", "bench", *args], env=env, capture_output=True,
                          text=True, timeout=timeout)


def _refused(done: subprocess.CompletedProcess, *named: str) -> str:
    """The one line a refused command printed (checked: exit code 2, no traceback, naming ``named``)."""
    assert done.returncode == 2, (done.returncode, done.stderr[-3000:])
    assert "Traceback" not in done.stderr and done.stdout == "", done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("galilai bench "), done.stderr
    for value in named:
        assert value in lines[0], (value, lines[0])
    return lines[0]


def _logged_sweep(tmp_path: Path, *more: DetectorSpec, seeds: object = 1) -> tuple[Path, Path]:
    """A sweep file of a fake detector that logs its detections, and ``more`` detectors."""
    log = tmp_path / "computed.log"
    sweep = tiny_sweep(name="bad-input", detectors=[DetectorSpec(FAKE, {"log": str(log)}, label="fake"), *more],
                       seeds=seeds)
    return sweep.save(tmp_path / "bad-input.toml"), log


def test_a_seed_the_store_cannot_keep_is_refused(tmp_path):
    """``seeds = [2**64]`` used to end in an OverflowError traceback from SQLite, after the store was made."""
    _, log = _logged_sweep(tmp_path)
    text = (tmp_path / "bad-input.toml").read_text().replace("seeds = 1", f"seeds = [0, {2**64}]")
    assert str(2**64) in text
    sweep = tmp_path / "big-seed.toml"
    sweep.write_text(text)
    out = tmp_path / "out"
    line = _refused(_cli("run", str(sweep), "--out", str(out), "--no-progress"), str(2**64), str(2**63 - 1))
    assert "seed" in line
    assert not out.exists() and not log.exists()


def test_a_seed_count_no_sweep_could_run_is_refused_at_once(tmp_path):
    """``seeds = 10**12`` used to build a list of 10**12 seeds (memory, then a hang) before any check."""
    _, log = _logged_sweep(tmp_path)
    text = (tmp_path / "bad-input.toml").read_text().replace("seeds = 1", f"seeds = {10**12}")
    sweep = tmp_path / "many-seeds.toml"
    sweep.write_text(text)
    out = tmp_path / "out"
    line = _refused(_cli("run", str(sweep), "--out", str(out), "--no-progress"), str(10**12), "100,000")
    assert not out.exists() and not log.exists()
    line = _refused(_cli("run", str(tmp_path / "bad-input.toml"), "--seeds", str(10**12), "--out", str(out),
                         "--no-progress"), str(10**12))
    assert not out.exists()


def test_a_report_without_bootstrap_resamples_is_refused(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    _refused(_cli("report", str(out), "--bootstrap", "0"), "--bootstrap must be at least 1")


@pytest.mark.parametrize("where", ["is a file", "lies under a file"])
def test_an_output_directory_that_is_a_file_or_under_one_is_refused(tmp_path, where):
    sweep, log = _logged_sweep(tmp_path)
    blocker = tmp_path / "blocker"
    blocker.write_bytes(b"not a directory\n")
    out = blocker if where == "is a file" else blocker / "run"
    line = _refused(_cli("run", str(sweep), "--out", str(out), "--executor", "inline", "--no-progress"), str(out))
    assert ("is a file, not a directory" if where == "is a file" else f"lies under {blocker}, which is a file") in line
    assert blocker.read_bytes() == b"not a directory\n" and not log.exists()


@contextlib.contextmanager
def _read_only(directory: Path):
    """``directory`` made unwritable, for root too (root ignores permission bits: the immutable flag)."""
    directory.mkdir(exist_ok=True)
    directory.chmod(0o555)
    immutable = False
    try:
        if os.geteuid() == 0:
            done = subprocess.run(["chattr", "+i", str(directory)], capture_output=True)
            if done.returncode != 0:
                pytest.skip("running as root on a file system without the immutable flag")
            immutable = True
        yield directory
    finally:
        if immutable:
            subprocess.run(["chattr", "-i", str(directory)], check=True)
        directory.chmod(0o755)


@pytest.mark.parametrize("where", ["existing", "to make"])
def test_a_read_only_output_directory_is_refused(tmp_path, where):
    """A read-only --out used to end in sqlite3.OperationalError ('unable to open database file'),
    one under a read-only directory in a PermissionError, both tracebacks."""
    sweep, log = _logged_sweep(tmp_path)
    with _read_only(tmp_path / "locked") as locked:
        out = locked if where == "existing" else locked / "run"
        line = _refused(_cli("run", str(sweep), "--out", str(out), "--executor", "inline", "--no-progress"), str(out))
        assert "not writable" in line
        assert list(locked.iterdir()) == [] and not log.exists()


def _store_of_another_kind(tmp_path: Path, kind: str) -> bytes:
    """The bytes of a results.db that is not a sound store."""
    if kind == "garbage":
        return b"these bytes are no SQLite database\n" * 200
    if kind == "zero-length":
        return b""
    if kind == "another database":
        other = tmp_path / "other.db"
        conn = sqlite3.connect(other)
        with conn:
            conn.execute("CREATE TABLE notes (text TEXT)")
            conn.execute("INSERT INTO notes VALUES ('mine')")
        conn.close()
        return other.read_bytes()
    assert kind == "truncated"
    from galilai_detect.bench.runner import run_sweep

    sweep = tiny_sweep(name="whole", seeds=3)
    run_sweep(sweep, tmp_path / "whole", executor="inline", progress=False)
    data = (tmp_path / "whole" / "results.db").read_bytes()
    return data[: len(data) // 2]


@pytest.mark.parametrize("kind", ["garbage", "zero-length", "truncated", "another database"])
def test_a_corrupt_store_is_refused_and_never_written_to(tmp_path, kind):
    """A corrupt results.db used to end in a sqlite3.DatabaseError traceback; a zero-length one was
    silently taken for a new store (and another SQLite database got the store's tables)."""
    sweep, log = _logged_sweep(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    db = out / "results.db"
    db.write_bytes(_store_of_another_kind(tmp_path, kind))
    before = db.read_bytes()
    line = _refused(_cli("run", str(sweep), "--out", str(out), "--executor", "inline", "--no-progress"), str(db))
    assert "left as it is" in line
    assert db.read_bytes() == before and not log.exists()
    assert sorted(p.name for p in out.iterdir()) == ["results.db"]
    _refused(_cli("report", str(out)), str(db))  # the report refuses it too
    assert db.read_bytes() == before


@pytest.mark.parametrize("command", ["run", "plan"])
@pytest.mark.parametrize("workers", ["0", "-2"])
def test_workers_below_one_are_refused(tmp_path, command, workers):
    """``--workers 0`` used to mean "as many as CPUs", and a negative count one worker."""
    sweep, log = _logged_sweep(tmp_path)
    out = ("--out", str(tmp_path / "out")) if command == "run" else ()
    _refused(_cli(command, str(sweep), *out, "--workers", workers), f"--workers must be at least 1, got {workers}")
    assert not (tmp_path / "out").exists() and not log.exists()


def test_an_unknown_detector_in_a_sweep_file_is_refused_before_any_cell(tmp_path):
    """A detector name no detector has, beside one that runs, used to be skipped with a warning
    (exit code 0); it is a mistake in the sweep. (A detector whose module does not import here,
    an optional dependency, is still skipped: `test_unavailable_detector_skipped_or_refused`.)"""
    sweep, log = _logged_sweep(tmp_path, DetectorSpec("galilia", label="typo"))
    out = tmp_path / "out"
    line = _refused(_cli("run", str(sweep), "--out", str(out), "--executor", "inline", "--no-progress"),
                    "'typo'", "'galilia'")
    assert "unknown detector" in line
    assert not out.exists() and not log.exists()


@pytest.mark.parametrize(("spec", "named"), [
    (DetectorSpec(FAKE, {"no_such_argument": 1}, label="bad-fake"), ("'bad-fake'", "no_such_argument", "TypeError")),
    (DetectorSpec("galilai", {"alpha": -1}, label="bad-galilai"), ("'bad-galilai'", "alpha", "-1", "ValueError")),
])
@pytest.mark.parametrize("command", ["run", "plan"])
def test_bad_detector_params_are_refused_before_any_cell(tmp_path, spec, named, command):
    """Params a detector's constructor refuses used to be found in every worker, each of the
    detector's cells an error row (exit code 1) beside the other detectors' computed ones."""
    sweep, log = _logged_sweep(tmp_path, spec)
    out = ("--out", str(tmp_path / "out"), "--executor", "inline", "--no-progress") if command == "run" else ()
    line = _refused(_cli(command, str(sweep), *out), *named)
    assert "refuses its params" in line
    assert not (tmp_path / "out").exists() and not log.exists()
