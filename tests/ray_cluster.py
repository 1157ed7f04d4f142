"""A multi-node Ray cluster on this machine, for tests and benchmarks: a head and worker nodes,
each a separate ``ray start --block`` process with its own CPUs, object store, ports and temp
directory, on the loopback address.

Each node runs in a process group of its own, so everything it starts (GCS, raylet, agents,
worker processes) can be found, and stopped, by that group id alone: :meth:`LocalRayCluster.close`
kills exactly the processes of the nodes it started, never another Ray on the machine (which
``ray stop`` would). The nodes stay in the caller's session: where the kernel groups the
processes of each session for CPU scheduling (autogroup), nodes in sessions of their own would
each get a share of the CPUs as large as the caller's, and beat a local pool on a busy machine.
Linux only (``/proc``).
"""

from __future__ import annotations

import collections
import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

#: The smallest object store Ray accepts (75 MiB) plus a little: rows are a few kB.
OBJECT_STORE_BYTES = 80 * 1024 * 1024


def free_ports(n: int) -> list[int]:
    """``n`` distinct TCP ports free on 127.0.0.1 now (bound together, so never the same one twice)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def ray_executable() -> str:
    """The ``ray`` command of this Python environment."""
    path = Path(sys.executable).with_name("ray")
    return str(path) if path.exists() else "ray"


def process_table() -> dict[int, tuple[int, int, int, str]]:
    """{pid: (parent pid, process group, start time, command name)} of the live processes."""
    table = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            head, rest = (entry / "stat").read_text().rsplit(")", 1)
        except OSError:
            continue
        fields = rest.split()  # after the name: state ppid pgrp session ... (starttime is the 20th)
        if fields[0] not in ("Z", "X"):
            table[int(entry.name)] = (int(fields[1]), int(fields[2]), int(fields[19]), head.split("(", 1)[1])
    return table


def group_processes(pgid: int, table: dict[int, tuple[int, int, int, str]] | None = None) -> dict[int, tuple[int, str]]:
    """{pid: (start time, command name)} of the live processes of process group ``pgid`` and of
    their descendants (Ray's worker processes lead process groups of their own)."""
    table = process_table() if table is None else table
    found = {pid for pid, (_, group, _, _) in table.items() if group == pgid}
    children = collections.defaultdict(list)
    for pid, (parent, *_) in table.items():
        children[parent].append(pid)
    todo = list(found)
    while todo:
        for child in children[todo.pop()]:
            if child not in found:
                found.add(child)
                todo.append(child)
    return {pid: (table[pid][2], table[pid][3]) for pid in found}


#: The cluster monitor: a driver that reads "PORT,PORT,... TIMEOUT" lines and answers
#: "nodes PORTS alive" once the raylets on those ports are alive (or "nodes PORTS missing").
_MONITOR = """
import sys, time, ray
ray.init(address=sys.argv[1], log_to_driver=False, logging_level="ERROR")
for line in sys.stdin:
    ports, timeout = line.split()
    want, deadline = {int(p) for p in ports.split(",")}, time.monotonic() + float(timeout)
    while not want <= {n["NodeManagerPort"] for n in ray.nodes() if n["Alive"]} and time.monotonic() < deadline:
        time.sleep(0.2)
    ok = want <= {n["NodeManagerPort"] for n in ray.nodes() if n["Alive"]}
    print(f"nodes {ports} {'alive' if ok else 'missing'}", flush=True)
"""


@dataclass
class RayNode:
    """One ``ray start --block`` process and the process group it leads."""

    name: str
    process: subprocess.Popen
    temp_dir: Path
    log: Path
    manager_port: int
    """The raylet's port: the node's identity in ``ray.nodes()``."""
    killed: bool = False
    seen: dict[int, int] = field(default_factory=dict)
    """{pid: start time} of every process of the node seen so far: a worker orphaned by its
    raylet's death is no longer a descendant of the node, but is still stopped."""

    @property
    def pgid(self) -> int:
        return self.process.pid

    def processes(self) -> dict[int, str]:
        """{pid: command name} of the node's live processes."""
        found = group_processes(self.pgid)
        self.seen.update({pid: start for pid, (start, _) in found.items()})
        return {pid: name for pid, (_, name) in found.items()}

    def raylet_pid(self) -> int | None:
        return next((pid for pid, name in self.processes().items() if name == "raylet"), None)

    def busy(self) -> bool:
        """Whether a task of the harness (``_ray_unit``) is running on this node."""
        return any(name.startswith("ray::_ray_unit") for name in self.processes().values())

    def kill_raylet(self) -> int:
        """``kill -9`` this node's raylet (the node dies with it); return its pid."""
        pid = self.raylet_pid()
        if pid is None:
            raise RuntimeError(f"node {self.name} has no raylet")
        self.killed = True
        os.kill(pid, signal.SIGKILL)
        return pid

    def stop(self) -> None:
        """SIGKILL every process of the node's group, until none is left (at most ~10 s)."""
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            table = process_table()
            alive = set(self.processes()) | {pid for pid, start in self.seen.items() if table.get(pid, (0, 0, -1))[2] == start}
            if not alive:
                break
            for pid in alive:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.kill(pid, signal.SIGKILL)
            time.sleep(0.1)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=5)


