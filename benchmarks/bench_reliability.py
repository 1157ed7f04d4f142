"""Reliability of sweep drivers, measured: the figures of the reliability section of the
benchmarking docs.

1. Kills: a sweep run into one directory, its driver killed (``kill -9`` of its process group)
   at a random moment, restarted, N times, then run to the end: rows committed before a kill and
   missing after it, ``PRAGMA integrity_check``, and the final rows compared with an
   uninterrupted run of the same sweep.
2. Doubled drivers: 2 and 3 drivers started at once on one store: cells computed more than once
   (each detection appends a line to a log), and the rows each driver reports as its own.
3. A frozen driver (``SIGSTOP``, as a hung machine would be): seconds until another driver on
   the store takes over the cells it held, against the lease.
4. Orphaned workers: ``kill -9`` of the driver's process group while its workers are in the
   middle of a 60 s cell: seconds until every worker has exited.

The detector sleeps in each detection (long cells that cost no CPU), so the figures measure the
harness, not a detector. The load average is printed before and after (other work on the machine
slows the start of drivers and workers, not the figures that count rows). Linux only (``/proc``).

    python benchmarks/bench_reliability.py [--kills 10] [--repeats 3] [--seed 0]
"""

from __future__ import annotations

import argparse
import os
import random
import re
import signal
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

from galilai_detect.bench import DetectorSpec, Sweep
from galilai_detect.detection import Detection

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
SUMMARY = re.compile(r": (\d+) ok, (\d+) errors of (\d+) rows to compute")


class SleepyDetector:
    """Sleeps ``sleep`` seconds per detection; appends ``pid fitted_seed cell_seed`` to ``log``
    first. Its verdict and score depend on the cell's seed only (so runs can be compared)."""

    def __init__(self, sleep: float = 0.1, log: str | None = None) -> None:
        self.sleep, self.log = sleep, log
        self.seed = None

    def fit(self, train_envs, seed=None):
        self.seed = seed
        return self

    def detect(self, test_env, seed=None):
        if self.log:
            fd = os.open(self.log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
            try:
                os.write(fd, f"{os.getpid()} {self.seed} {seed}\n".encode())
            finally:
                os.close(fd)
        time.sleep(self.sleep)
        return Detection(bool(seed % 2), float(seed % 1000) / 1000.0)


def _sweep(path: Path, sleep: float, log: Path | None = None, seeds: int = 4) -> tuple[Path, int]:
    params = {"sleep": sleep, **({"log": str(log)} if log else {})}
    sweep = Sweep(name="reliability", env_id="GalilAI/Hopper-v0", seen_factor="mass", train_values=[0.5, 1.5],
                  seen_test_values=[0.4, 0.8, 1.2, 1.6], unseen_factor="gravity_x", unseen_values=[0.0, 2.0, 5.0],
                  nominal=0.0, detectors=[DetectorSpec(f"{Path(__file__).stem}:SleepyDetector", params)], seeds=seeds)
    return sweep.save(path), len(sweep.cells) * seeds


def _start(sweep: Path, out: Path, *args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE), str(ROOT), os.environ.get("PYTHONPATH", "")]))
    cmd = [sys.executable, "-m", "galilai_detect.cli", "bench", "run", str(sweep), "--out", str(out),
           "--no-progress", *args]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _finish(proc: subprocess.Popen) -> tuple[int, int, int]:
    out, err = proc.communicate(timeout=600)
    if proc.returncode != 0:
        raise RuntimeError(f"a driver failed ({proc.returncode}): {err[-2000:]}")
    ok, errors, planned = map(int, SUMMARY.search(out).groups())
    return ok, errors, planned


