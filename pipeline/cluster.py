"""Clusters of separate processes on this machine: Dask (one ``dask scheduler``, N ``dask worker``)
and Ray (one ``ray start --head``, N ``ray start --address``).

The sweep runs on any Dask cluster through joblib's dask backend
(``clear-study simulate --scheduler ADDRESS``) and on any Ray cluster through Ray's joblib
backend (``RAY_ADDRESS=HOST:PORT clear-study simulate --backend ray``); this module starts
one the way a cluster is started by hand, as separate processes of the ``dask`` or ``ray``
command, so that the test and the bench exercise the same path as a real deployment (tasks
pickled over TCP to other interpreters), not an in-process ``LocalCluster`` or ``ray.init()``.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def cluster_command(name: str) -> str:
    """The ``dask`` or ``ray`` command (``name``) of this interpreter's environment (ValueError,
    with the extra to install, if it is not installed)."""
    beside = Path(sys.executable).with_name(name)
    found = str(beside) if beside.exists() else shutil.which(name)
    if found is None:
        title = name.capitalize()
        raise ValueError(f"a {title} cluster needs {title}: pip install 'clear-study[{name}]'")
    return found


@contextmanager
def dask_cluster(workers: int = 1, threads: int = 1, timeout: float = 120.0) -> Iterator[str]:
    """Start a scheduler and ``workers`` worker processes on 127.0.0.1; yield the scheduler's address.

    Each worker process runs ``threads`` threads. The scheduler picks a free port and
    writes its address to a scheduler file; the context waits (up to ``timeout`` s)
    until every worker has joined, and on exit stops the workers, then the scheduler,
    and waits for each process to end.
    """
    from distributed import Client

    dask = cluster_command("dask")
    processes: list[subprocess.Popen[bytes]] = []
    with tempfile.TemporaryDirectory(prefix="clear-dask-") as directory:
        scheduler_file = str(Path(directory) / "scheduler.json")
        try:
            processes.append(subprocess.Popen([dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                               "--scheduler-file", scheduler_file],
                                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            deadline = time.monotonic() + timeout
            while not Path(scheduler_file).exists():
                if time.monotonic() > deadline or processes[0].poll() is not None:
                    raise RuntimeError("the dask scheduler did not start")
                time.sleep(0.1)
            address = str(json.loads(Path(scheduler_file).read_text())["address"])
            for _ in range(workers):
                processes.append(subprocess.Popen([dask, "worker", address, "--nworkers", "1", "--nthreads", str(threads),
                                                   "--no-dashboard", "--host", "127.0.0.1"],
                                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            with Client(address, timeout=timeout) as client:  # type: ignore[no-untyped-call]
                client.wait_for_workers(workers, timeout=timeout)
            yield address
        finally:
            for process in reversed(processes):  # workers first, so none reconnects to a stopped scheduler
                process.terminate()
            for process in reversed(processes):
                try:
                    process.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()


#: The token of the Ray clusters this process starts: one per process, since Ray reads it once
#: and keeps it for every later connection.
_RAY_TOKEN = secrets.token_hex(16)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _listening(port: int) -> bool:
    with socket.socket() as s:
        return s.connect_ex(("127.0.0.1", port)) == 0


def _stop(processes: list[subprocess.Popen[bytes]], timeout: float) -> None:
    """SIGTERM each ``ray start --block`` (it stops the node's own processes), then wait; a node
    that does not end in ``timeout`` s has its whole process group (its own session) killed."""
    for process in processes:
        if process.poll() is None:
            process.terminate()
    for process in processes:
        try:
            process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()


@contextmanager
def ray_cluster(workers: int = 1, cpus: int = 1, timeout: float = 120.0) -> Iterator[str]:
    """Start a Ray head node with no CPUs of its own and ``workers`` worker nodes of ``cpus`` CPUs
    each (a Ray worker process per CPU) on 127.0.0.1; yield the head's address ``HOST:PORT`` (for
    ``RAY_ADDRESS``).

    Ray 2.61 authenticates every connection with a token: the nodes get this process's own
    (:data:`_RAY_TOKEN`) in ``RAY_AUTH_TOKEN``, which the context also sets in this process's
    environment (restored on exit) for the client that connects. Each node is one ``ray start --block`` process in a
    session of its own, so that stopping it stops what it started and nothing else (never
    ``ray stop``, which stops every Ray process of the user). The context waits (up to
    ``timeout`` s) until every worker node's CPUs are in the cluster (connected for that, then
    disconnected again), and on exit stops the workers, then the head.
    """
    import ray

    command = cluster_command("ray")
    port = _free_port()
    address = f"127.0.0.1:{port}"
    saved = {name: os.environ.get(name) for name in ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN", "RAY_USAGE_STATS_ENABLED")}
    os.environ.update(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=_RAY_TOKEN, RAY_USAGE_STATS_ENABLED="0")
    head: list[subprocess.Popen[bytes]] = []
    nodes: list[subprocess.Popen[bytes]] = []
    with tempfile.TemporaryDirectory(prefix="clear-ray-") as directory:
        try:
            head.append(subprocess.Popen([command, "start", "--head", "--block", f"--port={port}", "--num-cpus=0",
                                          "--node-ip-address=127.0.0.1", "--include-dashboard=false",
                                          "--disable-usage-stats", f"--temp-dir={directory}"],
                                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True))
            deadline = time.monotonic() + timeout
            while not _listening(port):  # a worker node started before the head's GCS would give up
                if time.monotonic() > deadline or head[0].poll() is not None:
                    raise RuntimeError("the ray head node did not start")
                time.sleep(0.1)
            for _ in range(workers):
                nodes.append(subprocess.Popen([command, "start", "--block", f"--address={address}", f"--num-cpus={cpus}",
                                               "--node-ip-address=127.0.0.1", "--disable-usage-stats"],
                                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True))
            ray.init(address=address, logging_level="ERROR", log_to_driver=False)
            while ray.cluster_resources().get("CPU", 0) < workers * cpus:
                if time.monotonic() > deadline or any(p.poll() is not None for p in head + nodes):
                    raise RuntimeError("the ray worker nodes did not start")
                time.sleep(0.2)
            ray.shutdown()  # the cluster is up; whoever uses it connects on its own, as a client elsewhere would
            yield address
        finally:
            ray.shutdown()
            _stop(nodes, 30)  # workers first, so none waits on a stopped head
            _stop(head, 30)
            for name, value in saved.items():
                if value is None:
                    os.environ.pop(name, None)
                else:
                    os.environ[name] = value
