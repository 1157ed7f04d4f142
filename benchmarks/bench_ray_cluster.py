"""The Ray executor on a real multi-node cluster: a head and two worker nodes started as separate
``ray start`` processes on this machine (each with its own CPUs, object store, ports and temp
directory, on 127.0.0.1), driven by ``galilai bench run --executor ray --address 127.0.0.1:PORT``.

1. Scaling: rows/hour of a sweep whose cells sleep (the harness, not a detector, is measured) on
   1 worker node, then on 2.
2. Overhead: a sweep whose cells cost real CPU (the shipped ``hopper-gravity-mass-quick``, all
   three detectors) on the 2-node cluster and on the local pool with as many workers, run in
   turn (``--repeats`` pairs), with the load average around each run.
3. A node dies: ``kill -9`` of a busy worker node's raylet mid-sweep (``--kills`` times, a fresh
   node added each time; every other time a third node waits idle, so that the lost unit can
   start again at once). The sweep must finish with every row ``ok``, no row stored before the
   kill lost or changed, the cell in flight on the dead node computed again on another node, and
   no other cell computed twice (every detection appends a line to a log).

The cluster's processes are stopped by their process group ids (never ``ray stop``, which would
stop every Ray on the machine), and its temp directories removed, however the script ends. The
nodes and the drivers all run in this script's session, so that they share the CPUs alike where
the kernel schedules sessions as groups (autogroup). Linux only.

    python benchmarks/bench_ray_cluster.py [--kills 2] [--repeats 1] [--cell-seconds 1.0] [--skip-overhead]
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import sqlite3
import subprocess
import sys
import tempfile
import time
from collections import Counter
from datetime import datetime
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT / "tests"))  # the fake detectors and the cluster helper live with the tests

from bench_fakes import FAKE, tiny_sweep  # noqa: E402
from ray_cluster import LocalRayCluster  # noqa: E402

from galilai_detect.bench import DetectorSpec  # noqa: E402

SUMMARY = re.compile(r": (\d+) ok, (\d+) errors of (\d+) rows to compute")
#: Every process started here sees this tree's packages and the fake detectors.
PYTHONPATH = os.pathsep.join(p for p in (str(ROOT), str(ROOT / "tests"), os.environ.get("PYTHONPATH")) if p)


def load() -> str:
    return " ".join(f"{x:.1f}" for x in os.getloadavg())


def run_driver(sweep: str, out: Path, *args: str, timeout: float = 900) -> tuple[float, str]:
    """``galilai bench run SWEEP --out OUT ARGS``: (wall seconds, its output); raise on a failure."""
    cmd = [sys.executable, "-m", "galilai_detect.cli", "bench", "run", sweep, "--out", str(out), "--no-progress", *args]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env={**os.environ, "PYTHONPATH": PYTHONPATH})
    seconds = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited with {proc.returncode}:\n{proc.stdout}\n{proc.stderr[-4000:]}")
    return seconds, proc.stdout + proc.stderr


def query(db: Path, sql: str) -> list[tuple]:
    # mode=rw: an OperationalError if the driver has not made the store yet (connecting would
    # make an empty file, which the driver refuses as no store)
    conn = sqlite3.connect(f"{db.resolve().as_uri()}?mode=rw", uri=True, timeout=30)
    try:
        return conn.execute(sql).fetchall()
    finally:
        conn.close()


def stored_rows(db: Path) -> int:
    try:
        return query(db, "SELECT COUNT(*) FROM results")[0][0]
    except sqlite3.OperationalError:  # not created yet
        return 0


def cell_span(db: Path) -> float:
    """Seconds from the first cell's start to the last cell's end, as the rows record them."""
    (first, last), = query(db, "SELECT MIN(started_at), MAX(finished_at) FROM results")
    return (datetime.fromisoformat(last) - datetime.fromisoformat(first)).total_seconds()


def sleepy_sweep(path: Path, name: str, seconds: float, seeds: int, log: Path | None = None) -> tuple[str, int]:
    params = {"sleep": seconds, **({"log": str(log)} if log else {})}
    sweep = tiny_sweep(name=name, detectors=[DetectorSpec(FAKE, params)], seeds=seeds, unseen=(0.0, 2.0, 5.0),
                       seen=(0.4, 0.8, 1.2, 1.6))
    return str(sweep.save(path)), len(sweep.cells) * seeds


# -- 1. scaling ------------------------------------------------------------------------------------
def scaling(cluster: LocalRayCluster, work: Path, seconds: float) -> None:
    sweep, n = sleepy_sweep(work / "scaling.toml", "ray-scaling", seconds, seeds=2)
    print(f"\n1. rows/hour, {n} cells of {seconds:g} s of sleep each (2 seeds: 2 units)")
    print(f"   {'worker nodes':>12} {'command s':>10} {'rows/hour':>10} {'cells span s':>13} {'rows/hour (span)':>17}  load")
    for nodes in (1, 2):
        while len(cluster.workers) < nodes:
            cluster.add_worker(1)
        cluster.wait_for_nodes()
        out = work / f"scaling-{nodes}"
        wall, _ = run_driver(sweep, out, "--executor", "ray", "--address", cluster.address)
        span = cell_span(out / "results.db")
        print(f"   {nodes:>12} {wall:>10.1f} {n / wall * 3600:>10.0f} {span:>13.1f} {n / span * 3600:>17.0f}  {load()}")


# -- 2. overhead -----------------------------------------------------------------------------------
def overhead(cluster: LocalRayCluster, work: Path, repeats: int) -> None:
    sweep = "hopper-gravity-mass-quick"
    workers = len(cluster.workers)
    print(f"\n2. Ray against the local pool: {sweep} (all three detectors, 36 rows), {workers} workers each, in turn")
    print(f"   {'run':>4} {'executor':>8} {'command s':>10} {'rows/hour':>10}  load before -> after")
    times: dict[str, list[float]] = {"local": [], "ray": []}
    for r in range(repeats):
        for executor in ("local", "ray") if r % 2 == 0 else ("ray", "local"):
            args = (["--executor", "ray", "--address", cluster.address] if executor == "ray"
                    else ["--executor", "local", "--workers", str(workers)])
            before = load()
            wall, text = run_driver(sweep, work / f"overhead-{executor}-{r}", *args)
            ok, errors, planned = map(int, SUMMARY.search(text).groups())
            assert errors == 0 and ok == planned, text
            times[executor].append(wall)
            print(f"   {r:>4} {executor:>8} {wall:>10.1f} {ok / wall * 3600:>10.0f}  {before} -> {load()}")
    print(f"   Ray / local (sum of command seconds): {sum(times['ray']) / sum(times['local']):.2f}x")


# -- 3. a node dies --------------------------------------------------------------------------------
def kill_a_node(cluster: LocalRayCluster, work: Path, seconds: float, attempt: int) -> None:
    """Two units on two busy nodes; with ``spare`` (odd attempts), a third node waits idle, so the
    lost unit starts again at once instead of after the other node's unit."""
    spare = attempt % 2 == 1
    log = work / f"kill-{attempt}.log"
    sweep, n = sleepy_sweep(work / f"kill-{attempt}.toml", f"ray-kill-{attempt}", seconds, seeds=2, log=log)
    while len(cluster.workers) < 2 + spare:
        cluster.add_worker(1)
    cluster.wait_for_nodes()
    out = work / f"kill-{attempt}"
    db = out / "results.db"
    cmd = [sys.executable, "-m", "galilai_detect.cli", "bench", "run", sweep, "--out", str(out), "--no-progress",
           "--executor", "ray", "--address", cluster.address, "--workers", "2"]
    driver = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env={**os.environ, "PYTHONPATH": PYTHONPATH})
    try:
        deadline = time.monotonic() + 300
        # a few rows in, with both units running: kill the raylet of a node that runs one
        while stored_rows(db) < 3 or sum(node.busy() for node in cluster.workers) < 2:
            if driver.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the sweep ended before the kill: {driver.communicate()}")
            time.sleep(0.05)
        victim = [node for node in cluster.workers if node.busy()][attempt // 2 % 2]
        victim_pids = set(victim.processes())
        before = dict(query(db, "SELECT id, finished_at FROM results"))
        killed_at = time.time()
        victim.kill_raylet()
        stdout, stderr = driver.communicate(timeout=300)
    finally:
        if driver.poll() is None:
            driver.kill()
            driver.wait()
    ended = time.time()
    assert driver.returncode == 0, stderr[-4000:]
    ok, errors, planned = map(int, SUMMARY.search(stdout).groups())
    rows = query(db, "SELECT id, status, finished_at, worker, seed || ' ' || cell_seed, started_at FROM results")
    after = {i: f for i, _, f, *_ in rows}
    lost = [i for i in before if after.get(i) != before[i]]
    starts = [line.split() for line in log.read_text().splitlines()]  # pid fitted_seed cell_seed
    counts = Counter(f"{s} {c}" for _, s, c in starts)
    twice = {cell for cell, k in counts.items() if k > 1}
    first_pid = {}
    for pid, s, c in starts:
        first_pid.setdefault(f"{s} {c}", int(pid))
    # the cells computed twice were in flight on the dead node, and were redone on the other one
    redone = {c: int(w.rsplit(":", 1)[1]) for _, _, _, w, c, _ in rows}
    assert all(first_pid[cell] in victim_pids for cell in twice), (twice, victim_pids)
    assert all(redone[cell] not in victim_pids for cell in twice)
    assert max(counts.values()) <= 2 and len(twice) <= 1, counts
    started = {c: datetime.fromisoformat(t).timestamp() - killed_at for _, _, _, _, c, t in rows}
    finished = {c: datetime.fromisoformat(f).timestamp() - killed_at for _, _, f, _, c, _ in rows}
    redo = [(started[cell], finished[cell]) for cell in twice] or [(float("nan"),) * 2]
    print(f"   {attempt:>4} {'yes' if spare else 'no':>6} {len(before):>12} {len(rows):>5}/{n} "
          f"{sum(s == 'ok' for _, s, *_ in rows):>4} {len(lost):>5} {len(twice):>12} {redo[0][0]:>14.1f} "
          f"{redo[0][1]:>13.1f} {ended - killed_at:>10.1f}  {load()}")
    assert (ok, errors, planned) == (n, 0, n) and len(rows) == n and not lost, stdout
    assert "units lost with their node and run again" in stdout, stdout


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kills", type=int, default=2, help="node deaths to measure (default 2)")
    parser.add_argument("--repeats", type=int, default=1, help="local/Ray pairs of the overhead runs (default 1)")
    parser.add_argument("--cell-seconds", type=float, default=1.0, help="sleep per cell of the fake sweeps")
    parser.add_argument("--skip-overhead", action="store_true", help="skip the hopper-quick overhead runs")
    args = parser.parse_args()
    import ray

    print(f"Ray {ray.__version__}, {os.cpu_count()} CPUs, load average {load()} at the start")
    work = Path(tempfile.mkdtemp(prefix="galilai-ray-bench-"))
    t0 = time.perf_counter()
    try:
        return run(args, work, t0)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def run(args: argparse.Namespace, work: Path, t0: float) -> int:
    n_kill_cells = 24
    with LocalRayCluster(head_cpus=0, env={"PYTHONPATH": PYTHONPATH}) as cluster:
        try:
            cluster.start_head()
            cluster.wait_for_nodes()
            print(f"head (0 CPUs) at {cluster.address}: up in {time.perf_counter() - t0:.1f} s")
            scaling(cluster, work, args.cell_seconds)
            if not args.skip_overhead:
                overhead(cluster, work, args.repeats)
            if args.kills:
                print(f"\n3. kill -9 of a busy worker node's raylet mid-sweep ({n_kill_cells} cells of {args.cell_seconds:g} s "
                      "in 2 units on 2 nodes of 1 CPU, a third node idle or not; seconds after the kill)")
                print(f"   {'kill':>4} {'spare':>6} {'rows before':>12} {'rows':>7} {'ok':>4} {'lost':>5} {'cells twice':>12} "
                      f"{'redo started':>14} {'redo stored':>13} {'sweep done':>10}  load")
                for attempt in range(args.kills):
                    kill_a_node(cluster, work, args.cell_seconds, attempt)
        finally:
            for node in cluster.nodes:
                node.processes()  # note every process, to check below that none is left
    left = cluster.leftovers()
    print(f"\ncluster stopped: {len(cluster.nodes)} nodes started, processes left: {len(left)}; "
          f"temp directory removed: {not cluster.root.exists()}; total {time.perf_counter() - t0:.0f} s")
    return 0 if not left else 1


if __name__ == "__main__":
    sys.exit(main())
