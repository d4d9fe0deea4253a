"""The admin dashboard with ``--sessions`` (default 100,000) sessions in the database, and what it
does to participants' label latency.

A SQLite database in a temp DATA_DIR is filled directly (plain SQL, seeded) with
completed sessions of the default study, each with every label and its event. Then one
server process (`clear-study serve`, placeholder videos) starts on it and:

1. the server's start is timed (it reads the crowd's labels once, app.services.crowd_quality),
   then GET /admin: the first request and ``--repeats`` more (each reads only the label
   events and participants written since, and participants by status at most every 5 s; a
   page is reused for 2 s), each variant once (``VARIANTS``: filters, pages, debug
   participants, none of them reused), and how long the background agreement bootstrap
   takes to reach the page;
2. ``--concurrency`` paced participants (the bench/server.py crowd, offering
   ``--offered`` labels/s) run twice: alone, and with one admin reloading the
   dashboard every ``--reload-every`` seconds (0: in a loop, never pausing). Label PUT
   p50/p99 of both.

    .venv/bin/python -m bench.dashboard
    .venv/bin/python -m bench.dashboard --sessions 10000 --concurrency 50 --repeats 5

(from the repository's root, as a module: it uses bench/server.py's crowd)
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import random
import sqlite3
import tempfile
import threading
import time
from importlib.metadata import version
from pathlib import Path


import httpx
import numpy as np

from app.core.db import session_factory, upgrade_to_head, make_engine
from app.services.study import record_study
from bench.server import measure_crowd, prepare
from pipeline.study import load_study
from app.live_server import ONE_ADDRESS_CROWD, LiveServer

ADMIN_TOKEN = "dashboard-bench-admin-token-0123"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sessions", type=int, default=100_000, help="completed sessions put in the database")
    parser.add_argument("--repeats", type=int, default=20, help="dashboard requests timed after the first")
    parser.add_argument("--concurrency", type=int, default=200, help="paced participants (default 200)")
    parser.add_argument("--offered", type=float, default=1000.0, help="labels/s they offer together (default 1000)")
    parser.add_argument("--rounds", type=int, default=1, help="sessions per participant slot (default 1)")
    parser.add_argument("--reload-every", type=float, default=1.0,
                        help="seconds between the admin's reloads during the crowd (0: in a loop; default 1)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if min(args.sessions, args.repeats, args.concurrency, args.rounds) < 1 or args.offered <= 0:
        parser.error("every count must be at least 1 and --offered positive")
    return args


def fill(db_path: Path, n_sessions: int, seed: int) -> float:
    """``n_sessions`` completed sessions with every label and event; returns the seconds it took."""
    started = time.perf_counter()
    url = f"sqlite:///{db_path}"
    upgrade_to_head(url)
    study = load_study()
    engine = make_engine(url)
    with session_factory(engine)() as db:
        record_study(db, study)
    engine.dispose()
    actions = study.shown_actions()
    rng = random.Random(seed)
    created, completed = "2026-12-01 12:00:00.000000", "2026-12-01 12:06:30.000000"
    with sqlite3.connect(db_path) as conn:
        conn.execute("PRAGMA synchronous=OFF")
        participants, labels, events = [], [], []
        for i in range(1, n_sessions + 1):
            person = hashlib.sha256(f"{seed}-{i}".encode()).hexdigest()
            participants.append((i, study.id, study.digest(), person[:32], "mturk", person, "0-1-2-3", "completed",
                                 json.dumps({"worker_id": f"W{i}"}), "CODE", created, completed, 1, 1, "completed"))
            # 4 % speed through, 3 % give one answer to everything, 2 % fail a catch move; the rest vary
            kind = rng.random()
            for a in actions:
                label = "good" if rng.random() < 0.6 else "bad"
                if kind < 0.03:
                    label = "good"
                elif a.role == "catch":
                    label = a.expected_label if kind > 0.05 else ("bad" if a.expected_label == "good" else "good")
                ms = rng.randrange(40, 140) if 0.05 < kind < 0.09 else int(rng.lognormvariate(7.0, 0.6))
                labels.append((i, a.clip, a.step, label, ms, 1, created, created))
                events.append((i, a.clip, a.step, label, ms, 1, created))
        conn.executemany("INSERT INTO participants (id, study_id, study_digest, pseudonym, platform, token_hash, "
                         "clip_order, status, raw_ids, completion_code, created_at, completed_at, "
                         "comprehension_attempts, comprehension_passed, outcome) "
                         "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", participants)
        conn.executemany("INSERT INTO labels (participant_id, clip, step, label, response_ms, revision, created_at, "
                         "updated_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?)", labels)
        conn.executemany("INSERT INTO label_events (participant_id, clip, step, label, response_ms, revision, "
                         "created_at) VALUES (?, ?, ?, ?, ?, ?, ?)", events)
    return time.perf_counter() - started


def recount(db_path: Path) -> float:
    """Migration 0003 again (down, up), so that it counts the rows ``fill`` wrote behind the server's back,
    as it does once for a database that had labels before it; returns the seconds of the upgrade."""
    from alembic import command

    from app.core.db import alembic_config

    config = alembic_config(f"sqlite:///{db_path}")
    command.downgrade(config, "0003-1")  # to just below 0003
    started = time.perf_counter()
    command.upgrade(config, "head")
    return time.perf_counter() - started


#: the dashboard's other variants, each timed once after the plain page (every one is computed, none reused)
VARIANTS = ("/admin?refresh=0", "/admin?flag=any", "/admin?flag=excluded&page=3", "/admin?include_debug=true",
            "/admin?page=2&refresh=0")


def time_dashboard(url: str, repeats: int) -> tuple[float, list[float], dict[str, float], float | None]:
    """(first request ms, the next ``repeats`` in ms, variant -> ms, seconds until the background
    agreement shows on the page, or None if it did not within 120 s)."""
    with httpx.Client(base_url=url, timeout=120, headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}) as http:
        started = time.perf_counter()
        times = []
        for _ in range(repeats + 1):
            t0 = time.perf_counter()
            response = http.get("/admin")
            times.append(1000 * (time.perf_counter() - t0))
            assert response.status_code == 200, response.status_code
        variants = {}
        for path in VARIANTS:
            t0 = time.perf_counter()
            assert http.get(path).status_code == 200
            variants[path] = 1000 * (time.perf_counter() - t0)
        alpha_s = None
        while time.perf_counter() - started < 120:
            if "Krippendorff's α (nominal" in http.get("/admin?refresh=0").text:
                alpha_s = time.perf_counter() - started
                break
            time.sleep(0.5)
    return times[0], times[1:], variants, alpha_s


def reload_dashboard(url: str, every_s: float, stop: threading.Event, times: list[float]) -> None:
    with httpx.Client(base_url=url, timeout=120, headers={"Authorization": f"Bearer {ADMIN_TOKEN}"}) as http:
        while not stop.is_set():
            t0 = time.perf_counter()
            http.get("/admin")
            times.append(1000 * (time.perf_counter() - t0))
            stop.wait(max(0.0, every_s - (time.perf_counter() - t0)))


def run(args: argparse.Namespace) -> int:
    wall_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="clear-study-dashboard-bench-") as tmp:
        tmp_dir = Path(tmp)
        prepare(tmp_dir / "data")
        db_path = tmp_dir / "data" / "clear_study.sqlite"
        fill_s = fill(db_path, args.sessions, args.seed)
        migrate_s = recount(db_path)
        env = {"DATA_DIR": str(tmp_dir / "data"), "DATABASE_URL": f"sqlite:///{db_path}", "ADMIN_TOKEN": ADMIN_TOKEN,
               "ENVIRONMENT": "development", **ONE_ADDRESS_CROWD}
        start_at = time.perf_counter()
        with LiveServer(tmp_dir / "server.log", env) as server:
            start_s = time.perf_counter() - start_at
            first_ms, warm_ms, variants, alpha_s = time_dashboard(server.url, args.repeats)
            pause_s = args.concurrency / args.offered
            alone = measure_crowd(server, args.concurrency, args.rounds, args.seed, 2, pause_s)
            stop, reload_ms = threading.Event(), []
            poller = threading.Thread(target=reload_dashboard, args=(server.url, args.reload_every, stop, reload_ms), daemon=True)
            poller.start()
            with_admin = measure_crowd(server, args.concurrency, args.rounds, args.seed + 1, 2, pause_s)
            stop.set()
            poller.join(timeout=120)
    wall = time.perf_counter() - wall_start
    print(f"# bench/dashboard.py  python {platform.python_version()}  sqlite {sqlite3.sqlite_version}  "
          f"fastapi {version('fastapi')}  seed {args.seed}")
    n_shown = len(load_study().shown_actions())
    print(f"database: {args.sessions} completed sessions, {args.sessions * n_shown} labels + events (filled in "
          f"{fill_s:.1f} s; migration 0003 counted them once in {migrate_s:.1f} s)")
    print(f"server start to first answer {start_s:.1f} s (includes the dashboard's one full read of the crowd)")
    print(f"GET /admin: first {first_ms:.0f} ms; next {args.repeats}: "
          f"p50 {np.percentile(warm_ms, 50):.0f} ms, max {max(warm_ms):.0f} ms")
    print("  variants (computed, not reused): " + ", ".join(f"{path} {ms:.0f} ms" for path, ms in variants.items()))
    print("  Krippendorff's alpha (background bootstrap) on the page after "
          + (f"{alpha_s:.1f} s" if alpha_s is not None else "more than 120 s"))
    reloads = f"every {args.reload_every:g} s" if args.reload_every else "in a loop"
    for name, f in (("participants alone", alone), (f"with the dashboard reloaded {reloads}", with_admin)):
        print(f"{name:<40} {f['concurrency']} paced participants offering {args.offered:.0f} labels/s: "
              f"{f['labels_per_s']:.0f} labels/s, label PUT p50 {f['p50_ms']:.1f} ms, p99 {f['p99_ms']:.1f} ms "
              f"(steady p99 {f['steady_p99_ms']:.1f} ms), errors {f['errors']}")
    if reload_ms:
        print(f"  dashboard meanwhile: {len(reload_ms)} requests, p50 {np.percentile(reload_ms, 50):.0f} ms, "
              f"max {max(reload_ms):.0f} ms")
    print(f"whole command wall time {wall:.0f} s; load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run(parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