def _kill_group(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def _query(db: Path, sql: str, *params: object) -> list[tuple]:
    if not db.exists():
        return []
    conn = sqlite3.connect(db, timeout=60)
    try:
        return conn.execute(sql, params).fetchall()
    except sqlite3.OperationalError:  # the schema is not there yet
        return []
    finally:
        conn.close()


def _results(db: Path) -> dict[tuple, tuple]:
    return {(seed, u, s): (status, ootd, score) for seed, u, s, status, ootd, score in
            _query(db, "SELECT seed, unseen_value, seen_value, status, is_ootd, score FROM results")}


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state not in ("Z", "X")


def kills(tmp: Path, n_kills: int, rng: random.Random) -> None:
    sweep, n_rows = _sweep(tmp / "kills.toml", sleep=0.3, seeds=8)
    args = ("--workers", "2", "--cells-per-unit", "4")
    reference = tmp / "reference"
    _finish(_start(sweep, reference, *args))
    out = tmp / "killed"
    db = out / "results.db"
    lost = 0
    at_kill, kill_times = [], []
    for _ in range(n_kills):
        before = dict(_query(db, "SELECT id, finished_at FROM results"))
        proc = _start(sweep, out, *args)
        delay = rng.uniform(1.0, 5.0)  # start-up included: some kills strike before any row
        kill_times.append(delay)
        time.sleep(delay)
        _kill_group(proc)
        after = dict(_query(db, "SELECT id, finished_at FROM results"))
        lost += sum(after.get(i) != f for i, f in before.items())
        at_kill.append(len(after))
    before = dict(_query(db, "SELECT id, finished_at FROM results"))
    _finish(_start(sweep, out, *args))
    after = dict(_query(db, "SELECT id, finished_at FROM results"))
    lost += sum(after.get(i) != f for i, f in before.items())
    same = _results(db) == _results(reference / "results.db")
    errors = sum(status != "ok" for status, _, _ in _results(db).values())
    print(f"1. kills: {n_kills} x kill -9 of the driver's process group, {min(kill_times):.1f} to "
          f"{max(kill_times):.1f} s after its start, then a run to the end; {n_rows} rows, 2 workers")
    print(f"   rows stored after each kill: {', '.join(map(str, at_kill))} (of {n_rows})")
    print(f"   rows lost (committed before a kill, missing or changed after): {lost}")
    print(f"   integrity_check: {_query(db, 'PRAGMA integrity_check')[0][0]}; error rows: {errors}; "
          f"leases left: {_query(db, 'SELECT COUNT(*) FROM claims')[0][0]}")
    print(f"   final rows identical to the uninterrupted run (status, verdict, score): {'yes' if same else 'NO'}")


def doubled(tmp: Path, repeats: int) -> None:
    print("\n2. drivers started at once on one store (local executor, 1 worker each, 2 cells per unit)")
    for n_drivers in (2, 3):
        twice, shares = [], []
        for r in range(repeats):
            run = tmp / f"doubled-{n_drivers}-{r}"
            run.mkdir()
            log = run / "computed.log"
            sweep, n_rows = _sweep(run / "s.toml", sleep=0.1, log=log)
            procs = [_start(sweep, run / "out", "--workers", "1", "--cells-per-unit", "2") for _ in range(n_drivers)]
            summaries = [_finish(p) for p in procs]
            counts = Counter(tuple(line.split()[1:]) for line in log.read_text().splitlines())
            twice.append(sum(c > 1 for c in counts.values()))
            rows = _query(run / "out" / "results.db", "SELECT COUNT(*) FROM results")[0][0]
            assert rows == n_rows == len(counts), (rows, n_rows, len(counts))
            shares.append("+".join(str(ok) for ok, _, _ in summaries) + f" = {sum(ok for ok, _, _ in summaries)}")
        print(f"   {n_drivers} drivers, {n_rows} cells, {repeats} runs: cells computed twice {twice}; "
              f"rows each driver reports as its own: {'; '.join(shares)}")


def frozen(tmp: Path, repeats: int, lease: float = 10.0) -> None:
    print(f"\n3. a frozen driver (SIGSTOP) holding every cell, lease {lease:g} s: seconds from the freeze until "
          "another driver, started then, claims them")
    waits = []
    for r in range(repeats):
        run = tmp / f"frozen-{r}"
        run.mkdir()
        sweep, n_rows = _sweep(run / "s.toml", sleep=0.5)
        out = run / "out"
        db = out / "results.db"
        # 4 seeds, 4 workers: 4 units, all claimed at once
        victim = _start(sweep, out, "--workers", "4", "--lease-seconds", str(lease))
        survivor = None
        try:
            mine = f"%:{victim.pid}:%"
            while _query(db, "SELECT COUNT(*) FROM claims WHERE owner LIKE ?", mine) != [(n_rows,)]:
                time.sleep(0.05)
            while True:  # freeze it outside a transaction (inside one it would hold the write lock)
                os.kill(victim.pid, signal.SIGSTOP)
                conn = sqlite3.connect(db, timeout=0.2, isolation_level=None)
                try:
                    conn.execute("BEGIN IMMEDIATE")
                    conn.execute("ROLLBACK")
                    break
                except sqlite3.OperationalError:
                    os.kill(victim.pid, signal.SIGCONT)
                    time.sleep(0.05)
                finally:
                    conn.close()
            stopped = time.monotonic()
            survivor = _start(sweep, out, "--executor", "inline", "--lease-seconds", str(lease))
            while not _query(db, "SELECT 1 FROM claims WHERE owner LIKE ?", f"%:{survivor.pid}:%"):
                if survivor.poll() is not None:
                    raise RuntimeError(f"the other driver ended: {survivor.communicate()}")
                time.sleep(0.02)
            waits.append(time.monotonic() - stopped)
        finally:
            _kill_group(victim)
            if survivor is not None:
                _kill_group(survivor)
    print(f"   {repeats} runs: {', '.join(f'{w:.2f}' for w in waits)} s (the lease runs out "
          f"{lease * 5 / 6:.1f} to {lease:.1f} s after the frozen driver's last heartbeat; a waiting driver asks "
          f"again every {min(5.0, lease / 4):.1f} s)")


def orphans(tmp: Path, repeats: int) -> None:
    print("\n4. orphaned workers: kill -9 of the driver's process group while 2 workers are in a 60 s cell")
    seconds = []
    for r in range(repeats):
        run = tmp / f"orphans-{r}"
        run.mkdir()
        log = run / "computed.log"
        sweep, _ = _sweep(run / "s.toml", sleep=60.0, log=log)
        proc = _start(sweep, run / "out", "--workers", "2")
        workers: set[int] = set()
        try:
            while len(workers) < 2:
                time.sleep(0.05)
                workers = {int(line.split()[0]) for line in log.read_text().splitlines()} if log.exists() else set()
            time.sleep(0.5)
            os.killpg(proc.pid, signal.SIGKILL)
            killed = time.monotonic()
            proc.wait()
            while any(_alive(p) for p in workers) and time.monotonic() - killed < 90:
                time.sleep(0.01)
            seconds.append(time.monotonic() - killed)
        finally:
            _kill_group(proc)
            for p in workers:
                if _alive(p):
                    os.kill(p, signal.SIGKILL)
    print(f"   seconds until both workers had exited, {repeats} runs: {', '.join(f'{s:.2f}' for s in seconds)} "
          f"(median {statistics.median(seconds):.2f}, max {max(seconds):.2f})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kills", type=int, default=10, help="kills of the driver in part 1")
    parser.add_argument("--repeats", type=int, default=3, help="runs of parts 2 to 4")
    parser.add_argument("--seed", type=int, default=0, help="seed of the kill times")
    args = parser.parse_args()
    print(f"load average (1, 5, 15 min) before: {' '.join(f'{x:.2f}' for x in os.getloadavg())}; "
          f"{os.cpu_count()} CPUs\n")
    with tempfile.TemporaryDirectory() as tmp:
        kills(Path(tmp), args.kills, random.Random(args.seed))
        doubled(Path(tmp), args.repeats)
        frozen(Path(tmp), args.repeats)
        orphans(Path(tmp), args.repeats)
    print(f"\nload average (1, 5, 15 min) after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
