"""Where work units run: in-process, in a local process pool, or on a Ray cluster.

Every executor has the same small interface (:class:`Executor`): ``submit`` a unit, ``poll`` for
events (:class:`CellResult` per finished cell, then :class:`UnitDone`; :class:`UnitFailed` when
the process running a unit dies or the unit fails outside a cell; :class:`UnitLost` when the
machine running it is lost, which is no cell's fault). Results stream back one cell
at a time, so the driver commits each row as soon as it exists. Executors never write to the
store: the driver does.

* ``inline``: in the driver process, one cell per ``poll`` (debugging, tests).
* ``local`` (default): worker processes started with the ``spawn`` start method (they run whole
  detectors, and a forked child that runs torch after its parent used torch's thread pool hangs;
  see :mod:`galilai_detect.backends.process_pool`, whose workers never run torch and may fork),
  each with one BLAS/OpenMP thread; one pipe per
  worker, so a worker killed mid-message cannot corrupt another's channel. A worker that dies
  is replaced. A worker exits, with the processes it started, within a second of the driver's
  death, even in the middle of a cell (:func:`watch_driver`).
* ``ray``: a streaming generator task per unit (``num_cpus=1``, one BLAS/OpenMP thread) on an
  existing cluster (``address``) or a local one started for the run. Needs the ``ray`` extra,
  and the package installed wherever the tasks run. A task lost with its node (the node died, or
  a row still in its object store went with it) is a :class:`UnitLost`: the driver runs its
  remaining cells again elsewhere. Ray's own task retries stay off: a retried generator would start the unit
  from its first cell, computing again the cells whose rows are already stored.
"""

from __future__ import annotations

import collections
import contextlib
import multiprocessing
import multiprocessing.connection
import os
import signal
import threading
import traceback
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, ClassVar

from galilai_detect.bench.protocol import WorkUnitLike
from galilai_detect.bench.protocols import run_unit
from galilai_detect.bench.row import Row

__all__ = ["Executor", "InlineExecutor", "LocalExecutor", "RayExecutor", "make_executor",
           "CellResult", "UnitDone", "UnitFailed", "UnitLost", "EXECUTORS", "watch_driver", "ORPHAN_CHECK_SECONDS"]

EXECUTORS = ("local", "ray", "inline")

#: Thread-count variables set for local workers: the pool is the parallelism.
_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
               "NUMEXPR_NUM_THREADS": "1", "VECLIB_MAXIMUM_THREADS": "1"}


@dataclass(frozen=True)
class CellResult:
    """A cell of unit ``unit_id`` is finished: its row."""

    unit_id: int
    row: Row


@dataclass(frozen=True)
class UnitDone:
    """Unit ``unit_id`` finished all its cells."""

    unit_id: int


@dataclass(frozen=True)
class UnitFailed:
    """Unit ``unit_id`` ended before its last cell: its process died, or it failed outside a cell."""

    unit_id: int
    reason: str


@dataclass(frozen=True)
class UnitLost:
    """Unit ``unit_id`` was lost with the machine running it (a Ray node that died), which is no
    cell's fault: its remaining cells, the one in flight included, may run again elsewhere."""

    unit_id: int
    reason: str


Event = CellResult | UnitDone | UnitFailed | UnitLost


class Executor(ABC):
    """Where work units run. A context manager: leaving it closes the executor, cancelling work
    in flight when an exception is leaving."""

    #: Short name (``"local"``, ``"ray"``, ``"inline"``).
    name: ClassVar[str]
    #: How many units run at once.
    workers: int = 1

    @abstractmethod
    def submit(self, unit: WorkUnitLike) -> None:
        """Queue ``unit``; it runs when a worker is free."""

    @abstractmethod
    def poll(self, timeout: float) -> list[Event]:
        """Events that happened, waiting up to ``timeout`` seconds for the first."""

    def close(self, cancel: bool = False) -> None:  # noqa: B027  (a no-op for executors that hold nothing)
        """Stop; ``cancel`` abandons work in flight instead of letting workers finish cleanly."""

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, exc_type: object, *_: object) -> None:
        self.close(cancel=exc_type is not None)


