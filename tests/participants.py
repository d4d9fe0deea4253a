"""Simulated participants over HTTP, and the check that no acknowledged label was lost.

``take_session`` makes the requests the study page makes (contract B): GET
/api/study, POST /api/sessions, PUT /api/labels/{clip}/{step} for every action in
the participant's clip order, POST /api/complete. It records which labels the
server acknowledged (2xx) and how long each request took. With ``retry_until``
set it survives a server that dies and comes back: connection errors, timeouts
and 5xx are retried with exponential backoff, and the session is resumed by
posting the same platform identity again.

``verify_acknowledged`` reads the database directly and reports every
acknowledged label that is missing or different, and every duplicated row.

Used by ``bench/load.py`` and ``tests/e2e/test_crash_recovery.py``.
"""

from __future__ import annotations

import asyncio
import contextlib
import random
import time
from collections import defaultdict
from dataclasses import dataclass, field

import httpx
import sqlalchemy as sa

#: Retried: the server is restarting or overloaded; anything else is the client's fault.
RETRYABLE_STATUS = frozenset({500, 502, 503, 504})
LABELS = ("good", "bad")
#: Connections per pooled client (see run_crowd).
CONNECTIONS_PER_CLIENT = 10
#: Times a retrying client starts its session again after a 401 before giving up.
MAX_RESUMES = 3


class ServerGone(RuntimeError):
    """The server did not answer before the retry deadline."""


@dataclass
class SessionRun:
    """What one simulated participant did and saw.

    ``acknowledged`` maps (clip, step) to the label the server confirmed last;
    ``latencies_ms`` maps an operation name ("study", "session", "label",
    "complete") to the durations of its successful requests in milliseconds.
    """

    worker_id: str
    participant: str | None = None
    token: str | None = None
    acknowledged: dict[tuple[int, int], str] = field(default_factory=dict)
    latencies_ms: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    errors: list[str] = field(default_factory=list)
    completed: bool = False
    completion_code: str | None = None


def session_body(worker_id: str, *, platform: str = "synthetic") -> dict:
    """POST /api/sessions body for one simulated worker (MTurk-shaped IDs, consent given)."""
    return {
        "platform": platform,
        "worker_id": worker_id,
        "assignment_id": f"ASSIGN-{worker_id}",
        "hit_id": "HIT-LOAD",
        "turk_submit_to": "https://workersandbox.mturk.com",
        "consent": True,
    }


async def _request(client: httpx.AsyncClient, run: SessionRun, op: str, method: str, url: str,
                   *, retry_until: float | None, **kwargs) -> httpx.Response | None:
    """One request; retried on connection loss and 5xx until ``retry_until`` (a monotonic time).

    Returns the response (any status below 500), or None after a failure that is
    not retried; raises ServerGone when the deadline passes.
    """
    delay = 0.05
    while True:
        started = time.perf_counter()
        try:
            response = await client.request(method, url, **kwargs)
        except (httpx.TransportError, httpx.TimeoutException) as e:
            failure = f"{op}: {type(e).__name__}"
        else:
            if response.status_code not in RETRYABLE_STATUS:
                if response.is_success:
                    run.latencies_ms[op].append((time.perf_counter() - started) * 1000.0)
                return response
            failure = f"{op}: HTTP {response.status_code}"
        run.errors.append(failure)
        if retry_until is None:
            return None
        if time.monotonic() + delay > retry_until:
            raise ServerGone(f"{run.worker_id}: {failure}, server not back before the deadline")
        await asyncio.sleep(delay)
        delay = min(delay * 2, 1.0)


async def _start(client: httpx.AsyncClient, run: SessionRun, platform: str,
                 retry_until: float | None) -> dict | None:
    response = await _request(client, run, "session", "POST", "/api/sessions",
                              json=session_body(run.worker_id, platform=platform), retry_until=retry_until)
    if response is None or not response.is_success:
        if response is not None:
            run.errors.append(f"session: HTTP {response.status_code}")
        return None
    body = response.json()
    run.participant, run.token = body["participant"], body["token"]
    return body


