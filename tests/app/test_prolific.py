"""`clear-study prolific approve|reject` against a local HTTP server that speaks Prolific's
documented endpoints (list a study's submissions, transition a submission), including a
response lost to a network error and retried."""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from app.cli import main
from app.services.prolific import ProlificClient, ProlificError, decide
from pipeline.study import load_study
from tests.app.utils.participants import label_each, start_participant

TOKEN = "test-prolific-token"
STUDY_ID = "60aca280709ee40ec37d4885"
CATEGORIES = {"TOO_QUICKLY", "TOO_SLOWLY", "FAILED_INSTRUCTIONS", "INCOMP_LONGITUDINAL", "FAILED_CHECK", "LOW_EFFORT",
              "MALINGERING", "NO_CODE", "BAD_CODE", "NO_DATA", "UNSUPP_DEVICE", "OTHER"}
STUDY = load_study()
RIGHT = STUDY.checks.comprehension.correct


class FakeProlific:
    """GET /api/v1/studies/{id}/submissions/ (two per page) and POST /api/v1/submissions/{id}/transition/.

    ``drop_first_post``: apply the first transition, then close the connection without an
    answer (the response is lost; the client must retry, and Prolific ignores the repeat).
    """

    def __init__(self, submissions: list[dict], drop_first_post: bool = False) -> None:
        self.submissions = {s["id"]: dict(s) for s in submissions}
        self.transitions: list[tuple[str, dict]] = []  # every transition actually applied
        self.requests: list[tuple[str, str]] = []
        self.drop_next_post = drop_first_post
        fake = self

        class Handler(BaseHTTPRequestHandler):
            def _send(self, status: int, body: dict) -> None:
                data = json.dumps(body).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def _authorised(self) -> bool:
                fake.requests.append((self.command, self.path))
                if self.headers.get("Authorization") != f"Token {TOKEN}":
                    self._send(401, {"error": {"detail": "Invalid token."}})
                    return False
                return True

            def do_GET(self):  # http.server's name
                if not self._authorised():
                    return
                path, _, query = self.path.partition("?")
                if path != f"/api/v1/studies/{STUDY_ID}/submissions/":
                    return self._send(404, {"error": {"detail": "Not found."}})
                page = int(query.removeprefix("page=") or 1)
                items = list(fake.submissions.values())
                chunk = items[(page - 1) * 2: page * 2]
                more = page * 2 < len(items)
                nxt = {"href": f"http://127.0.0.1:{fake.port}{path}?page={page + 1}"} if more else {"href": None}
                self._send(200, {"results": chunk, "_links": {"next": nxt}, "meta": {"count": len(items)}})

            def do_POST(self):
                if not self._authorised():
                    return
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                sid = self.path.removeprefix("/api/v1/submissions/").removesuffix("/transition/")
                s = fake.submissions.get(sid)
                if s is None:
                    return self._send(404, {"error": {"detail": "Not found."}})
                if body.get("action") == "REJECT" and (len(body.get("message", "")) < 100
                                                       or body.get("rejection_category") not in CATEGORIES):
                    return self._send(400, {"error": {"detail": "message of 100+ chars and a category required"}})
                target = {"APPROVE": "APPROVED", "REJECT": "REJECTED"}[body["action"]]
                if s["status"] != target:  # the endpoint is idempotent: a repeat is ignored
                    s["status"] = target
                    fake.transitions.append((sid, body))
                if fake.drop_next_post:
                    fake.drop_next_post = False
                    self.close_connection = True
                    return  # no response at all: the client sees a network error
                self._send(200, {"id": sid, "status": s["status"], "participant": s["participant_id"]})

            def log_message(self, *args):  # keep the test output clean
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.port = self.server.server_address[1]

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.port}/api/v1/"

    def __enter__(self):
        threading.Thread(target=self.server.serve_forever, daemon=True).start()
        return self

    def __exit__(self, *exc):
        self.server.shutdown()
        self.server.server_close()


def submission(sid: str, pid: str, status: str = "AWAITING REVIEW") -> dict:
    return {"id": sid, "participant_id": pid, "status": status, "started_at": "2026-12-15T10:00:00Z",
            "completed_at": "2026-12-15T10:04:00Z", "study_code": "CLEAR2026"}


@pytest.fixture
def cli_env(settings, monkeypatch):
    """The environment `clear-study` reads, pointing at the test's database."""
    for key in ("DATA_DIR", "DATABASE_URL", "PSEUDONYM_SECRET", "ENVIRONMENT", "ADMIN_TOKEN", "MEDIA_DIR"):
        monkeypatch.setenv(key, str(getattr(settings, key)))
    monkeypatch.delenv("STUDY_FILE", raising=False)
    monkeypatch.setenv("PROLIFIC_API_TOKEN", TOKEN)
    return settings


def session(client, pid: str, answer_of) -> None:
    s = start_participant(client, platform="prolific", prolific_pid=pid, study_id=STUDY_ID, session_id=f"S-{pid}")
    client.post("/api/comprehension", json={"choice": RIGHT}, headers=s["headers"])
    label_each(client, s, answer_of)
    assert client.post("/api/complete", headers=s["headers"]).status_code == 200


