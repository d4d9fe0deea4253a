"""A real disk that fills up: clean 503s with Retry-After, nothing acknowledged lost, recovery.

The database lives on a tiny tmpfs (root mounts it; root also ignores file modes, so
a real filesystem limit is the honest way to fill a disk). Participants label until
the disk is full; every answer is 200 or 503 with Retry-After (never another 5xx).
Then the tmpfs is grown, the refused labels are retried and accepted, and every
label that got a 200 is in the database with its value.
"""

from __future__ import annotations

import os
import sqlite3
import subprocess
from pathlib import Path

import httpx

from app.core.faults import RETRY_AFTER_S, is_storage_fault
from app.core.security import token_hash
from pipeline.study import load_study
from tests.e2e.test_server_limits import placeholder_data_dir, server_env
from app.live_server import LiveServer

ACTIONS = [(a.clip, a.step) for a in load_study().labelled_actions()]


def mount_tmpfs(directory: Path, size: str, *, remount: bool = False) -> None:
    assert os.geteuid() == 0, "this test fills a real (tmpfs) filesystem, which needs root to mount"
    options = f"remount,size={size}" if remount else f"size={size}"
    subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(directory)], check=True)


def test_a_full_disk_answers_503_and_loses_no_acknowledged_label(tmp_path):
    data_dir = placeholder_data_dir(tmp_path)
    db_dir = tmp_path / "db"
    db_dir.mkdir()
    mount_tmpfs(db_dir, "600k")
    db_path = db_dir / "clear_study.sqlite"
    env = server_env(data_dir, DATABASE_URL=f"sqlite:///{db_path}", SESSION_BURST_PER_CLIENT="100000")
    acknowledged: dict[tuple[str, int, int], str] = {}
    refused: list[tuple[str, int, int, str]] = []
    statuses: set[int] = set()
    try:
        with LiveServer(tmp_path / "server.log", env) as server, httpx.Client(base_url=server.url, timeout=10) as http:
            # once the disk is full a session start may be refused before any label is: the labels
            # then go on as changes of the last session's answers, so labels meet the full disk too
            n, tokens = 0, []
            while len(refused) < 20 and n < 2000:
                n += 1
                started = http.post("/api/sessions", json={"platform": "link", "pid": f"FULL{n}", "consent": True})
                statuses.add(started.status_code)
                if started.status_code == 201:
                    tokens.append(started.json()["token"])
                else:
                    assert started.status_code == 503, started.text
                if not tokens:
                    continue
                token = tokens[-1]
                for i, (clip, step) in enumerate(ACTIONS):
                    label = ("good", "bad")[(n + i) % 2]
                    r = http.put(f"/api/labels/{clip}/{step}", json={"label": label, "response_ms": 5},
                                 headers={"X-Session-Token": token})
                    statuses.add(r.status_code)
                    if r.status_code == 200:
                        acknowledged[(token, clip, step)] = label
                    else:
                        assert r.status_code == 503, r.text
                        assert r.headers["retry-after"] == str(RETRY_AFTER_S)
                        assert "disk full" in r.json()["detail"]
                        refused.append((token, clip, step, label))
            assert refused, "the disk never filled while labelling"
            assert statuses <= {200, 201, 503}
            mount_tmpfs(db_dir, "64m", remount=True)  # space is freed: the retries go through
            for token, clip, step, label in refused:
                r = http.put(f"/api/labels/{clip}/{step}", json={"label": label, "response_ms": 5},
                             headers={"X-Session-Token": token})
                assert r.status_code == 200, r.text
                acknowledged[(token, clip, step)] = label
        log = server.log_path.read_text(errors="replace")
        assert "Traceback" not in log and "cannot rollback" not in log
        with sqlite3.connect(db_path) as conn:
            assert conn.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
            stored = {}
            for hashed, clip, step, label in conn.execute(
                    "SELECT p.token_hash, l.clip, l.step, l.label FROM labels l JOIN participants p "
                    "ON p.id = l.participant_id"):
                stored[(hashed, clip, step)] = label
        expected = {(token_hash(t), c, s): lab for (t, c, s), lab in acknowledged.items()}
        assert {k: stored.get(k) for k in expected} == expected
    finally:
        subprocess.run(["umount", "-l", str(db_dir)], check=False)


def test_storage_faults_are_told_apart_from_other_database_errors():
    full = sqlite3.OperationalError("database or disk is full")
    full.sqlite_errorcode = 13
    ioerr = sqlite3.OperationalError("disk I/O error")
    ioerr.sqlite_errorcode = 10 | (3 << 8)  # SQLITE_IOERR_WRITE
    locked = sqlite3.OperationalError("database is locked")
    locked.sqlite_errorcode = 5
    import psycopg.errors

    assert is_storage_fault(full) and is_storage_fault(ioerr)
    assert is_storage_fault(psycopg.errors.DiskFull()) and is_storage_fault(OSError(28, "No space left on device"))
    assert not is_storage_fault(locked) and not is_storage_fault(ValueError("x"))
    assert not is_storage_fault(psycopg.errors.UniqueViolation())
