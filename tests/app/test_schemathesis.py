"""Schemathesis over every operation of the app's OpenAPI document: no input causes a 5xx, and
every answer (status, content type, body, headers) is what the document says.

``schemathesis run`` (4.x) runs against the real server in a subprocess, so all its
phases run (examples, coverage, fuzzing, stateful) with all its checks, on SQLite and
on PostgreSQL (``database_url``), with a live participant's session token, and with
and without the admin token (so the export paths run, and so do their 401s).
Bounded: MAX_EXAMPLES per operation, a fixed seed, one worker.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
import schemathesis

from tests.app.utils.participants import ADMIN_TOKEN
from app.live_server import LiveServer

SCHEMATHESIS = Path(sys.executable).with_name("schemathesis")
#: test cases per operation and phase: the whole file runs in about a minute a backend
MAX_EXAMPLES = 30


def operations(app) -> list:
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    return [result.ok() for result in schema.get_all_operations()]


def test_the_schema_lists_every_participant_and_admin_operation(app):
    labels = {op.label for op in operations(app)}
    assert {"GET /api/study", "POST /api/sessions", "GET /api/session", "PUT /api/labels/{clip}/{step}",
            "POST /api/complete", "GET /admin", "GET /admin/export/labels.csv"} <= labels


@pytest.mark.parametrize("as_admin", [True, False], ids=["admin", "no-admin"])
def test_schemathesis_finds_nothing_in_any_phase(database_url, media_root, tmp_path, as_admin):
    """``schemathesis run`` against the real server (SQLite and PostgreSQL), all four phases
    (examples, coverage, fuzzing, stateful) and every check, as a participant with and without
    the admin token: no 5xx, and every answer conforms to the OpenAPI document."""
    env = {"DATABASE_URL": database_url, "MEDIA_DIR": str(media_root), "DATA_DIR": str(tmp_path / "data"),
           "ADMIN_TOKEN": ADMIN_TOKEN, "ENVIRONMENT": "development", "STUDY_FILE": "", "MEDIA_SET": ""}
    with LiveServer(tmp_path / "server.log", env) as server:
        token = httpx.post(f"{server.url}/api/sessions", json={"platform": "debug", "consent": True}).json()["token"]
        headers = ["-H", f"X-Session-Token: {token}"]
        if as_admin:
            headers += ["-H", f"Authorization: Bearer {ADMIN_TOKEN}"]
        run = subprocess.run(
            [str(SCHEMATHESIS), "run", f"{server.url}/openapi.json", "--phases", "examples,coverage,fuzzing,stateful",
             "--checks", "all", "--max-examples", str(MAX_EXAMPLES), "--seed", "20261215", "--workers", "1",
             "--no-color", *headers],
            capture_output=True, text=True, timeout=600, cwd=tmp_path)
        log = server.log_path.read_text(errors="replace")
    assert run.returncode == 0, run.stdout[-6000:]
    assert "Server error" not in run.stdout and "Traceback" not in log
    for phase in ("Coverage", "Fuzzing", "Stateful"):
        assert re.search(rf"✅ {phase}", run.stdout), run.stdout[-3000:]
