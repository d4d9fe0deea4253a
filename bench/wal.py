"""SQLite's -wal file while writes continue: its size every 100 ms over ``--seconds`` of writes.

One server process (`clear-study serve`, SQLite in a temp DATA_DIR, placeholder videos);
closed-loop participants (app/crowd_client.py, no pause) take complete sessions for
``--seconds`` (default 60), so the server writes sessions and labels as fast as it can.
A sampler reads the size of the ``-wal`` file every 100 ms from the first write on. The
figures: the largest size seen, the median, how many times the file was cut back, its size
1 s after the writes stopped, the writes done (labels and sessions committed) and the
server's WAL_BOUND_MB. While writes continue the server starts the log over in place
(a RESTART checkpoint), so the file stays at about the bound rather than being cut; it is
cut to 0 bytes once writes pause. Exit code 1 if the file ever exceeded twice the bound
(the bound plus one checkpoint interval of writes).

    .venv/bin/python bench/wal.py                  # 60 s, 100 concurrent participants
    .venv/bin/python bench/wal.py --seconds 10 --concurrency 20
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import sqlite3
import tempfile
import threading
import time
from importlib.metadata import version
from pathlib import Path


import numpy as np

from app.core.config import Settings
from app.study_media import write_placeholder_media
from pipeline.study import load_study
from app.live_server import ONE_ADDRESS_CROWD, LiveServer
from app.crowd_client import run_crowd


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="how long to write (default 60)")
    parser.add_argument("--concurrency", type=int, default=100, help="participants at a time (default 100)")
    parser.add_argument("--wal-bound-mb", type=int, default=Settings.model_fields["WAL_BOUND_MB"].default,
                        help="the server's WAL_BOUND_MB (default the server's default)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.seconds <= 0 or args.concurrency < 1 or args.wal_bound_mb < 1:
        parser.error("--seconds, --concurrency and --wal-bound-mb must be positive")
    return args


def sample_wal(wal_path: Path, stop: threading.Event, sizes: list[int]) -> None:
    while not stop.wait(0.1):
        try:
            sizes.append(wal_path.stat().st_size)
        except OSError:
            sizes.append(0)


def run(args: argparse.Namespace) -> int:
    wall_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="clear-study-wal-bench-") as tmp:
        data_dir = Path(tmp) / "data"
        write_placeholder_media(load_study(), data_dir / "media")
        db_path = data_dir / "clear_study.sqlite"
        env = {"DATA_DIR": str(data_dir), "DATABASE_URL": f"sqlite:///{db_path}", "ENVIRONMENT": "development",
               "ADMIN_TOKEN": "wal-bench-admin-token-0123", "WAL_BOUND_MB": str(args.wal_bound_mb),
               **ONE_ADDRESS_CROWD}
        sizes: list[int] = []
        stop = threading.Event()
        with LiveServer(Path(tmp) / "server.log", env) as server:
            wal_path = Path(f"{db_path}-wal")
            sampler = threading.Thread(target=sample_wal, args=(wal_path, stop, sizes), daemon=True)

            async def write_for(seconds: float) -> list:
                sampler.start()
                crowd = asyncio.create_task(run_crowd(server.url, 1000 * args.concurrency, concurrency=args.concurrency,
                                                      seed=args.seed, keep_alive_client=True,
                                                      worker_prefix="WAL"))
                await asyncio.sleep(seconds)
                crowd.cancel()
                try:
                    await crowd
                except asyncio.CancelledError:
                    pass
                stop.set()
                await asyncio.sleep(1.0)  # a pause in writes: the checkpointer cuts the file
                return wal_path.stat().st_size if wal_path.exists() else 0

            t0 = time.perf_counter()
            after_pause = asyncio.run(write_for(args.seconds))
            wrote_s = time.perf_counter() - t0 - 1.0
        with sqlite3.connect(db_path) as conn:
            labels = conn.execute("SELECT count(*) FROM label_events").fetchone()[0]
            sessions = conn.execute("SELECT count(*) FROM participants").fetchone()[0]
        db_bytes = db_path.stat().st_size
    wall = time.perf_counter() - wall_start
    first_write = next((i for i, size in enumerate(sizes) if size), 0)
    mb = np.array(sizes[first_write:] or [0], dtype=float) / 2**20  # from the first write on
    if os.environ.get("WAL_BENCH_TRACE"):
        print(" ".join(f"{x:.1f}" for x in mb))
    cuts = int(np.sum(np.diff(mb) < -0.5)) if len(mb) > 1 else 0
    print(f"WAL under writes: {wrote_s:.1f} s of writes, {args.concurrency} closed-loop participants, "
          f"{sessions} sessions + {labels} label writes committed ({labels / wrote_s:.0f} labels/s)")
    print(f"  -wal size: max {mb.max():.1f} MB, median {np.median(mb):.1f} MB, p99 {np.percentile(mb, 99):.1f} MB "
          f"over {len(mb)} samples (every 100 ms); cut back {cuts} times; bound WAL_BOUND_MB={args.wal_bound_mb}; "
          f"{after_pause / 2**20:.1f} MB 1 s after the writes stopped")
    print(f"  database at the end: {db_bytes / 2**20:.1f} MB; whole command wall time {wall:.1f} s; "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(f"  versions: python {platform.python_version()}, sqlite {sqlite3.sqlite_version}, "
          f"uvicorn {version('uvicorn')}; seed {args.seed}")
    # the promise: the bound plus what is written between two checkpoints (0.25 s)
    return 0 if mb.max() <= 2 * args.wal_bound_mb else 1


def main(argv: list[str] | None = None) -> int:
    return run(parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
