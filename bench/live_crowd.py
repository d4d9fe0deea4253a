"""What the mode benches (bench/teach.py, bench/compare.py) share: one study server with placeholder media,
a crowd driven against it, and the speed printout.

The server is one `clear-study serve` process (SQLite in a temp DATA_DIR, the study's placeholder clips and
move atlas) on loopback; the crowd is the bench's own coroutine, given the server's URL.
"""

from __future__ import annotations

import asyncio
import os
import tempfile
import time
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.live_server import LiveServer
from app.rendering.atlas import write_placeholder_atlas
from app.study_media import write_placeholder_media
from pipeline.study import load_study


def server_rss_kb(server: LiveServer) -> int:
    for line in Path(f"/proc/{server.process.pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def percentiles(values) -> str:
    v = np.asarray(values) * 1000
    return (f"p50 {np.percentile(v, 50):.1f} ms, p95 {np.percentile(v, 95):.1f} ms, "
            f"p99 {np.percentile(v, 99):.1f} ms, max {v.max():.1f} ms")


@dataclass
class ServedCrowd:
    """A crowd's run against one server: what the crowd returned, and the server's side of it."""

    outcome: Any
    elapsed_s: float
    #: the server process's user + system CPU over the crowd's run, s
    cpu_s: float
    rss_kb: tuple[int, int]
    """the server's RSS before and after the crowd, KiB"""


def serve_crowd(study_toml: Path, prefix: str, crowd: Callable[[str], Coroutine[Any, Any, Any]]) -> ServedCrowd:
    """Start the study's server, run ``crowd(url)`` against it, stop it."""
    with tempfile.TemporaryDirectory(prefix=prefix) as tmp:
        data_dir = Path(tmp) / "data"
        study = load_study(study_toml)
        write_placeholder_media(study, data_dir / "media")
        write_placeholder_atlas(study, data_dir / "media")
        env = {"DATA_DIR": str(data_dir), "ADMIN_TOKEN": "bench-admin-token-0123456789", "ENVIRONMENT": "development",
               "STUDY_FILE": str(study_toml), "DATABASE_URL": "", "MEDIA_DIR": "", "ONE_SESSION_PER_WORKER": ""}
        with LiveServer(Path(tmp) / "server.log", env) as server:
            rss0, cpu0 = server_rss_kb(server), server.cpu_seconds()
            t0 = time.perf_counter()
            outcome = asyncio.run(crowd(server.url))
            elapsed = time.perf_counter() - t0
            cpu = server.cpu_seconds() - cpu0
            rss1 = server_rss_kb(server)
    return ServedCrowd(outcome, elapsed, cpu, (rss0, rss1))


def print_answers(run: ServedCrowd, latencies: list[float], acked_at: list[float], ends: list[float],
                  concurrency: int, label: str = "") -> None:
    """The answers' latency lines: over all answers and while all ``concurrency`` sessions were active.

    ``latencies`` s, ``acked_at`` the wall-clock time each was acknowledged, ``ends`` each session's end.
    """
    steady_end = min(ends)
    steady = [lat for lat, t in zip(latencies, acked_at) if t <= steady_end]
    n = len(latencies)
    print(f"  {label}all    ({n} answers, {n / run.elapsed_s:.0f}/s over {run.elapsed_s:.1f} s): {percentiles(latencies)}")
    print(f"  {label}steady ({len(steady)} answers while all {concurrency} were active): {percentiles(steady)}")


def server_line(run: ServedCrowd, n: int, per: str, per_session: int | None = None) -> str:
    """The server's CPU per ``per`` (``n`` of them), its RSS (and growth per session of ``per_session``), the load."""
    rss0, rss1 = run.rss_kb
    growth = f" ({(rss1 - rss0) / per_session:.0f} KiB per session)" if per_session else ""
    return (f"  server CPU per {per} {1000 * run.cpu_s / n:.2f} ms; server RSS {rss0 / 1024:.0f} -> {rss1 / 1024:.0f} MiB"
            f"{growth}; load average (1 min) {os.getloadavg()[0]:.1f}")
