"""The real study server in a subprocess on loopback: start, wait until it answers, kill.

``LiveServer`` runs ``clear-study serve --workers N`` (N > 1 needs PostgreSQL) with its own environment
(``DATA_DIR``, ``DATABASE_URL``, ``ADMIN_TOKEN``...). Its output goes to a log file,
so tests can check what the server writes to its logs.

Used by ``bench/load.py`` and ``tests/e2e/test_crash_recovery.py``.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx

from app.throwaway_postgres import free_port

CLEAR_STUDY = Path(sys.executable).with_name("clear-study")


#: a simulated crowd comes from one address (loopback), a real one from many: benchmarks that
#: run thousands of sessions lift the per-client session start limit (app/services/limits.py)
ONE_ADDRESS_CROWD = {"SESSION_BURST_PER_CLIENT": "1000000000", "SESSION_RATE_PER_CLIENT": "1000000"}


class ServerDidNotStart(RuntimeError):
    """The server exited or did not answer GET /api/study in time."""


class LiveServer:
    """One server process group. ``start()`` blocks until GET /api/study answers 200.

    ``env`` is added to this process's environment. The log file (stdout and
    stderr) is ``log_path`` and is appended to across restarts.
    """

    def __init__(self, log_path: Path, env: dict[str, str], *, port: int | None = None, workers: int = 1) -> None:
        self.log_path = Path(log_path)
        self.env = {**os.environ, **env}
        self.port = port or free_port()
        self.workers = workers
        self.process: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def command(self) -> list[str]:
        return [str(CLEAR_STUDY), "serve", "--host", "127.0.0.1", "--port", str(self.port), "--no-render",
                "--workers", str(self.workers)]

    def start(self, timeout_s: float = 60.0) -> LiveServer:
        with self.log_path.open("ab") as log:
            self.process = subprocess.Popen(self.command(), env=self.env, stdout=log, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, start_new_session=True)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise ServerDidNotStart(f"server exited with {self.process.returncode}: {self.log_tail()}")
            try:
                if httpx.get(f"{self.url}/api/study", timeout=2.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        self.stop()
        raise ServerDidNotStart(f"server did not answer within {timeout_s:.0f} s: {self.log_tail()}")

    def log_tail(self, lines: int = 5) -> str:
        text = self.log_path.read_text(errors="replace") if self.log_path.exists() else ""
        return " | ".join(text.strip().splitlines()[-lines:])

    def cpu_seconds(self) -> float:
        """User + system CPU time used so far by every live process of the server's process group."""
        if self.process is None:
            return 0.0
        total = 0
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                fields = stat.read_text().rsplit(")", 1)[1].split()
            except (OSError, IndexError):
                continue  # the process ended while we looked
            # fields[0] is field 3 of proc(5): state; pgrp is field 5, utime/stime fields 14/15
            if int(fields[2]) == self.process.pid:
                total += int(fields[11]) + int(fields[12])
        return total / os.sysconf("SC_CLK_TCK")

    def kill(self) -> None:
        """SIGKILL the whole process group: no shutdown handler runs, as in a power cut of the process."""
        if self.process is not None and self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait(timeout=30)
        self.process = None

    def stop(self) -> None:
        """SIGTERM (graceful), then SIGKILL after 15 s."""
        if self.process is not None and self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.kill()
        self.process = None

    def __enter__(self) -> LiveServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
