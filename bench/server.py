"""Study-server speed: labels/s and label-PUT latency at 50 and 200 concurrent participants,
and the cold render time of the study's four clips.

One server process (`clear-study serve`, SQLite in a temp DATA_DIR, placeholder
videos) on loopback; simulated participants (app/crowd_client.py, the requests
the page makes) each take a complete session, split over client processes.

Two modes for each concurrency:
- paced: each participant waits between an acknowledged label and its next one,
  as a real participant watches the next segment; the pause is chosen so that the
  participants together offer ``--offered`` labels/s (default 1,000). This is the
  figure for the target "1,000 labels/s with p99 <= 50 ms at 200 participants".
- closed loop: every participant sends its next label as soon as the last one is
  acknowledged (no pause): the saturation throughput. Its latency is queueing by
  construction (Little's law: latency ~ concurrency / throughput).

Each figure is given twice: over the whole run ("all": includes the arrival of the crowd,
when every participant creates its session at once, and the tail, when the last ones
finish), and over the steady part ("steady"): from the moment all ``concurrency``
participants are in a session to the moment the first one has no session left, i.e.
while exactly that many participants are active. Labels/s steady = labels acknowledged
in that window / its length; the latency percentiles are of those labels.

Besides labels/s and latency, each row gives the server's CPU time per request
(user + system of the server process / all requests it answered in the run), the
clients' CPU per request, and the 1-minute load average at the end of the run: client
and server share the machine's cores, so these say where the time went.

The default client is app/crowd_client.py's KeepAliveClient (one HTTP/1.1 connection
per participant, the same requests as httpx); ``--client httpx`` uses httpx.AsyncClient.

    .venv/bin/python bench/server.py                    # 50 and 200, paced and closed loop, then the cold render
    .venv/bin/python bench/server.py --concurrency 200 --rounds 3 --no-render
    .venv/bin/python bench/server.py --database postgres --workers 2 --concurrency 200 --modes paced --no-render
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import secrets
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from contextlib import ExitStack
from importlib.metadata import version
from pathlib import Path


import numpy as np

from app.core.stalls import STALL_TRACE_ENV
from pipeline.study import load_study
from app.live_server import ONE_ADDRESS_CROWD, LiveServer
from app.throwaway_postgres import ThrowawayPostgres
from app.crowd_client import run_crowd

#: a label slower than this (ms) misses the target; --trace explains each burst of them
SLOW_MS = 50.0
#: server events shorter than this (ms) are left out of a burst's explanation
EVENT_MIN_MS = 2.0

#: labels per session of the default study (15 for the paper's: 12 analysed, a practice, two catch)
N_ACTIONS = len(load_study().shown_actions())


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
    parser.add_argument("--offered", type=float, default=1000.0,
                        help="labels/s the paced participants offer together (default 1000)")
    parser.add_argument("--client", choices=["keep-alive", "httpx"], default="keep-alive",
                        help="HTTP client of the simulated participants (default keep-alive)")
    parser.add_argument("--modes", nargs="+", choices=["paced", "closed"], default=["paced", "closed"],
                        help="which modes to run (default both)")
    parser.add_argument("--database", choices=["sqlite", "postgres"], default="sqlite",
                        help="sqlite (a file in the temp DATA_DIR) or postgres (a throwaway durable cluster "
                             "on loopback, app/throwaway_postgres.py); default sqlite")
    parser.add_argument("--workers", type=int, default=1,
                        help="server processes (clear-study serve --workers; above 1 needs --database postgres)")
    parser.add_argument("--trace", action="store_true",
                        help="the server records its stalls (app/core/stalls.py); each run then lists its slow "
                             "steady labels (> SLOW_MS) in bursts, with the server events during each burst")
    parser.add_argument("--no-render", action="store_true", help="skip the cold render timing")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if min(args.concurrency) < 1 or args.rounds < 1 or args.client_processes < 1 or args.workers < 1:
        parser.error("--concurrency, --rounds, --client-processes and --workers must be at least 1")
    if args.workers > 1 and args.database != "postgres":
        parser.error("--workers above 1 needs --database postgres")
    return args


def prepare(data_dir: Path) -> None:
    """Placeholder clips so the server starts without rendering."""
    from app.study_media import write_placeholder_media

    write_placeholder_media(load_study(), data_dir / "media")


def client_share(base_url: str, concurrency: int, sessions: int, seed: int, prefix: str, pause_s: float,
                 keep_alive: bool, arrival_s: float) -> dict:
    """One client process: ``sessions`` sessions, ``concurrency`` at a time."""
    started, cpu_started = time.time(), time.process_time()
    runs = asyncio.run(run_crowd(base_url, sessions, concurrency=concurrency, seed=seed, worker_prefix=prefix,
                                 pause_s=pause_s, keep_alive_client=keep_alive, arrival_s=arrival_s))
    return {
        "started": started,
        "finished": time.time(),
        "cpu_s": time.process_time() - cpu_started,
        "requests": sum(len(ms) for r in runs for ms in r.latencies_ms.values()) + sum(len(r.errors) for r in runs),
        "puts_ms": [ms for r in runs for ms in r.latencies_ms.get("label", [])],
        "other_ms": {op: [ms for r in runs for ms in r.latencies_ms.get(op, [])]
                     for op in sorted({op for r in runs for op in r.latencies_ms} - {"label"})},
        "acks_at": [t for r in runs for t in r.label_acks_at],
        "full_window": full_concurrency_window(runs, concurrency),
        "labels": sum(len(r.acknowledged) for r in runs),
        "sessions": len(runs),
        "completed": sum(r.completed for r in runs),
        "errors": sum(len(r.errors) for r in runs),
        "error_kinds": sorted({e for r in runs for e in r.errors}),
    }


def full_concurrency_window(runs, concurrency: int) -> tuple[float, float]:
    """(first, last) wall-clock time at which ``concurrency`` sessions were running at once.

    A participant slot starts its next session right after the last one ends, so the count
    dips for microseconds between sessions; those dips are inside the window.
    """
    edges = sorted([(r.started_at, 1) for r in runs] + [(r.finished_at, -1) for r in runs])
    running, first, last = 0, None, None
    for t, step in edges:
        if running == concurrency and step == -1:
            last = t
        running += step
        if running == concurrency and first is None:
            first = t
    return (first, last) if first is not None and last is not None else (float("nan"), float("nan"))


def postgres_cpu_seconds(data_dir: Path) -> float:
    """User + system CPU time of a PostgreSQL server: its postmaster, the backends it has reaped, the live ones.

    The postmaster's pid is the first line of ``postmaster.pid``; its children are the
    backends (one per connection) and the background processes.
    """
    master = int((data_dir / "postmaster.pid").read_text().split()[0])
    total = 0
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            pid = int(stat.parent.name)
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError, ValueError):
            continue  # the process ended while we looked
        # fields[0] is field 3 of proc(5): ppid is field 4, utime/stime 14/15, cutime/cstime 16/17
        if pid == master:
            total += sum(int(x) for x in fields[11:15])
        elif int(fields[1]) == master:
            total += int(fields[11]) + int(fields[12])
    return total / os.sysconf("SC_CLK_TCK")


def measure_crowd(server: LiveServer, concurrency: int, rounds: int, seed: int, client_processes: int,
                  pause_s: float = 0.0, keep_alive: bool = True, database_cpu=None) -> dict:
    """``concurrency`` participants at once, split over ``client_processes`` processes.

    The clients run in their own processes, apart from the server's: even the
    KeepAliveClient costs 0.1-0.3 ms CPU per request (httpx.AsyncClient ~2.6 ms, more
    than the server's ~1 ms), and the benchmark must not measure its own client.
    ``database_cpu`` (PostgreSQL: seconds of CPU its server has used so far) adds its CPU per request.
    """
    k = min(client_processes, concurrency)
    shares = [concurrency // k + (i < concurrency % k) for i in range(k)]
    with ProcessPoolExecutor(max_workers=k) as pool:
        tag = f"BENCH{concurrency}{'P' if pause_s else 'C'}"
        pool.submit(time.sleep, 0).result()  # start the worker processes before the clock and CPU meter
        server_cpu_started = server.cpu_seconds()
        database_cpu_started = database_cpu() if database_cpu else 0.0
        # paced participants arrive over one session length (see run_crowd's arrival_s)
        arrival_s = pause_s * N_ACTIONS
        futures = [pool.submit(client_share, server.url, share, share * rounds, seed + i, f"{tag}{i}P", pause_s,
                               keep_alive, arrival_s) for i, share in enumerate(shares)]
        parts = [f.result() for f in futures]
        server_cpu = server.cpu_seconds() - server_cpu_started
        database_cpu_s = database_cpu() - database_cpu_started if database_cpu else float("nan")
    seconds = max(p["finished"] for p in parts) - min(p["started"] for p in parts)
    puts = [ms for p in parts for ms in p["puts_ms"]]
    labels = sum(p["labels"] for p in parts)
    # steady: while every process had all its participants in a session
    window_start = max(p["full_window"][0] for p in parts)
    window_end = min(p["full_window"][1] for p in parts)
    steady = [ms for p in parts for ms, t in zip(p["puts_ms"], p["acks_at"]) if window_start <= t <= window_end]
    window_s = window_end - window_start
    return {
        "concurrency": concurrency,
        "sessions": sum(p["sessions"] for p in parts),
        "completed": sum(p["completed"] for p in parts),
        "labels": labels,
        "seconds": seconds,
        "labels_per_s": labels / seconds,
        "p50_ms": float(np.percentile(puts, 50)) if puts else float("nan"),
        "p99_ms": float(np.percentile(puts, 99)) if puts else float("nan"),
        "steady_s": window_s,
        "steady_labels_per_s": len(steady) / window_s if window_s > 0 else float("nan"),
        "steady_p50_ms": float(np.percentile(steady, 50)) if steady else float("nan"),
        "steady_p99_ms": float(np.percentile(steady, 99)) if steady else float("nan"),
        "steady_p999_ms": float(np.percentile(steady, 99.9)) if steady else float("nan"),
        "steady_max_ms": max(steady, default=float("nan")),
        "steady_slow": sorted((t - ms / 1000.0, t) for p in parts for ms, t in zip(p["puts_ms"], p["acks_at"])
                              if window_start <= t <= window_end and ms > SLOW_MS),
        "window": (window_start, window_end),
        "requests": sum(p["requests"] for p in parts),
        "server_cpu_ms": 1000.0 * server_cpu / max(sum(p["requests"] for p in parts), 1),
        "client_cpu_ms": 1000.0 * sum(p["cpu_s"] for p in parts) / max(sum(p["requests"] for p in parts), 1),
        "database_cpu_ms": 1000.0 * database_cpu_s / max(sum(p["requests"] for p in parts), 1),
        "other_ms": {op: [ms for p in parts for ms in p["other_ms"].get(op, [])]
                     for op in sorted({op for p in parts for op in p["other_ms"]})},
        "load_average": os.getloadavg()[0],
        "errors": sum(p["errors"] for p in parts),
        "error_kinds": sorted({e for p in parts for e in p["error_kinds"]}),
    }


def slow_bursts(slow: list[tuple[float, float]]) -> list[tuple[float, float, int]]:
    """(start, end, labels) of each burst: slow labels' request intervals (sent, acknowledged; s) that overlap."""
    bursts: list[list] = []
    for sent, acked in slow:
        if bursts and sent <= bursts[-1][1]:
            bursts[-1][1] = max(bursts[-1][1], acked)
            bursts[-1][2] += 1
        else:
            bursts.append([sent, acked, 1])
    return [tuple(b) for b in bursts]


def read_trace(path: Path) -> list[dict]:
    """The server's stall events (app/core/stalls.py), oldest first; [] without a trace file."""
    if not path.exists():
        return []
    return sorted((json.loads(line) for line in path.read_text().splitlines() if line.strip()),
                  key=lambda e: e["at"])


def print_stalls(f: dict, events: list[dict]) -> None:
    """Each burst of slow steady labels, with the server events (>= EVENT_MIN_MS) that overlap it.

    Times are seconds since the steady window began; an event is ``kind[details] duration``.
    """
    start, end = f["window"]
    events = [e for e in events if start - 1.0 <= e["at"] <= end]
    for kind in sorted({e["kind"] for e in events}):
        ms = [e["ms"] for e in events if e["kind"] == kind]
        print(f"             trace {kind}: {len(ms)} events in the steady window, total {sum(ms):.0f} ms, "
              f"max {max(ms):.1f} ms", flush=True)
    for b_start, b_end, n in slow_bursts(f["steady_slow"]):
        during = [e for e in events if e["ms"] >= EVENT_MIN_MS and e["at"] <= b_end
                  and e["at"] + e["ms"] / 1000.0 >= b_start]
        shown = "; ".join(f"{e['at'] - start:+.3f} {e['kind']}{_details(e)} {e['ms']:.1f} ms" for e in during[:8])
        print(f"             slow burst {b_start - start:6.3f}-{b_end - start:6.3f} s: {n} labels > {SLOW_MS:.0f} ms"
              f" | {shown or 'no server event'}", flush=True)


def _details(event: dict) -> str:
    details = ",".join(f"{k}={v}" for k, v in event.items() if k not in ("kind", "at", "ms"))
    return f"[{details}]" if details else ""


def cold_render_seconds(tmp_dir: Path) -> float | str:
    """Seconds to render the four clips into an empty directory (default 640x480, 30 fps)."""
    try:
        from app.rendering import ensure_rendered
    except ImportError as e:
        return f"rendering not available ({e})"

    started = time.perf_counter()
    ensure_rendered(load_study(), tmp_dir / "cold-render", progress=False)
    return time.perf_counter() - started


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    print(f"# bench/server.py  python {platform.python_version()}  fastapi {version('fastapi')}  "
          f"uvicorn {version('uvicorn')}  sqlalchemy {version('sqlalchemy')}  sqlite synchronous={args.synchronous}  "
          f"client {args.client} x {args.client_processes} processes  rounds {args.rounds}  "
          f"database {args.database}  workers {args.workers}")
    with tempfile.TemporaryDirectory(prefix="clear-study-bench-") as tmp, ExitStack() as stack:
        tmp_dir = Path(tmp)
        prepare(tmp_dir / "data")
        env = {"DATA_DIR": str(tmp_dir / "data"), "ADMIN_TOKEN": secrets.token_urlsafe(24),
               "ENVIRONMENT": "development", "SQLITE_SYNCHRONOUS": args.synchronous, **ONE_ADDRESS_CROWD}
        for name in ("DATABASE_URL", "MEDIA_DIR", "STUDY_FILE"):
            env[name] = ""
        trace_path = tmp_dir / "stalls.jsonl"
        if args.trace:
            env[STALL_TRACE_ENV] = str(trace_path)
        database_cpu = None
        if args.database == "postgres":
            postgres = stack.enter_context(ThrowawayPostgres(durable=True))
            env["DATABASE_URL"] = postgres.url
            database_cpu = lambda: postgres_cpu_seconds(postgres.root / "data")  # noqa: E731 - or None, read per measurement
        with LiveServer(tmp_dir / "server.log", env, workers=args.workers) as server:
            print("                                          |        all run        |          steady           |"
                  "        |  CPU ms/request  |")
            print("mode          concurrency sessions labels | labels/s  p50 ms  p99 ms |   s  labels/s p50 ms p99 ms |"
                  " errors | server  clients | load avg")
            for concurrency in args.concurrency:
                pauses = {"paced": concurrency / args.offered, "closed": 0.0}
                for pause_s in (pauses[mode] for mode in args.modes):
                    mode = f"paced {pause_s * 1000:.0f} ms" if pause_s else "closed loop"
                    f = measure_crowd(server, concurrency, args.rounds, args.seed, args.client_processes, pause_s,
                                      keep_alive=args.client == "keep-alive", database_cpu=database_cpu)
                    print(f"{mode:<13} {f['concurrency']:>11} {f['sessions']:>8} {f['labels']:>6} | "
                          f"{f['labels_per_s']:>8.0f} {f['p50_ms']:>7.1f} {f['p99_ms']:>7.1f} | "
                          f"{f['steady_s']:>3.0f} {f['steady_labels_per_s']:>9.0f} {f['steady_p50_ms']:>6.1f} "
                          f"{f['steady_p99_ms']:>6.1f} | {f['errors']:>6} | {f['server_cpu_ms']:>6.2f} "
                          f"{f['client_cpu_ms']:>8.2f} | {f['load_average']:>8.1f}", flush=True)
                    others = "  ".join(f"{op} {np.percentile(ms, 50):.1f}/{np.percentile(ms, 99):.1f}"
                                       for op, ms in f["other_ms"].items() if ms)
                    database = ("" if database_cpu is None
                                else f"  PostgreSQL CPU {f['database_cpu_ms']:.2f} ms/request;")
                    print(f"             {database}  other requests p50/p99 ms (all run): {others}", flush=True)
                    print(f"             steady tail: p99.9 {f['steady_p999_ms']:.1f} ms, "
                          f"max {f['steady_max_ms']:.1f} ms, {len(f['steady_slow'])} labels > {SLOW_MS:.0f} ms in "
                          f"{len(slow_bursts(f['steady_slow']))} bursts", flush=True)
                    if args.trace:
                        print_stalls(f, read_trace(trace_path))
                    if f["error_kinds"]:
                        print(f"             errors: {'; '.join(f['error_kinds'][:5])}", flush=True)
        if not args.no_render:
            cold = cold_render_seconds(tmp_dir)
            print(f"cold render of the four clips (640x480, 30 fps): "
                  f"{cold:.1f} s" if isinstance(cold, float) else f"cold render: {cold}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