@pytest.fixture
def sessions(client, cli_env):
    session(client, "P-GOOD", lambda a: a.expected_label)
    session(client, "P-GOOD2", lambda a: "good" if a.oracle_good else "bad")
    session(client, "P-FAILED", lambda a: "good")  # says good to the catch move away from both cubes
    return client


def run(capsys, *argv) -> tuple[int, str, str]:
    code = main(["prolific", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_approve_retries_after_a_lost_response_and_never_approves_twice(sessions, capsys):
    subs = [submission("S1", "P-GOOD"), submission("S2", "P-GOOD2"), submission("S3", "P-FAILED"),
            submission("S4", "P-ELSEWHERE"), submission("S5", "P-GOOD", status="APPROVED")]
    with FakeProlific(subs, drop_first_post=True) as fake:
        code, out, err = run(capsys, "approve", "--study-id", STUDY_ID, "--api-base", fake.base)
        assert code == 0, err
        assert [t[0] for t in fake.transitions] == ["S1", "S2"]
        assert all(body == {"action": "APPROVE"} for _, body in fake.transitions)
        assert fake.requests.count(("POST", "/api/v1/submissions/S1/transition/")) == 2  # the retry
        assert "skip S3 (participant P-FAILED): session outcome failed_checks" in out
        assert "skip S4 (participant P-ELSEWHERE): no session" in out and "skip S5" in out
        assert out.strip().endswith(f"2 submission(s) were approved, 3 skipped (study {STUDY_ID}, "
                                    "3 Prolific session(s) on this server)")
        # a second run (even if Prolific still said AWAITING REVIEW) sends nothing: the ledger knows
        for s in fake.submissions.values():
            s["status"] = "AWAITING REVIEW" if s["id"] in ("S1", "S2") else s["status"]
        code, out, _ = run(capsys, "approve", "--study-id", STUDY_ID, "--api-base", fake.base)
        assert code == 0 and "already decided by this tool" in out and len(fake.transitions) == 2


def test_reject_sends_the_required_message_and_category(sessions, capsys):
    with FakeProlific([submission("S1", "P-GOOD"), submission("S3", "P-FAILED")]) as fake:
        code, out, err = run(capsys, "reject", "--study-id", STUDY_ID, "--api-base", fake.base)
        assert code == 0, err
        [(sid, body)] = fake.transitions
        assert sid == "S3" and body["action"] == "REJECT" and body["rejection_category"] == "FAILED_CHECK"
        assert body["message"] == STUDY.platforms.prolific.reject_message and len(body["message"]) >= 100
        assert "1 submission(s) were rejected, 1 skipped" in out


def test_dry_run_lists_decisions_and_sends_nothing(sessions, capsys):
    with FakeProlific([submission("S1", "P-GOOD"), submission("S3", "P-FAILED")]) as fake:
        code, out, _ = run(capsys, "approve", "--study-id", STUDY_ID, "--dry-run", "--api-base", fake.base)
        assert code == 0 and fake.transitions == [] and all(m == "GET" for m, _ in fake.requests)
        assert "would approve S1 (participant P-GOOD)" in out and "1 submission(s) would be approved" in out


def test_bad_token_and_unreachable_api_are_one_line_errors(sessions, capsys, monkeypatch):
    with FakeProlific([]) as fake:
        monkeypatch.setenv("PROLIFIC_API_TOKEN", "wrong")
        code, out, err = run(capsys, "approve", "--study-id", STUDY_ID, "--api-base", fake.base)
        assert code == 2 and "HTTP 401" in err and "Invalid token" in err and err.count("\n") == 1
    monkeypatch.delenv("PROLIFIC_API_TOKEN")
    code, _, err = run(capsys, "approve", "--study-id", STUDY_ID)
    assert code == 2 and "PROLIFIC_API_TOKEN" in err
    client = ProlificClient(TOKEN, "http://127.0.0.1:9/api/v1/", retries=1, backoff_s=0.01)
    with pytest.raises(ProlificError, match="unreachable .* after 2 attempts"):
        client.submissions(STUDY_ID)
    assert run(capsys, "nonsense", "--study-id", "X")[0] == 2


def test_decide_never_approves_a_participant_twice_nor_rejects_screened_out():
    subs = [submission("A", "P1"), submission("B", "P1"), submission("C", "P2"), submission("D", "P3")]
    outcomes = {"P1": "completed", "P2": "screened_out", "P3": "failed_checks"}
    approve = decide("approve", subs, outcomes, done=set())
    assert [(d.submission_id, d.action) for d in approve] == [("A", "approve"), ("B", "skip"), ("C", "skip"),
                                                             ("D", "skip")]
    reject = decide("reject", subs, outcomes, done={"D"})
    assert all(d.action == "skip" for d in reject)  # D is in the ledger; P2 was screened out
