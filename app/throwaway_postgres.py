"""A throwaway PostgreSQL server from Debian's binaries, for tests and benchmarks.

``ThrowawayPostgres`` runs ``initdb`` and ``pg_ctl`` from ``/usr/lib/postgresql/*/bin``
into a temporary directory, listens on 127.0.0.1 on a free port (and on a unix
socket inside that directory), creates one database and exposes its SQLAlchemy URL
(``postgresql+psycopg://...``). PostgreSQL refuses to run as root, so as root every
server command runs as the ``postgres`` user through ``runuser`` and the directory
is handed to that user.

Used by ``tests/conftest.py`` (the ``postgres_url`` fixture) and ``bench/load.py``.
"""

from __future__ import annotations

import glob
import os
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path

INSTALL_HINT = "no PostgreSQL server binaries under /usr/lib/postgresql/*/bin: apt-get install postgresql"


class PostgresUnavailable(RuntimeError):
    """PostgreSQL's server binaries are missing or the server would not start."""


def find_postgres_bin() -> Path:
    """The newest ``/usr/lib/postgresql/<major>/bin`` that holds ``initdb`` and ``pg_ctl``."""
    candidates = [
        Path(d)
        for d in glob.glob("/usr/lib/postgresql/*/bin")
        if (Path(d) / "initdb").exists() and (Path(d) / "pg_ctl").exists()
    ]
    if not candidates:
        raise PostgresUnavailable(INSTALL_HINT)
    return max(candidates, key=lambda d: int(d.parent.name) if d.parent.name.isdigit() else -1)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ThrowawayPostgres:
    """One PostgreSQL cluster in a temp dir; ``start()`` then ``url``; ``stop()`` deletes it.

    ``durable=False`` turns off fsync (safe for a database that is deleted
    afterwards, and much faster on a shared disk); benchmarks keep it on so their
    figures are those of a real deployment.
    """

    def __init__(self, database: str = "clear_study", *, durable: bool = False) -> None:
        self.database = database
        self.durable = durable
        self.bin_dir = find_postgres_bin()
        self.port = 0
        self.root: Path | None = None

    @property
    def url(self) -> str:
        """SQLAlchemy URL of the created database over TCP loopback."""
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/{self.database}"

    def _run(self, *argv: str | Path) -> None:
        cmd = [str(a) for a in argv]
        if os.geteuid() == 0:
            cmd = ["runuser", "-u", "postgres", "--", *cmd]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        if done.returncode != 0:
            tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["(no output)"]
            raise PostgresUnavailable(f"{Path(argv[0]).name} failed: {tail[0]}")

    def start(self) -> ThrowawayPostgres:
        self.root = Path(tempfile.mkdtemp(prefix="clear-study-pg-"))
        data, sockets = self.root / "data", self.root / "sock"
        sockets.mkdir()
        if os.geteuid() == 0:
            for path in (self.root, sockets):
                shutil.chown(path, "postgres", "postgres")
        try:
            self._run(self.bin_dir / "initdb", "-D", data, "-U", "postgres", "--auth=trust",
                      "-E", "UTF8", "--locale=C", "--no-sync")
            self.port = free_port()
            options = f"-p {self.port} -k {sockets} -c listen_addresses=127.0.0.1 -c max_connections=200"
            if not self.durable:
                options += " -c fsync=off -c full_page_writes=off"
            self._run(self.bin_dir / "pg_ctl", "-D", data, "-o", options, "-l", self.root / "server.log",
                      "-w", "-t", "60", "start")
            self._run(self.bin_dir / "createdb", "-h", "127.0.0.1", "-p", str(self.port), "-U", "postgres",
                      self.database)
        except BaseException:
            self.stop()
            raise
        return self

    def stop(self) -> None:
        """Stop the server (immediately: the data is thrown away) and delete its directory."""
        if self.root is None:
            return
        data = self.root / "data"
        if (data / "postmaster.pid").exists():
            try:
                self._run(self.bin_dir / "pg_ctl", "-D", data, "-m", "immediate", "-w", "stop")
            except PostgresUnavailable:
                pass  # already gone; the directory is removed below either way
        shutil.rmtree(self.root, ignore_errors=True)
        self.root = None

    def __enter__(self) -> ThrowawayPostgres:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
