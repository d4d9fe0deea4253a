"""Load benchmark: N simulated participants take complete sessions; no acknowledged label may be lost.

Each participant makes the requests the study page makes (GET /api/study, POST
/api/sessions, PUT /api/labels/{clip}/{step} for all 15 actions (the paper's 12, a
practice and two catch moves), POST /api/complete) on loopback, each over its own keep-alive HTTP/1.1 connection
(app/crowd_client.py's asyncio ``KeepAliveClient``; ``--client httpx`` uses pooled
``httpx.AsyncClient``s, which cost more CPU than the server), at most
``--concurrency`` at a time. The script prints labels/s, p50/p99 latency per
request kind and the errors, then reads the database directly and checks that
every label the server acknowledged is stored, exactly once. Exit code 1 if not.

    # the default: 500 participants, one server process on SQLite
    .venv/bin/python bench/load.py
    # several uvicorn workers on a throwaway PostgreSQL server (fsync on)
    .venv/bin/python bench/load.py --database-url postgres --workers 2
    # a server that is already running (loopback only) and its database
    .venv/bin/python bench/load.py --url http://127.0.0.1:8000 --database-url sqlite:///data/clear_study.sqlite
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import platform
import secrets
import sys
import tempfile
import time
from importlib.metadata import version
from pathlib import Path
from urllib.parse import urlsplit


import numpy as np

from app.live_server import ONE_ADDRESS_CROWD, LiveServer
from app.crowd_client import SessionRun, run_crowd, verify_acknowledged
from app.throwaway_postgres import ThrowawayPostgres

OPERATIONS = ("study", "session", "label", "complete")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participants", type=int, default=500, help="sessions to run (default 500)")
    parser.add_argument("--concurrency", type=int, default=100, help="participants at a time (default 100)")
    parser.add_argument("--url", help="base URL of a running server on 127.0.0.1 (needs --database-url)")
    parser.add_argument("--database-url", help="SQLAlchemy URL of the server's database; 'postgres' starts a "
                        "throwaway PostgreSQL server (default: SQLite in a temp data dir)")
    parser.add_argument("--workers", type=int, default=1, help="uvicorn worker processes of the started server")
    parser.add_argument("--seed", type=int, default=0, help="seed of the simulated answers (default 0)")
    parser.add_argument("--client", choices=["keep-alive", "httpx"], default="keep-alive",
                        help="HTTP client of the simulated participants: app/crowd_client.py's light "
                             "KeepAliveClient (default) or httpx.AsyncClient (costs more CPU than the server)")
    parser.add_argument("--max-seconds", type=float, default=600.0, help="give up after this long (default 600)")
    parser.add_argument("--json", type=Path, help="also write the figures, config and versions to this file")
    args = parser.parse_args(argv)
    if args.participants < 1 or args.concurrency < 1 or args.workers < 1:
        parser.error("--participants, --concurrency and --workers must be at least 1")
    if args.url is not None:
        if urlsplit(args.url).hostname not in ("127.0.0.1", "localhost", "::1"):
            parser.error("--url must be on loopback: load traffic never leaves this machine")
        if args.database_url in (None, "postgres"):
            parser.error("--url needs --database-url of that server's database, to verify the labels")
        if args.workers != 1:
            parser.error("--workers applies only to a server this script starts (no --url)")
    return args


def percentile_ms(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def summarise(runs: list[SessionRun], seconds: float) -> dict:
    """Figures of one run: labels/s over the wall time, latency percentiles per operation, errors."""
    labels = sum(len(r.acknowledged) for r in runs)
    latency = {op: [ms for r in runs for ms in r.latencies_ms.get(op, [])] for op in OPERATIONS}
    return {
        "participants": len(runs),
        "completed": sum(r.completed for r in runs),
        "labels_acknowledged": labels,
        "seconds": seconds,
        "labels_per_s": labels / seconds if seconds else float("nan"),
        "latency_ms": {op: {"n": len(v), "p50": percentile_ms(v, 50), "p99": percentile_ms(v, 99)}
                       for op, v in latency.items()},
        "errors": sum(len(r.errors) for r in runs),
        "first_errors": [e for r in runs for e in r.errors][:5],
    }


def print_table(config: str, figures: dict, verified: dict) -> None:
    print(f"{config}: {figures['participants']} participants, {figures['completed']} completed, "
          f"{figures['labels_acknowledged']} labels in {figures['seconds']:.2f} s")
    print(f"{'request':<10}{'n':>8}{'p50 ms':>10}{'p99 ms':>10}")
    for op, row in figures["latency_ms"].items():
        print(f"{op:<10}{row['n']:>8}{row['p50']:>10.1f}{row['p99']:>10.1f}")
    print(f"labels/s {figures['labels_per_s']:.0f}   errors {figures['errors']}"
          + (f" (first: {'; '.join(figures['first_errors'])})" if figures["errors"] else ""))
    requests = sum(row["n"] for row in figures["latency_ms"].values())
    if figures["server_cpu_s"] is not None and requests:
        # CPU per request does not depend on what else the machine is doing, unlike wall-clock figures.
        print(f"CPU: server {figures['server_cpu_s']:.1f} s ({1000 * figures['server_cpu_s'] / requests:.2f} ms"
              f"/request), client {figures['client_cpu_s']:.1f} s, for {requests} requests")
    print(f"verified: {verified['acknowledged']} acknowledged labels, {verified['missing']} missing, "
          f"{verified['different']} different, {verified['duplicated']} duplicated rows -> "
          f"{'OK' if verified['ok'] else 'FAILED'}")


def prepare_data_dir(data_dir: Path, database_url: str) -> None:
    """Placeholder clips, then one in-process start of the app: it migrates the database, records the
    study and creates the pseudonym key, so N worker processes starting together find all three."""
    from app.core.config import load_settings
    from app.main import create_app
    from app.study_media import write_placeholder_media
    from pipeline.study import load_study

    write_placeholder_media(load_study(), data_dir / "media")
    app = create_app(load_settings(DATA_DIR=data_dir, DATABASE_URL=database_url, ENVIRONMENT="development"))
    app.state.engine.dispose()


def run(args: argparse.Namespace) -> int:
    with contextlib.ExitStack() as stack:  # unwinds: server, then PostgreSQL, then the temp dir
        tmp_dir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="clear-study-load-")))
        database_url, base_url, server = args.database_url, args.url, None
        if args.url is None:
            if database_url == "postgres":
                database_url = stack.enter_context(ThrowawayPostgres(durable=True)).url
            database_url = database_url or f"sqlite:///{tmp_dir / 'data' / 'clear_study.sqlite'}"
            prepare_data_dir(tmp_dir / "data", database_url)
            env = {"DATA_DIR": str(tmp_dir / "data"), "DATABASE_URL": database_url,
                   "ADMIN_TOKEN": secrets.token_urlsafe(24), "ENVIRONMENT": "development", **ONE_ADDRESS_CROWD}
            server = stack.enter_context(LiveServer(tmp_dir / "server.log", env, workers=args.workers))
            base_url = server.url
        server_cpu = server.cpu_seconds() if server is not None else 0.0
        client_cpu, started = time.process_time(), time.perf_counter()
        try:
            runs = asyncio.run(asyncio.wait_for(
                run_crowd(base_url, args.participants, concurrency=args.concurrency, seed=args.seed,
                          keep_alive_client=args.client == "keep-alive"),
                timeout=args.max_seconds))
        except TimeoutError:
            print(f"load: the sessions did not finish within --max-seconds {args.max_seconds:g}", file=sys.stderr)
            return 1
        figures = summarise(runs, time.perf_counter() - started)
        figures["client_cpu_s"] = time.process_time() - client_cpu
        figures["server_cpu_s"] = server.cpu_seconds() - server_cpu if server is not None else None
        if server is not None:
            server.stop()  # every response has been sent: what is in the database now is final
        check = verify_acknowledged(database_url, runs)
    backend = database_url.split(":", 1)[0].split("+", 1)[0]
    config = f"{backend}, {args.workers} worker(s), concurrency {args.concurrency}"
    verified = {"acknowledged": check.acknowledged, "missing": len(check.missing),
                "different": len(check.different), "duplicated": len(check.duplicated), "ok": check.ok}
    print_table(config, figures, verified)
    if args.json is not None:
        record = {"config": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
                  "backend": backend, "figures": figures, "verified": verified,
                  "machine": {"python": platform.python_version(), "platform": platform.platform(),
                              "cpus": os.cpu_count()},
                  "versions": {p: version(p) for p in ("fastapi", "uvicorn", "sqlalchemy", "httpx", "psycopg")}}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(record, indent=2) + "\n")
    return 0 if check.ok and figures["completed"] == figures["participants"] else 1


def main(argv: list[str] | None = None) -> int:
    return run(parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
