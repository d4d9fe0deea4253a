"""A client for the Prolific API (https://docs.prolific.com/api-reference), for what an admin
does after a study: list the study's submissions, approve the ones that completed and passed
the checks, reject the ones that failed them.

Endpoints (base ``https://api.prolific.com/api/v1/``, header ``Authorization: Token <token>``):
``GET studies/{id}/submissions/`` (paginated through ``_links.next.href``) and
``POST submissions/{id}/transition/`` with ``{"action": "APPROVE"}`` or ``{"action": "REJECT",
"message": ..., "rejection_category": ...}``. Prolific documents the transition as idempotent,
so a request retried after a network error cannot approve twice; this client also keeps a
ledger of its own transitions and never sends one for a submission already in it.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urljoin

import httpx

API_BASE = "https://api.prolific.com/api/v1/"
TOKEN_ENV = "PROLIFIC_API_TOKEN"
#: the submissions a researcher still has to decide
AWAITING_REVIEW = "AWAITING REVIEW"


class ProlificError(ValueError):
    """The API refused a request or could not be reached (one line; the CLI exits with 2)."""


class ProlificClient:
    """Token-authenticated calls with retries on network errors, 429 and 5xx (exponential backoff)."""

    def __init__(self, token: str, base_url: str = API_BASE, *, retries: int = 4, backoff_s: float = 0.5,
                 timeout_s: float = 30.0, transport: httpx.BaseTransport | None = None) -> None:
        if not token:
            raise ProlificError(f"no Prolific API token: set {TOKEN_ENV}")
        self.base_url = base_url if base_url.endswith("/") else base_url + "/"
        self.retries, self.backoff_s = retries, backoff_s
        self._http = httpx.Client(headers={"Authorization": f"Token {token}", "Accept": "application/json"},
                                  timeout=timeout_s, transport=transport)

    def close(self) -> None:
        self._http.close()

    def submissions(self, study_id: str) -> list[dict]:
        """Every submission of the study (all pages)."""
        url: str | None = urljoin(self.base_url, f"studies/{study_id}/submissions/")
        out: list[dict] = []
        while url:
            page = self._request("GET", url)
            out += page.get("results", [])
            url = ((page.get("_links") or {}).get("next") or {}).get("href")
        return out

    def approve(self, submission_id: str) -> dict:
        return self._request("POST", urljoin(self.base_url, f"submissions/{submission_id}/transition/"),
                             {"action": "APPROVE"})

    def reject(self, submission_id: str, message: str, category: str) -> dict:
        return self._request("POST", urljoin(self.base_url, f"submissions/{submission_id}/transition/"),
                             {"action": "REJECT", "message": message, "rejection_category": category})

    def _request(self, method: str, url: str, body: dict | None = None) -> dict:
        for attempt in range(self.retries + 1):
            try:
                response = self._http.request(method, url, json=body)
            except httpx.TransportError as e:
                if attempt == self.retries:
                    raise ProlificError(f"Prolific API unreachable ({type(e).__name__}: {e}) after "
                                        f"{self.retries + 1} attempts: {method} {url}") from None
            else:
                if response.status_code < 400:
                    return response.json() if response.content else {}
                retryable = response.status_code == 429 or response.status_code >= 500
                if not retryable or attempt == self.retries:
                    raise ProlificError(f"Prolific API: {method} {url} -> HTTP {response.status_code}: "
                                        f"{_detail(response)}")
            time.sleep(self.backoff_s * 2 ** attempt)
        raise AssertionError("unreachable")


def _detail(response: httpx.Response) -> str:
    try:
        data = response.json()
    except ValueError:
        return " ".join(response.text.split())[:200] or response.reason_phrase
    return " ".join(json.dumps(data.get("error", data) if isinstance(data, dict) else data).split())[:300]


@dataclass(frozen=True)
class Decision:
    """What to do with one submission, and why."""

    submission_id: str
    participant_id: str
    action: str
    """approve | reject | skip"""
    reason: str


def decide(mode: str, submissions: Iterable[Mapping], outcomes: Mapping[str, str], done: set[str]) -> list[Decision]:
    """The decisions of ``mode`` ("approve" or "reject") for a study's submissions.

    ``outcomes``: Prolific participant ID -> our session's outcome (completed, screened_out,
    failed_checks, or "" while running). Approve: AWAITING REVIEW submissions whose session
    completed with its checks passed. Reject: those whose session ended with failed_checks.
    Never a submission that is not awaiting review, is in ``done`` (this client's ledger), or
    has no session here; screened-out sessions are never rejected (Prolific's rules).
    """
    out, seen = [], set()
    for s in submissions:
        sid, pid = str(s.get("id", "")), str(s.get("participant_id") or s.get("participant") or "")
        outcome = outcomes.get(pid)
        wanted = "completed" if mode == "approve" else "failed_checks"
        if sid in done or sid in seen or pid in seen:
            reason = "already decided by this tool"
        elif s.get("status") != AWAITING_REVIEW:
            reason = f"status {s.get('status')}"
        elif outcome is None:
            reason = "no session with this participant ID on this server"
        elif outcome != wanted:
            reason = f"session outcome {outcome or 'unfinished'}"
        else:
            out.append(Decision(sid, pid, mode, f"session outcome {outcome}"))
            seen |= {sid, pid}
            continue
        out.append(Decision(sid, pid, "skip", reason))
    return out


class Ledger:
    """Append-only JSON Lines of the transitions this client sent (one file per Prolific study)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def done(self) -> set[str]:
        if not self.path.exists():
            return set()
        return {json.loads(line)["submission_id"] for line in self.path.read_text().splitlines() if line.strip()}

    def record(self, decision: Decision) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a", encoding="utf-8") as f:
            f.write(json.dumps({"submission_id": decision.submission_id, "participant_id": decision.participant_id,
                                "action": decision.action, "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
                    + "\n")
            f.flush()
            os.fsync(f.fileno())