# -- inline ----------------------------------------------------------------------------------------
class InlineExecutor(Executor):
    """Runs units in the driver process, one cell per :meth:`poll`."""

    name = "inline"

    def __init__(self) -> None:
        self._backlog: collections.deque[WorkUnitLike] = collections.deque()
        self._current: tuple[int, Iterator[Row]] | None = None

    def submit(self, unit: WorkUnitLike) -> None:
        self._backlog.append(unit)

    def poll(self, timeout: float) -> list[Event]:
        if self._current is None:
            if not self._backlog:
                return []
            unit = self._backlog.popleft()
            self._current = (unit.unit_id, run_unit(unit))
        unit_id, rows = self._current
        try:
            return [CellResult(unit_id, next(rows))]
        except StopIteration:
            self._current = None
            return [UnitDone(unit_id)]
        except Exception:
            self._current = None
            return [UnitFailed(unit_id, traceback.format_exc())]

    def close(self, cancel: bool = False) -> None:
        """Drop the queued units; close the one in progress (its training envs with it)."""
        self._backlog.clear()
        if self._current is not None:
            self._current[1].close()
            self._current = None


# -- local process pool ----------------------------------------------------------------------------
#: How often (seconds) a local worker checks that its driver is still there, besides the
#: lifeline's end-of-file, which it notices at once.
ORPHAN_CHECK_SECONDS = 0.5


def watch_driver(lifeline: multiprocessing.connection.Connection,
                 interval: float = ORPHAN_CHECK_SECONDS) -> threading.Thread:
    """Start a daemon thread that ends this worker, and its process group if it leads one, as soon
    as the driver is gone; return the thread.

    Workers lead process groups of their own (so that stopping one stops what its detector
    started), so a signal to the driver's group does not reach them, and the main thread, inside
    a cell, would only see the closed pipe when it sends the cell's row, minutes later on full
    sweeps. Two signs of the driver's death, either enough:

    * ``lifeline``, the read end of a pipe whose write end only the driver holds: when the driver
      dies, the kernel closes it and this end reads end-of-file, at once, on every platform
      multiprocessing supports. A child the driver forked (and so holding the write end) could
      keep it open; hence
    * the parent pid, checked every ``interval`` seconds against the one at the start (the driver,
      or the forkserver, which ends with it): a worker whose parent died is adopted by another
      process (POSIX). ``prctl(PR_SET_PDEATHSIG)`` is not used: Linux-only, it fires
      when the thread that started the worker ends, not the driver, and would kill the workers
      of a driver that starts its executor from a short-lived thread.
    """

    parent = os.getppid()

    def watch() -> None:
        while True:
            try:
                if lifeline.poll(interval):  # the driver never writes: readable means end-of-file
                    break
            except (EOFError, OSError):
                break
            if os.name == "posix" and os.getppid() != parent:
                break
        if hasattr(os, "killpg") and os.getpgrp() == os.getpid():
            os.killpg(os.getpid(), signal.SIGKILL)  # this worker and the processes it started
        os._exit(1)

    thread = threading.Thread(target=watch, name="galilai-bench-driver-watch", daemon=True)
    thread.start()
    return thread


