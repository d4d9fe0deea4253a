"""Session start limits from one address: a lab behind one NAT gets in, a flood does not.

One server process (`clear-study serve`, SQLite, placeholder videos, the default
limits) on loopback; every request comes from 127.0.0.1, as from one NAT:

1. a lab: ``--lab`` participants (default 300) start their sessions within
   ``--lab-seconds`` (default 2 s), each with its own MTurk worker ID;
2. a flood: ``--flooders`` concurrent connections start sessions as fast as the server
   answers, for ``--flood-seconds`` (default 10 s), each with a new made-up ID.

Printed: how many of the lab's starts got 201 and 429, and the flood's sessions
admitted per second against the requests per second it sent.

    .venv/bin/python bench/session_limits.py
"""

from __future__ import annotations

import argparse
import asyncio
import os
import tempfile
import time
from collections import Counter
from pathlib import Path


import httpx

from app.core.config import Settings
from app.study_media import write_placeholder_media
from pipeline.study import load_study
from app.live_server import LiveServer


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lab", type=int, default=300, help="participants behind one address (default 300)")
    parser.add_argument("--lab-seconds", type=float, default=2.0, help="they all start within this (default 2)")
    parser.add_argument("--flooders", type=int, default=20, help="concurrent flooding connections (default 20)")
    parser.add_argument("--flood-seconds", type=float, default=10.0, help="how long the flood lasts (default 10)")
    args = parser.parse_args(argv)
    if args.lab < 1 or args.flooders < 1 or args.lab_seconds <= 0 or args.flood_seconds <= 0:
        parser.error("every count and duration must be positive")
    return args


def mturk(worker: str) -> dict:
    return {"platform": "mturk", "consent": True, "worker_id": worker, "assignment_id": f"A-{worker}",
            "hit_id": "H1", "turk_submit_to": "https://workersandbox.mturk.com"}


async def lab(url: str, n: int, within_s: float) -> Counter:
    async with httpx.AsyncClient(base_url=url, timeout=30, limits=httpx.Limits(max_connections=100)) as http:
        async def one(i: int) -> int:
            await asyncio.sleep(within_s * i / n)
            return (await http.post("/api/sessions", json=mturk(f"LAB{i}"))).status_code

        return Counter(await asyncio.gather(*(one(i) for i in range(n))))


async def flood(url: str, connections: int, seconds: float) -> tuple[Counter, float]:
    statuses: Counter = Counter()
    deadline = time.monotonic() + seconds
    async with httpx.AsyncClient(base_url=url, timeout=30,
                                 limits=httpx.Limits(max_connections=connections)) as http:
        async def hammer(k: int) -> None:
            i = 0
            while time.monotonic() < deadline:
                i += 1
                statuses[(await http.post("/api/sessions", json=mturk(f"FLOOD{k}-{i}"))).status_code] += 1

        started = time.monotonic()
        await asyncio.gather(*(hammer(k) for k in range(connections)))
    return statuses, time.monotonic() - started


def run(args: argparse.Namespace) -> int:
    wall_start = time.perf_counter()
    defaults = Settings.model_fields
    with tempfile.TemporaryDirectory(prefix="clear-study-limits-bench-") as tmp:
        data_dir = Path(tmp) / "data"
        write_placeholder_media(load_study(), data_dir / "media")
        env = {"DATA_DIR": str(data_dir), "DATABASE_URL": f"sqlite:///{data_dir / 'clear_study.sqlite'}",
               "ENVIRONMENT": "development", "ADMIN_TOKEN": "limits-bench-admin-token-01"}
        with LiveServer(Path(tmp) / "server.log", env) as server:
            lab_statuses = asyncio.run(lab(server.url, args.lab, args.lab_seconds))
        with LiveServer(Path(tmp) / "server2.log", {**env, "DATABASE_URL": f"sqlite:///{data_dir / 'flood.sqlite'}"}) as server:
            flood_statuses, flood_s = asyncio.run(flood(server.url, args.flooders, args.flood_seconds))
    wall = time.perf_counter() - wall_start
    sent = sum(flood_statuses.values())
    print(f"limits: {defaults['SESSION_BURST_PER_CLIENT'].default} at once then "
          f"{defaults['SESSION_RATE_PER_CLIENT'].default:g}/s per address; "
          f"{defaults['SESSION_BURST_PER_ID'].default} then one a minute per platform ID")
    print(f"lab of {args.lab} behind one address, starting within {args.lab_seconds:g} s: "
          f"{lab_statuses.get(201, 0)} started (201), {lab_statuses.get(429, 0)} refused (429), "
          f"other {sum(n for s, n in lab_statuses.items() if s not in (201, 429))}")
    print(f"flood from one address, {args.flooders} connections for {flood_s:.1f} s: {sent} requests "
          f"({sent / flood_s:.0f}/s), {flood_statuses.get(201, 0)} sessions admitted "
          f"({flood_statuses.get(201, 0) / flood_s:.1f}/s), {flood_statuses.get(429, 0)} refused with 429, "
          f"other {sum(n for s, n in flood_statuses.items() if s not in (201, 429))}")
    print(f"whole command wall time {wall:.1f} s; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run(parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
