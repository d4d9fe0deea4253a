"""Kill -9 the real server in the middle of a load, restart it on the same database, lose nothing.
And the real server's own log output never holds a token or a raw platform ID.

Simulated participants (app/crowd_client.py) take sessions concurrently against
``clear-study serve`` in a subprocess (placeholder clips; SQLite in a temp DATA_DIR
with one process, or a fresh PostgreSQL database with ``--workers 2``). Once a good
share of the labels is in, the server's process group gets
SIGKILL: no shutdown code runs. The clients keep retrying with backoff while the
server is restarted on the same port and database. Afterwards every label that
got a 2xx is stored with its value, no participant x clip x step row exists
twice, SQLite's integrity check passes and every participant has completed.
With two workers on PostgreSQL the kill takes the master and both workers at once.
"""

from __future__ import annotations

import asyncio
import time

import httpx
import sqlalchemy as sa

from app.study_media import write_placeholder_media
from pipeline.study import load_study
from app.live_server import LiveServer
from app.crowd_client import run_crowd, verify_acknowledged

PARTICIPANTS = 40
CONCURRENCY = 20
KILL_AFTER_LABELS = 120  # of 40 x 12 = 480: the kill lands in the middle of the load
RETRY_SECONDS = 90.0
ADMIN_TOKEN = "e2e-admin-token-0123456789"


def count_labels(database_url: str) -> int:
    """Committed label rows, read by a connection of their own (SQLite WAL: never blocks the server)."""
    engine = sa.create_engine(database_url, poolclass=sa.pool.NullPool)
    try:
        with engine.connect() as conn:
            return conn.execute(sa.text("SELECT count(*) FROM labels")).scalar()
    except sa.exc.DBAPIError:  # not migrated yet
        return 0
    finally:
        engine.dispose()


async def kill_and_restart(server: LiveServer, database_url: str, deadline: float) -> int:
    """Wait for KILL_AFTER_LABELS committed labels, SIGKILL the server, start it again; labels at the kill."""
    while await asyncio.to_thread(count_labels, database_url) < KILL_AFTER_LABELS:
        if time.monotonic() > deadline:
            raise AssertionError("the load never reached the kill point")
        await asyncio.sleep(0.02)
    server.kill()
    at_kill = count_labels(database_url)
    await asyncio.sleep(0.5)  # clients now see refused connections and back off
    await asyncio.to_thread(server.start)
    return at_kill


def live_server(tmp_path, database_url: str | None = None, workers: int = 1) -> tuple[LiveServer, str]:
    """``clear-study serve`` on placeholder clips, by default SQLite in ``tmp_path``; (server, database URL)."""
    data_dir = tmp_path / "data"
    write_placeholder_media(load_study(), data_dir / "media")
    database_url = database_url or f"sqlite:///{data_dir / 'clear_study.sqlite'}"
    server = LiveServer(tmp_path / "server.log", {
        "DATA_DIR": str(data_dir), "ADMIN_TOKEN": ADMIN_TOKEN, "ENVIRONMENT": "development",
        "DATABASE_URL": database_url,
    }, workers=workers)
    return server.start(), database_url


def test_sigkill_mid_load_loses_no_acknowledged_label(tmp_path, database_url):
    """On SQLite with one process, and on PostgreSQL with two workers (``serve --workers 2``)."""
    workers = 2 if database_url.startswith("postgresql") else 1
    server, database_url = live_server(tmp_path, database_url, workers)
    try:
        async def scenario():
            deadline = time.monotonic() + RETRY_SECONDS
            crowd = asyncio.create_task(run_crowd(server.url, PARTICIPANTS, concurrency=CONCURRENCY, seed=7,
                                                  retry_until=deadline, timeout_s=10.0, worker_prefix="CRASH"))
            at_kill = await kill_and_restart(server, database_url, deadline)
            return await crowd, at_kill

        runs, labels_at_kill = asyncio.run(scenario())
    finally:
        server.stop()

    per_session = len(load_study().shown_actions())  # 15: the paper's 12, a practice and two catch moves
    assert KILL_AFTER_LABELS <= labels_at_kill < PARTICIPANTS * per_session, "the kill did not land mid-load"
    assert any(run.errors for run in runs), "no client saw the crash"
    assert [r.worker_id for r in runs if not r.completed] == []
    check = verify_acknowledged(database_url, runs)
    assert check.acknowledged > labels_at_kill
    assert (check.missing, check.different, check.duplicated) == ([], [], [])
    engine = sa.create_engine(database_url)
    try:
        with engine.connect() as conn:
            if engine.dialect.name == "sqlite":
                assert [tuple(r) for r in conn.execute(sa.text("PRAGMA integrity_check"))] == [("ok",)]
            assert conn.execute(sa.text("SELECT count(*) FROM labels")).scalar() == PARTICIPANTS * per_session
            assert conn.execute(sa.text("SELECT count(*) FROM participants")).scalar() == PARTICIPANTS
    finally:
        engine.dispose()


def test_the_server_log_holds_no_token_or_raw_platform_id(tmp_path):
    """A whole MTurk-style HIT (entry URL with IDs, session, labels, completion) plus an admin login."""
    server, _ = live_server(tmp_path)
    worker, assignment = "AWORKERRAW4242", "ASSIGNRAW4343"
    try:
        with httpx.Client(base_url=server.url, timeout=10) as http:
            entry = http.get("/study", params={"assignmentId": assignment, "hitId": "HITRAW", "workerId": worker,
                                               "turkSubmitTo": "https://workersandbox.mturk.com"})
            assert entry.status_code == 200
            session = http.post("/api/sessions", json={
                "platform": "mturk", "worker_id": worker, "assignment_id": assignment, "hit_id": "HITRAW",
                "turk_submit_to": "https://workersandbox.mturk.com", "consent": True}).json()
            token = {"X-Session-Token": session["token"]}
            for action in load_study().shown_actions():
                assert http.put(f"/api/labels/{action.clip}/{action.step}", json={"label": "good", "response_ms": 9},
                                headers=token).status_code == 200
            code = http.post("/api/complete", headers=token).json()["completion_code"]
            assert http.post("/admin/login", data={"token": ADMIN_TOKEN}).status_code == 303
            assert http.get("/api/session", headers={"X-Session-Token": "forged-but-logged?"}).status_code == 401
    finally:
        server.stop()
    log = server.log_path.read_text(errors="replace")
    assert "CLEAR Study server" in log  # the log was captured at all
    for secret in (worker, assignment, "HITRAW", session["token"], ADMIN_TOKEN, code, "forged-but-logged?"):
        assert secret not in log