async def take_session(client: httpx.AsyncClient, worker_id: str, *, seed: int, platform: str = "synthetic",
                       retry_until: float | None = None) -> SessionRun:
    """Run one participant from the study page to the completion code.

    ``client`` has the server's base URL. Labels are drawn from a
    ``random.Random`` seeded by ``seed`` and ``worker_id``. Without
    ``retry_until`` a failed request ends the session (counted in ``errors``).
    """
    rng = random.Random(f"{seed}:{worker_id}")
    run = SessionRun(worker_id=worker_id)
    response = await _request(client, run, "study", "GET", "/api/study", retry_until=retry_until)
    if response is None or not response.is_success:
        return run
    steps = {clip["index"]: [s["step"] for s in clip["steps"]] for clip in response.json()["clips"]}
    session = await _start(client, run, platform, retry_until)
    if session is None:
        return run
    # A resumed session reports what is already saved; a fresh one reports nothing.
    done = {(lab["clip"], lab["step"]) for lab in session.get("labels", [])}
    for clip in session["clip_order"]:
        for step in steps[clip]:
            label = rng.choice(LABELS)
            response_ms = rng.randint(300, 4000)
            if (clip, step) in done:
                continue
            for _resume in range(MAX_RESUMES + 1):
                response = await _request(
                    client, run, "label", "PUT", f"/api/labels/{clip}/{step}",
                    json={"label": label, "response_ms": response_ms},
                    headers={"X-Session-Token": run.token}, retry_until=retry_until)
                if response is None or response.status_code != 401 or retry_until is None:
                    break
                # A resume whose answer was lost in the crash rotated the token: resume again.
                if await _start(client, run, platform, retry_until) is None:
                    return run
            if response is None:
                return run
            if not response.is_success:
                run.errors.append(f"label: HTTP {response.status_code}")
                return run
            run.acknowledged[(clip, step)] = label
    response = await _request(client, run, "complete", "POST", "/api/complete",
                              headers={"X-Session-Token": run.token}, retry_until=retry_until)
    if response is not None and response.is_success:
        run.completed = True
        run.completion_code = response.json().get("completion_code")
    elif response is not None:
        run.errors.append(f"complete: HTTP {response.status_code}")
    return run


async def run_crowd(base_url: str, n_participants: int, *, concurrency: int, seed: int,
                    platform: str = "synthetic", retry_until: float | None = None,
                    timeout_s: float = 30.0, worker_prefix: str = "LOAD",
                    transport: httpx.AsyncBaseTransport | None = None) -> list[SessionRun]:
    """``n_participants`` sessions, at most ``concurrency`` at a time.

    ``transport`` (e.g. ``httpx.ASGITransport(app=app)``) replaces the network for an
    in-process app; ``base_url`` then only names it.

    The participants share a few pooled clients of CONNECTIONS_PER_CLIENT
    connections each: httpx's pool does work proportional to its size on every
    request, so one pool of 100 connections costs the client twice the CPU per
    request of ten pools of 10.
    """
    queue: asyncio.Queue[int] = asyncio.Queue()
    for i in range(n_participants):
        queue.put_nowait(i)
    runs: list[SessionRun] = []

    async def participant_loop(client: httpx.AsyncClient) -> None:
        while True:
            try:
                i = queue.get_nowait()
            except asyncio.QueueEmpty:
                return
            worker_id = f"{worker_prefix}{seed}X{i:06d}"
            try:
                runs.append(await take_session(client, worker_id, seed=seed, platform=platform,
                                               retry_until=retry_until))
            except ServerGone as e:
                gone = SessionRun(worker_id=worker_id)
                gone.errors.append(str(e))
                runs.append(gone)

    n_clients = -(-concurrency // CONNECTIONS_PER_CLIENT)
    limits = httpx.Limits(max_connections=CONNECTIONS_PER_CLIENT, max_keepalive_connections=CONNECTIONS_PER_CLIENT)
    async with contextlib.AsyncExitStack() as stack:
        clients = [await stack.enter_async_context(httpx.AsyncClient(base_url=base_url, limits=limits,
                                                                     timeout=timeout_s, transport=transport))
                   for _ in range(n_clients)]
        await asyncio.gather(*(participant_loop(clients[k % n_clients]) for k in range(concurrency)))
    return runs


@dataclass
class Verification:
    """Acknowledged labels checked against the database."""

    acknowledged: int
    missing: list[tuple[str, int, int]]
    different: list[tuple[str, int, int]]
    duplicated: list[tuple[str, int, int]]

    @property
    def ok(self) -> bool:
        return not (self.missing or self.different or self.duplicated)


def verify_acknowledged(database_url: str, runs: list[SessionRun]) -> Verification:
    """Every acknowledged label is in ``labels`` with that value, and no (participant, clip, step) twice."""
    engine = sa.create_engine(database_url, poolclass=sa.pool.NullPool)
    try:
        with engine.connect() as conn:
            rows = conn.execute(sa.text(
                "SELECT p.pseudonym, l.clip, l.step, l.label FROM labels l "
                "JOIN participants p ON p.id = l.participant_id")).all()
    finally:
        engine.dispose()
    stored: dict[tuple[str, int, int], list[str]] = defaultdict(list)
    for pseudonym, clip, step, label in rows:
        stored[(pseudonym, clip, step)].append(label)
    missing, different, n = [], [], 0
    for run in runs:
        for (clip, step), label in run.acknowledged.items():
            n += 1
            key = (run.participant, clip, step)
            if key not in stored:
                missing.append(key)
            elif label not in stored[key]:
                different.append(key)
    duplicated = sorted(key for key, labels in stored.items() if len(labels) > 1)
    return Verification(acknowledged=n, missing=missing, different=different, duplicated=duplicated)