@dataclass
class LocalRayCluster:
    """A head with ``head_cpus`` CPUs and worker nodes of ``worker_cpus`` CPUs each; a context
    manager that stops every process it started and removes its temp directory, however it ends."""

    head_cpus: int = 0
    #: Extra environment of every node (and so of its workers): ``PYTHONPATH``, say.
    env: dict[str, str] = field(default_factory=dict)
    # short: Ray's unix socket paths live under it, and those are limited to ~107 characters
    root: Path = field(default_factory=lambda: Path(tempfile.mkdtemp(prefix="gray", dir="/tmp")))
    nodes: list[RayNode] = field(default_factory=list)
    port: int = 0
    _monitor: subprocess.Popen | None = None

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"

    def _start(self, name: str, cpus: int, head: bool) -> RayNode:
        # separate ports for everything a node listens on: two nodes on one host must not share any
        ports = free_ports(16)
        temp = self.root / name
        temp.mkdir()
        cmd = [ray_executable(), "start", "--block", "--disable-usage-stats", "--node-ip-address=127.0.0.1",
               f"--num-cpus={cpus}", f"--object-store-memory={OBJECT_STORE_BYTES}", f"--temp-dir={temp}",
               f"--node-manager-port={ports[0]}", f"--object-manager-port={ports[1]}",
               f"--dashboard-agent-listen-port={ports[2]}", f"--dashboard-agent-grpc-port={ports[3]}",
               f"--runtime-env-agent-port={ports[4]}", f"--metrics-export-port={ports[5]}",
               f"--worker-port-list={','.join(map(str, ports[8:]))}"]
        if head:
            self.port = ports[6]
            cmd += ["--head", f"--port={self.port}", "--include-dashboard=false"]
        else:
            cmd += [f"--address={self.address}"]
        log = self.root / f"{name}.log"
        with open(log, "wb") as out:
            process = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                       preexec_fn=os.setpgrp, env={**os.environ, **self.env})
        node = RayNode(name, process, temp, log, ports[0])
        self.nodes.append(node)
        return node

    def start_head(self) -> RayNode:
        return self._start("head", self.head_cpus, head=True)

    def add_worker(self, cpus: int = 1) -> RayNode:
        return self._start(f"worker{len(self.nodes)}", cpus, head=False)

    @property
    def workers(self) -> list[RayNode]:
        """The worker nodes not killed."""
        return [node for node in self.nodes[1:] if not node.killed]

    @property
    def live(self) -> list[RayNode]:
        """The nodes not killed, the head first."""
        return [node for node in self.nodes if not node.killed]

    def wait_for_raylets(self, timeout: float = 60) -> None:
        """Until every node has a raylet and has written its node id (registered with the GCS)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for node in self.live:
                if node.process.poll() is not None:
                    raise RuntimeError(f"ray node {node.name} exited: {node.log.read_text()[-2000:]}")
            if all(node.raylet_pid() is not None for node in self.live):
                return
            time.sleep(0.2)
        raise TimeoutError(f"ray nodes did not start within {timeout} s")

    def wait_for_nodes(self, timeout: float = 60) -> None:
        """Until every node not killed is registered and alive in the cluster.

        Asks a driver that stays connected in a subprocess of its own (started on the first call),
        so that the messages Ray prints to every driver when a node dies stay out of this
        process's output.
        """
        self.wait_for_raylets(timeout)
        if self._monitor is None:
            self._monitor = subprocess.Popen([sys.executable, "-c", _MONITOR, self.address], stdin=subprocess.PIPE,
                                             stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                                             env={**os.environ, **self.env})
        ports = ",".join(str(node.manager_port) for node in self.live)
        self._monitor.stdin.write(f"{ports} {timeout}\n")
        self._monitor.stdin.flush()
        for line in self._monitor.stdout:
            if line.startswith("nodes "):
                if line.strip() != f"nodes {ports} alive":
                    raise TimeoutError(f"not all ray nodes alive after {timeout} s: {line.strip()}")
                return
        raise RuntimeError("the cluster monitor exited")

    def leftovers(self) -> list[int]:
        """The processes of the nodes started here that are still running (none after :meth:`close`)."""
        table = process_table()
        return [pid for node in self.nodes for pid, start in node.seen.items() if table.get(pid, (0, 0, -1))[2] == start]

    def close(self) -> None:
        if self._monitor is not None:
            self._monitor.kill()
            self._monitor.communicate()
            self._monitor = None
        for node in reversed(self.nodes):
            node.stop()
        shutil.rmtree(self.root, ignore_errors=True)

    def __enter__(self) -> "LocalRayCluster":
        return self

    def __exit__(self, *_: object) -> None:
        self.close()