def _local_worker(conn: multiprocessing.connection.Connection, lifeline: multiprocessing.connection.Connection) -> None:
    """Worker loop: receive a unit, stream its rows, repeat; exit when the driver is gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the driver's to handle
    if hasattr(os, "setpgrp"):
        # Its own process group, so that stopping the worker also stops the processes a detector
        # starts (a pybullet rollout pool, say): see _stop.
        os.setpgrp()
    watch_driver(lifeline)
    try:
        conn.send(("ready", None, os.getpid()))
    except (BrokenPipeError, ConnectionError, OSError):
        return
    while True:
        try:
            unit = conn.recv()
        except (EOFError, OSError):
            return
        if unit is None:
            return
        try:
            try:
                for row in run_unit(unit):
                    conn.send(("cell", unit.unit_id, row))
                conn.send(("done", unit.unit_id, None))
            except (BrokenPipeError, ConnectionError, EOFError):
                raise
            except Exception:
                conn.send(("failed", unit.unit_id, traceback.format_exc()))
        except (BrokenPipeError, ConnectionError, EOFError, OSError):
            return  # the driver went away


def _stop(process: Any) -> None:
    """Terminate a worker and the processes it started (its process group, where there are groups)."""
    if hasattr(os, "killpg") and process.pid is not None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(process.pid, signal.SIGTERM)
            return
    process.terminate()


@dataclass
class _Worker:
    process: Any
    conn: multiprocessing.connection.Connection
    unit_id: int | None = None
    dead: bool = False
    ready: bool = False


@contextlib.contextmanager
def _environ(values: dict[str, str]) -> Iterator[None]:
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _describe_exit(code: int | None) -> str:
    if code is None:
        return "is unresponsive"
    if code < 0:
        try:
            return f"was killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"was killed by signal {-code}"
    return f"exited with code {code}"


class LocalExecutor(Executor):
    """A pool of ``workers`` processes on this machine.

    Args:
        workers: Processes (default: the number of CPUs), started with ``spawn`` (a forked worker
            that runs torch after the driver did can hang).
    """

    name = "local"

    def __init__(self, workers: int | None = None) -> None:
        self.workers = max(1, int(workers or os.cpu_count() or 1))
        self._ctx = multiprocessing.get_context("spawn")
        self._backlog: collections.deque[WorkUnitLike] = collections.deque()
        self._pool: list[_Worker] = []
        self._closed = False
        self._failed_starts = 0
        # The workers' lifeline: they hold the read end, only this process the write end, which
        # closes when this process dies, however it dies (see watch_driver).
        self._lifeline_in, self._lifeline = self._ctx.Pipe(duplex=False)
        for _ in range(self.workers):
            self._pool.append(self._start())

    def _start(self) -> _Worker:
        parent, child = self._ctx.Pipe(duplex=True)
        # Not daemonic: a daemonic process may not start children, and detectors may (the pybullet
        # backend's rollout pool). Workers still end with the driver: see watch_driver.
        process = self._ctx.Process(target=_local_worker, args=(child, self._lifeline_in),
                                    daemon=False, name="galilai-bench-worker")
        with _environ(_THREAD_ENV):
            process.start()
        child.close()  # only the worker holds its end: its death is then an EOF here
        return _Worker(process, parent)

    def submit(self, unit: WorkUnitLike) -> None:
        self._backlog.append(unit)
        self._dispatch()

    def _dispatch(self) -> None:
        for w in self._pool:
            if not self._backlog:
                return
            if w.unit_id is None and w.ready and not w.dead:
                unit = self._backlog.popleft()
                try:
                    w.conn.send(unit)
                    w.unit_id = unit.unit_id
                except (BrokenPipeError, ConnectionError, OSError):
                    self._backlog.appendleft(unit)
                    w.dead = True

    def poll(self, timeout: float) -> list[Event]:
        events: list[Event] = []
        waitables = {}
        for w in self._pool:
            waitables[w.conn] = w
            waitables[w.process.sentinel] = w
        ready = multiprocessing.connection.wait(list(waitables), timeout)
        for w in {id(waitables[r]): waitables[r] for r in ready}.values():
            self._drain(w, events)
            if not w.process.is_alive():
                w.dead = True
        for i, w in enumerate(self._pool):
            if w.dead:
                self._drain(w, events)
                w.process.join(timeout=5)
                if w.unit_id is not None:
                    events.append(UnitFailed(w.unit_id, f"worker process {w.process.pid} "
                                             f"{_describe_exit(w.process.exitcode)} while running this cell"))
                w.conn.close()
                if not w.ready:
                    self._failed_starts += 1
                    if self._failed_starts > 2 * self.workers:
                        self.close(cancel=True)
                        raise RuntimeError(
                            f"local worker processes fail to start (the last {_describe_exit(w.process.exitcode)}; "
                            "its error is on stderr). A script that runs sweeps on the local executor must "
                            "guard its entry point with `if __name__ == '__main__':` (workers are spawned)")
                self._pool[i] = self._start()
        self._dispatch()
        return events

    def _drain(self, w: _Worker, events: list[Event]) -> None:
        """Read every complete message the worker sent; mark it dead on EOF or a torn message."""
        if w.conn.closed:
            return
        try:
            while w.conn.poll():
                kind, unit_id, payload = w.conn.recv()
                if kind == "ready":
                    w.ready = True
                    self._failed_starts = 0
                elif kind == "cell":
                    events.append(CellResult(unit_id, payload))
                elif kind == "done":
                    events.append(UnitDone(unit_id))
                    w.unit_id = None
                else:
                    events.append(UnitFailed(unit_id, payload))
                    w.unit_id = None
        except Exception:  # EOF, or a message cut short by the worker's death
            w.dead = True

    def close(self, cancel: bool = False) -> None:
        if self._closed:
            return
        self._closed = True
        for w in self._pool:
            if cancel:
                _stop(w.process)
            else:
                with contextlib.suppress(Exception):
                    w.conn.send(None)
        for w in self._pool:
            w.process.join(timeout=10)
            if w.process.is_alive():
                _stop(w.process)
                w.process.join(timeout=5)
            w.conn.close()
        self._lifeline.close()
        self._lifeline_in.close()


# -- Ray -------------------------------------------------------------------------------------------
def _ray_unit(unit: WorkUnitLike) -> Iterator[Row]:
    yield from run_unit(unit)


class RayExecutor(Executor):
    """Units as Ray streaming-generator tasks, one CPU each.

    Args:
        address: An existing cluster (``"auto"``, ``"ray://host:10001"``, ``"host:6379"``); None
            starts a local cluster for the run (or uses the one this process already started).
        workers: Units in flight at once (default: the cluster's CPUs); for a local cluster, its CPUs.
    """

    name = "ray"

    def __init__(self, address: str | None = None, workers: int | None = None) -> None:
        try:
            import ray
        except ImportError as e:
            raise RuntimeError("the ray executor needs Ray: pip install 'galilai[ray]'") from e
        self._ray = ray
        self._owns = False
        if not ray.is_initialized():
            if address:
                ray.init(address=address, log_to_driver=False)
            else:
                ray.init(num_cpus=workers or os.cpu_count() or 1, include_dashboard=False, log_to_driver=False)
            self._owns = True
        cpus = int(ray.cluster_resources().get("CPU", 1))
        self.workers = max(1, int(workers or cpus))
        # No retries by Ray: see the module docstring (a lost task is resubmitted by the driver).
        # One BLAS/OpenMP thread per task, as in local workers: Ray sets OMP_NUM_THREADS only, and
        # OpenBLAS would start a thread per core of the node in each of the node's tasks.
        self._task = ray.remote(num_cpus=1, max_retries=0, runtime_env={"env_vars": dict(_THREAD_ENV)})(_ray_unit)
        # a task failed because of its node, not its cell (small rows travel inside Ray's replies,
        # so a dead node loses only the rows it had not yet sent, and the cell in flight)
        self._lost = (ray.exceptions.NodeDiedError, ray.exceptions.ObjectLostError)
        self._backlog: collections.deque[WorkUnitLike] = collections.deque()
        self._running: dict[Any, int] = {}

    def submit(self, unit: WorkUnitLike) -> None:
        self._backlog.append(unit)
        self._dispatch()

    def _dispatch(self) -> None:
        while self._backlog and len(self._running) < self.workers:
            unit = self._backlog.popleft()
            self._running[self._task.remote(unit)] = unit.unit_id

    def poll(self, timeout: float) -> list[Event]:
        events: list[Event] = []
        if self._running:
            ready, _ = self._ray.wait(list(self._running), num_returns=1, timeout=timeout)
            if ready:
                ready, _ = self._ray.wait(list(self._running), num_returns=len(self._running), timeout=0)
            for gen in ready:
                unit_id = self._running[gen]
                try:
                    events.append(CellResult(unit_id, self._ray.get(next(gen))))
                except StopIteration:
                    events.append(UnitDone(unit_id))
                    del self._running[gen]
                except self._lost as e:
                    events.append(UnitLost(unit_id, f"the Ray node running it was lost: {type(e).__name__}: {e}"))
                    del self._running[gen]
                    with contextlib.suppress(Exception):  # a lost row on a live node: stop the task
                        self._ray.cancel(gen, force=True)
                except Exception as e:
                    events.append(UnitFailed(unit_id, f"the Ray task failed: {type(e).__name__}: {e}"))
                    del self._running[gen]
        self._dispatch()
        return events

    def close(self, cancel: bool = False) -> None:
        if cancel:
            for gen in list(self._running):
                with contextlib.suppress(Exception):
                    self._ray.cancel(gen, force=True)
        self._running.clear()
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()
            self._owns = False


def make_executor(name: str, workers: int | None = None, address: str | None = None) -> Executor:
    """An executor by name: ``"local"`` (default), ``"ray"`` or ``"inline"``."""
    if name == "local":
        return LocalExecutor(workers)
    if name == "ray":
        return RayExecutor(address, workers)
    if name == "inline":
        return InlineExecutor()
    raise ValueError(f"unknown executor {name!r}; use one of {EXECUTORS}")
