"""Study-server speed: labels/s and label-PUT latency at 50 and 200 concurrent participants,
and the cold render time of the study's four clips.

One server process (`clear-study serve`, SQLite in a temp DATA_DIR, placeholder
videos) on loopback; simulated participants (tests/participants.py, the requests
the page makes) each take a complete session over one pooled httpx.AsyncClient.

    .venv/bin/python bench/server.py                    # 50 and 200 concurrent, then the cold render
    .venv/bin/python bench/server.py --concurrency 200 --rounds 3 --no-render
"""

from __future__ import annotations

import argparse
import asyncio
import platform
import secrets
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from importlib.metadata import version
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the shared helpers in tests/

import numpy as np  # noqa: E402

from tests.live_server import LiveServer  # noqa: E402
from tests.participants import run_crowd  # noqa: E402


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--concurrency", type=int, nargs="+", default=[50, 200],
                        help="concurrent participants per run (default 50 200)")
    parser.add_argument("--rounds", type=int, default=2,
                        help="sessions per concurrent participant slot (default 2)")
    parser.add_argument("--synchronous", choices=["NORMAL", "FULL"], default="NORMAL",
                        help="SQLite synchronous setting of the server (default NORMAL)")
    parser.add_argument("--client-processes", type=int, default=2,
                        help="processes the simulated participants are split over (default 2)")
    parser.add_argument("--no-render", action="store_true", help="skip the cold render timing")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if min(args.concurrency) < 1 or args.rounds < 1 or args.client_processes < 1:
        parser.error("--concurrency, --rounds and --client-processes must be at least 1")
    return args


def prepare(data_dir: Path) -> None:
    """Placeholder clips so the server starts without rendering."""
    from app.media import write_placeholder_media
    from pipeline.study import load_study

    write_placeholder_media(load_study(), data_dir / "media")


def client_share(base_url: str, concurrency: int, sessions: int, seed: int, prefix: str) -> dict:
    """One client process: ``sessions`` sessions, ``concurrency`` at a time, over one AsyncClient."""
    started = time.time()
    runs = asyncio.run(run_crowd(base_url, sessions, concurrency=concurrency, seed=seed, worker_prefix=prefix))
    return {
        "started": started,
        "finished": time.time(),
        "puts_ms": [ms for r in runs for ms in r.latencies_ms.get("label", [])],
        "labels": sum(len(r.acknowledged) for r in runs),
        "sessions": len(runs),
        "completed": sum(r.completed for r in runs),
        "errors": sum(len(r.errors) for r in runs),
        "error_kinds": sorted({e for r in runs for e in r.errors}),
    }


def measure_crowd(base_url: str, concurrency: int, rounds: int, seed: int, client_processes: int) -> dict:
    """``concurrency`` participants at once, split over ``client_processes`` processes.

    The clients run in their own processes because one httpx.AsyncClient costs
    more CPU per request than the server does (measured ~1.5 ms vs ~1.3 ms per label
    PUT on the shared machine), so a single client process would measure itself.
    """
    k = min(client_processes, concurrency)
    shares = [concurrency // k + (i < concurrency % k) for i in range(k)]
    with ProcessPoolExecutor(max_workers=k) as pool:
        futures = [pool.submit(client_share, base_url, share, share * rounds, seed, f"BENCH{concurrency}C{i}P")
                   for i, share in enumerate(shares)]
        parts = [f.result() for f in futures]
    seconds = max(p["finished"] for p in parts) - min(p["started"] for p in parts)
    puts = [ms for p in parts for ms in p["puts_ms"]]
    labels = sum(p["labels"] for p in parts)
    return {
        "concurrency": concurrency,
        "sessions": sum(p["sessions"] for p in parts),
        "completed": sum(p["completed"] for p in parts),
        "labels": labels,
        "seconds": seconds,
        "labels_per_s": labels / seconds,
        "p50_ms": float(np.percentile(puts, 50)) if puts else float("nan"),
        "p99_ms": float(np.percentile(puts, 99)) if puts else float("nan"),
        "errors": sum(p["errors"] for p in parts),
        "error_kinds": sorted({e for p in parts for e in p["error_kinds"]}),
    }


def cold_render_seconds(tmp_dir: Path) -> float | str:
    """Seconds to render the four clips into an empty directory (default 640x480, 30 fps)."""
    try:
        from app.rendering import ensure_rendered
    except ImportError as e:
        return f"rendering not available ({e})"
    from pipeline.study import load_study

    started = time.perf_counter()
    ensure_rendered(load_study(), tmp_dir / "cold-render", progress=False)
    return time.perf_counter() - started


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    print(f"# bench/server.py  python {platform.python_version()}  fastapi {version('fastapi')}  "
          f"uvicorn {version('uvicorn')}  sqlalchemy {version('sqlalchemy')}  sqlite synchronous={args.synchronous}  "
          f"client processes {args.client_processes}  rounds {args.rounds}")
    with tempfile.TemporaryDirectory(prefix="clear-study-bench-") as tmp:
        tmp_dir = Path(tmp)
        prepare(tmp_dir / "data")
        env = {"DATA_DIR": str(tmp_dir / "data"), "ADMIN_TOKEN": secrets.token_urlsafe(24),
               "ENVIRONMENT": "development", "SQLITE_SYNCHRONOUS": args.synchronous}
        for name in ("DATABASE_URL", "MEDIA_DIR", "STUDY_FILE"):
            env[name] = ""
        with LiveServer(tmp_dir / "server.log", env) as server:
            print("concurrency  sessions  labels  labels/s  label PUT p50 ms  p99 ms  errors")
            for concurrency in args.concurrency:
                f = measure_crowd(server.url, concurrency, args.rounds, args.seed, args.client_processes)
                print(f"{f['concurrency']:>11}  {f['sessions']:>8}  {f['labels']:>6}  {f['labels_per_s']:>8.0f}  "
                      f"{f['p50_ms']:>16.1f}  {f['p99_ms']:>6.1f}  {f['errors']:>6}", flush=True)
                if f["error_kinds"]:
                    print(f"             errors: {'; '.join(f['error_kinds'][:5])}", flush=True)
        if not args.no_render:
            cold = cold_render_seconds(tmp_dir)
            print(f"cold render of the four clips (640x480, 30 fps): "
                  f"{cold:.1f} s" if isinstance(cold, float) else f"cold render: {cold}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
