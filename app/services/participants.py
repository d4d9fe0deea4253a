"""Creating, resuming, completing and submitting participant sessions."""

from __future__ import annotations

import hmac
import sqlite3
import threading
import uuid
from dataclasses import dataclass
from datetime import datetime, timedelta, UTC

from sqlalchemy import Engine, func, select, text, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.core.db import PerSQLiteFile, open_sqlite_connection, rollback, write_lock, write_transaction
from app.core.stalls import traced
from app.core.security import check_submit_url, completion_code, new_session_token, pseudonym, token_hash
from app.models import FINISHED, Label, Participant, PlaybackFailure, utcnow
from app.services.labels import PostgresConnection, Unauthenticated, postgres_conninfo
from app.services.quality import session_outcome
from app.services.study import RunningStudy

PREVIEW_ASSIGNMENT = "ASSIGNMENT_ID_NOT_AVAILABLE"
RAW_ID_FIELDS = ("worker_id", "assignment_id", "hit_id", "turk_submit_to",
                 "prolific_pid", "study_id", "session_id", "pid", "participant_id", "project_id")
#: platform -> (field naming the person, field naming this assignment/session); debug has none.
#: A plain link has no assignment the platform vouches for: its session resumes only by its token.
PERSON_AND_ASSIGNMENT_FIELDS = {
    "mturk": ("worker_id", "assignment_id"),
    "prolific": ("prolific_pid", "session_id"),
    "connect": ("participant_id", "assignment_id"),
    "link": ("pid", None),
    "synthetic": ("worker_id", "assignment_id"),
}
#: prebuilt: this lookup runs on every request of a participant
SELECT_BY_TOKEN = text(
    "SELECT id, pseudonym, platform, status, clip_order FROM participants "
    "WHERE token_hash = :token_hash AND study_id = :study_id"
)


class SessionConflict(Exception):
    """The request is valid but the participant's state forbids it (HTTP 409)."""


class PreviewForbidden(Exception):
    """An MTurk preview tried to start a session (HTTP 403)."""


@dataclass(frozen=True)
class CurrentParticipant:
    """What the label path needs about the caller, read in one indexed query."""

    id: int
    pseudonym: str
    platform: str
    status: str
    clip_order: list[int]


@dataclass(frozen=True)
class SessionStart:
    participant: Participant
    token: str
    created: bool


def identity_of(platform: str, ids: dict, one_session_per_worker: bool) -> tuple[str, str | None]:
    """(identity string that the pseudonym hashes, the assignment it is for).

    With one session per worker the identity is the person alone, so a second
    assignment finds the first session; otherwise each assignment is its own session.
    Participants without a platform ID get a random identity: they cannot resume
    from another browser, and nothing links them to anyone.
    """
    person_field, assignment_field = PERSON_AND_ASSIGNMENT_FIELDS.get(platform, (None, None))
    person = ids.get(person_field) if person_field else None
    if not person:
        return f"{platform}:anonymous:{uuid.uuid4()}", None
    assignment = ids.get(assignment_field)
    if one_session_per_worker or not assignment:
        return f"{platform}:{person}", assignment
    return f"{platform}:{person}:{assignment}", assignment


def start_session(db: Session, rs: RunningStudy, platform: str, ids: dict,
                  presented_token: str | None = None) -> SessionStart:
    """Create a participant, or resume the one with the same platform identity if the
    request proves possession of it (see :func:`resumed_raw_ids`).

    ``presented_token`` is the request's X-Session-Token, if any. Raises PreviewForbidden
    for MTurk's preview assignment and SessionConflict when the session exists and may
    not be resumed by this request.
    """
    request = session_request(rs, platform, ids, presented_token)
    for _attempt in range(2):  # a concurrent first request for the same identity -> resume it
        with write_transaction(db):
            existing = db.execute(
                select(Participant).where(Participant.study_id == rs.study.id,
                                          Participant.pseudonym == request.pseudonym)
            ).scalar_one_or_none()
            if existing is not None:
                raw_ids = resumed_raw_ids(existing.status, existing.platform, existing.raw_ids, existing.token_hash,
                                          request)
                existing.token_hash = request.token_hash
                if raw_ids is not None:
                    existing.raw_ids = raw_ids
                return SessionStart(existing, request.token, created=False)
            participant = Participant(
                study_id=rs.study.id, study_digest=rs.digest, pseudonym=request.pseudonym, platform=platform,
                token_hash=request.token_hash, clip_order="", status="started", raw_ids=request.raw_ids,
            )
            db.add(participant)
            try:
                db.flush()
            except IntegrityError:
                db.rollback()
                continue
            participant.clip_order = clip_order_text(rs, participant.id)
            return SessionStart(participant, request.token, created=True)
    raise SessionConflict("this participant is being created by another request; try again")


@dataclass(frozen=True)
class SessionRequest:
    """What a POST /api/sessions derives from its body before touching the database."""

    pseudonym: str
    platform: str
    assignment: str | None
    raw_ids: dict
    token: str
    token_hash: str
    #: SHA-256 of the X-Session-Token the request presented (None: none or over-long)
    presented_token_hash: str | None = None


def session_request(rs: RunningStudy, platform: str, ids: dict, presented_token: str | None = None) -> SessionRequest:
    """The pseudonym, assignment, raw IDs and new token of a session request.

    Raises PreviewForbidden for a preview, ValueError for a turk_submit_to outside the allowlist.
    """
    if ids.get("assignment_id") == PREVIEW_ASSIGNMENT:
        raise PreviewForbidden("a HIT preview cannot start a session; accept the HIT first")
    if ids.get("turk_submit_to") is not None:
        check_submit_url(ids["turk_submit_to"], rs.turk_submit_origins)
    identity, assignment = identity_of(platform, ids, rs.one_session_per_worker)
    token = new_session_token()
    presented = token_hash(presented_token) if presented_token and len(presented_token) <= 128 else None
    return SessionRequest(pseudonym(rs.pseudonym_secret, identity), platform, assignment,
                          {k: ids[k] for k in RAW_ID_FIELDS if ids.get(k)}, token, token_hash(token), presented)


def resumed_raw_ids(status: str, platform: str, stored: dict, stored_token_hash: str,
                    request: SessionRequest) -> dict | None:
    """May ``request`` resume this stored session (same pseudonym)? The raw IDs to store if so
    (None: keep the stored ones); SessionConflict if not.

    Platform IDs are public, so the same person's ID alone proves nothing. A request resumes
    a session only with proof of possession:

    - the session's own token (X-Session-Token, kept by the page): an unfinished session
      then moves to the request's assignment, which becomes where it submits;
    - the platform's full identity: the same person *and* the same assignment (MTurk's
      assignmentId, Prolific's SESSION_ID); the stored IDs stay as they are.

    A finished session never moves to another assignment ("already taken part").
    """
    field = PERSON_AND_ASSIGNMENT_FIELDS.get(platform, (None, None))[1]
    stored_assignment = stored.get(field) if field else None
    given_assignment = request.raw_ids.get(field) if field else None
    same_assignment = stored_assignment is not None and given_assignment == stored_assignment
    has_token = request.presented_token_hash is not None and hmac.compare_digest(
        request.presented_token_hash, stored_token_hash)
    if status in FINISHED:
        if same_assignment or (has_token and given_assignment in (None, stored_assignment)):
            return None
        raise SessionConflict(ALREADY_TAKEN_PART)
    if has_token:
        return {**stored, **request.raw_ids}
    if same_assignment:
        return None
    raise SessionConflict(LINK_IN_USE if platform == "link" else STARTED_ELSEWHERE)


ALREADY_TAKEN_PART = "you have already taken part in this study; thank you! Please return this HIT"
STARTED_ELSEWHERE = ("your session of this study was started under another assignment or in another browser; "
                     "continue it there")
LINK_IN_USE = ("a session was already started with this link; continue it in the browser where you started, "
               "or ask the researcher for a new link")


def clip_order_text(rs: RunningStudy, participant_id: int) -> str:
    """The stored clip order ("2-0-3-1") of the participant with this (1-based, arrival-ordered) id."""
    return "-".join(map(str, rs.order_for(participant_id)))


def current_participant(db: Session, rs: RunningStudy, token: str | None) -> CurrentParticipant | None:
    if not token or len(token) > 128:
        return None
    row = db.connection().execute(SELECT_BY_TOKEN, {"token_hash": token_hash(token), "study_id": rs.study.id}).first()
    if row is None:
        return None
    return CurrentParticipant(row.id, row.pseudonym, row.platform, row.status,
                              [int(c) for c in row.clip_order.split("-")])


def labels_of(db: Session, participant_id: int) -> list[dict]:
    rows = db.execute(
        select(Label.clip, Label.step, Label.label, Label.response_ms, Label.revision)
        .where(Label.participant_id == participant_id).order_by(Label.clip, Label.step)
    ).all()
    return [{"clip": r.clip, "step": r.step, "label": r.label, "response_ms": r.response_ms,
             "revision": r.revision} for r in rows]


def complete_session(db: Session, rs: RunningStudy, who: CurrentParticipant) -> dict:
    """Mark the participant completed once every action has a committed label.

    Returns {"completion_code", "submit"} for the page; raises SessionConflict if labels are missing.
    """
    with write_transaction(db):
        p = db.get(Participant, who.id)
        if p.outcome != "screened_out":  # screened out: the code was given with the last comprehension answer
            labels = labels_of(db, who.id)
            check_all_labelled(rs, len(labels))
            if p.outcome is None:
                p.outcome = session_outcome(rs, labels, p.comprehension_attempts, p.comprehension_passed,
                                            seconds_since(p.created_at, utcnow()))
            if p.completion_code is None:
                p.completion_code = completion_code_of(rs, p.platform, p.pseudonym, p.outcome)
            if p.status == "started":
                p.status, p.completed_at = "completed", utcnow()
        code, platform, raw, outcome = p.completion_code, p.platform, dict(p.raw_ids), p.outcome
    return {"completion_code": code, "status": p.status, "outcome": outcome,
            "submit": submit_instructions(rs, platform, raw, code, outcome)}


def check_all_labelled(rs: RunningStudy, n_labelled: int) -> None:
    """SessionConflict (the 409 of POST /api/complete) unless every action has a label."""
    if n_labelled < rs.n_actions:
        raise SessionConflict(f"{n_labelled} of {rs.n_actions} actions are labelled; label them all first")


def completion_code_of(rs: RunningStudy, platform: str, pseudonym_: str, outcome: str) -> str:
    """Prolific's and Connect's study-wide code of the ``outcome``, or the participant's own (MTurk, links)."""
    platforms = rs.study.platforms
    if platform == "prolific":
        return platforms.prolific.codes.of(outcome)
    if platform == "connect":
        return platforms.connect.codes.of(outcome)
    return completion_code(rs.pseudonym_secret, pseudonym_)


def submit_instructions(rs: RunningStudy, platform: str, raw: dict, code: str, outcome: str | None) -> dict:
    """How the page hands the finished session to the platform: an MTurk form post, a redirect,
    or a code the participant enters ("code")."""
    if platform == "mturk":
        base = raw.get("turk_submit_to", "").rstrip("/")
        return {"kind": "mturk", "action": f"{base}/mturk/externalSubmit",
                "fields": {"assignmentId": raw.get("assignment_id", ""), "completionCode": code}}
    if platform == "prolific":
        return {"kind": "prolific", "redirect": f"https://app.prolific.com/submissions/complete?cc={code}"}
    if platform == "connect":
        redirect = getattr(rs.study.platforms.connect.redirects, outcome or "completed")
        return {"kind": "connect", "redirect": redirect} if redirect else {"kind": "code", "platform": "connect"}
    return {"kind": "link"}


def mark_submitted(db: Session, who: CurrentParticipant) -> str:
    """Record that the page handed the completion to the platform; completed -> submitted."""
    with write_transaction(db):
        result = db.execute(
            update(Participant).where(Participant.id == who.id, Participant.status.in_(FINISHED))
            .values(status="submitted", submitted_at=func.coalesce(Participant.submitted_at, utcnow()))
        )
        if result.rowcount == 0:
            raise SessionConflict("the session is not completed yet")
    return "submitted"


def record_playback_failure(db: Session, who: CurrentParticipant, clip: int, step: int, reason: str) -> bool:
    """Store that ``who``'s browser could not play this action's clip; False if it was already recorded.

    One row per participant x clip x step, so a page that reports twice (a retry, a reload)
    stores one record and a client cannot grow the table beyond its study's actions.
    """
    try:
        with write_transaction(db):
            db.add(PlaybackFailure(participant_id=who.id, clip=clip, step=step, reason=reason))
            db.flush()
    except IntegrityError:
        db.rollback()
        return False
    return True


def effective_status(status: str, last_activity: datetime | None, now: datetime, abandon_minutes: int) -> str:
    """Stored status, except that a started session idle for ``abandon_minutes`` is "abandoned"."""
    if status == "started" and last_activity is not None:
        if as_utc(last_activity) < now - timedelta(minutes=abandon_minutes):
            return "abandoned"
    return status


def seconds_since(start: datetime, now: datetime) -> float:
    """Seconds from ``start`` to ``now`` (either may be naive UTC, as SQLite returns it)."""
    return (as_utc(now) - as_utc(start)).total_seconds()


def as_utc(t: datetime) -> datetime:
    """SQLite returns naive datetimes; everything stored is UTC."""
    return t.replace(tzinfo=UTC) if t.tzinfo is None else t.astimezone(UTC)


def label_dicts(rows) -> list[dict]:
    """(clip, step, label, response_ms, revision) rows as the progress bodies' label dicts."""
    return [{"clip": c, "step": s, "label": lab, "response_ms": ms, "revision": rev} for c, s, lab, ms, rev in rows]


def progress_body(rs: RunningStudy, name: str, status: str, order_text: str, labels: list[dict]) -> dict:
    """The SessionOut body (keys in its field order) of a participant with stored clip order ``order_text``."""
    order = [int(c) for c in order_text.split("-")]
    return {"participant": name, "status": status, "clip_order": order, "labels": labels,
            "next": rs.next_action(order, {(lab["clip"], lab["step"]) for lab in labels})}


def completion_of(rs: RunningStudy, platform: str, name: str, status: str, code: str | None, outcome: str | None,
                  attempts: int, passed: bool, created_at: datetime, labels: list[dict],
                  now: datetime) -> tuple[str | None, str, str | None]:
    """(completion code, status, outcome) of a session after POST /api/complete, as complete_session decides.

    A screened-out session keeps what it has (its code came with the last comprehension
    answer). Otherwise SessionConflict while an action has no label; then the outcome
    (kept if already decided), the code (kept if already given) and "completed" for a
    started session. The SQL paths write what changed.
    """
    if outcome == "screened_out":
        return code, status, outcome
    check_all_labelled(rs, len(labels))
    outcome = outcome or session_outcome(rs, labels, attempts, bool(passed), seconds_since(created_at, now))
    if code is None:
        code = completion_code_of(rs, platform, name, outcome)
    return code, "completed" if status == "started" else status, outcome


#: SQLiteSessions' plain-DBAPI statements (qmark style, sqlite3)
_SQLITE_BY_TOKEN = ("SELECT id, pseudonym, platform, status, clip_order, completion_code, raw_ids FROM participants "
                    "WHERE token_hash = ? AND study_id = ?")
_SQLITE_BY_PSEUDONYM = ("SELECT id, platform, status, clip_order, raw_ids, token_hash FROM participants "
                        "WHERE study_id = ? AND pseudonym = ?")
_SQLITE_INSERT = ("INSERT INTO participants (study_id, study_digest, pseudonym, platform, token_hash, clip_order, "
                  "status, raw_ids, completion_code, created_at, completed_at, submitted_at) "
                  "VALUES (?, ?, ?, ?, ?, '', 'started', ?, NULL, ?, NULL, NULL)")
_SQLITE_SET_ORDER = "UPDATE participants SET clip_order = ? WHERE id = ?"
_SQLITE_SET_TOKEN = "UPDATE participants SET token_hash = ? WHERE id = ?"
_SQLITE_SET_TOKEN_AND_IDS = "UPDATE participants SET token_hash = ?, raw_ids = ? WHERE id = ?"
_SQLITE_SET_CODE = "UPDATE participants SET completion_code = ? WHERE id = ?"
_SQLITE_COMPLETE = ("UPDATE participants SET completion_code = ?, status = ?, completed_at = ?, outcome = ? "
                    "WHERE id = ?")
_SQLITE_CHECKS = "SELECT comprehension_attempts, comprehension_passed, outcome, created_at FROM participants WHERE id = ?"
_SQLITE_LABELS = ("SELECT clip, step, label, response_ms, revision FROM labels WHERE participant_id = ? "
                  "ORDER BY clip, step")


class SQLiteSessions:
    """start_session, the progress read and complete_session in plain SQL on a SQLite file,
    each one short transaction on the calling thread (the event loop).

    Why: on the ORM path each of these requests cost 1.5-3 ms of server CPU, most of it in
    the ORM and in threadpool hops that compete with the event loop for the GIL (and hold
    the SQLite writer lock while waiting for it). The business rules are the same functions
    the ORM path calls; only the reads and writes are spelled in SQL. On the event loop a
    method never waits: it returns None when this process's writer lock or this connection
    is taken, and the caller runs it again with ``wait=True`` in a worker thread, which
    waits for them. It also returns None, waiting or not, when it cannot run here at all
    (another process holds the database, a COMMIT would fsync, another process created
    the participant): the caller then takes the ORM path.

    Waiting in a thread on this same SQL, rather than falling back to the ORM whenever the
    lock is busy, matters under load: the label writer holds the lock for most of each
    second at 1,000 labels/s, and each ORM fallback cost 1.5-3 ms of CPU, which kept the
    lock busier still. Runs of bench/server.py fell into that state at random (0.55 ->
    0.65-0.88 ms of server CPU per request, steady p99 65-100 ms instead of 5-40 ms).
    """

    def __init__(self, engine: Engine) -> None:
        # never wait for another process (busy_timeout 0): the ORM path waits instead
        self._conn = open_sqlite_connection(engine, busy_timeout_ms=0)
        self._conn.execute("PRAGMA wal_autocheckpoint=0")  # checkpoints are left to the threads' connections
        self._commit_ok = self._conn.execute("PRAGMA synchronous").fetchone()[0] <= 1
        self._write_lock = write_lock(engine) or threading.Lock()
        #: this connection is used by one thread at a time (tests run several event loops)
        self._conn_lock = threading.Lock()
        columns = Participant.__table__.c
        # values stored and read exactly as the ORM stores and reads them
        self._timestamp = columns.created_at.type.dialect_impl(engine.dialect).bind_processor(engine.dialect)
        self._read_timestamp = columns.created_at.type.dialect_impl(engine.dialect).result_processor(
            engine.dialect, None)
        json_type = columns.raw_ids.type.dialect_impl(engine.dialect)
        self._dump_json = json_type.bind_processor(engine.dialect)
        self._load_json = json_type.result_processor(engine.dialect, None)

    def start(self, rs: RunningStudy, platform: str, ids: dict,
              presented_token: str | None = None, *, wait: bool = False) -> tuple[dict, bool] | None:
        """(SessionStarted body, created) like start_session + the progress read; None: use the ORM path.

        Raises PreviewForbidden, SessionConflict and ValueError as start_session does.
        """
        request = session_request(rs, platform, ids, presented_token)

        def work(conn: sqlite3.Connection):
            row = conn.execute(_SQLITE_BY_PSEUDONYM, (rs.study.id, request.pseudonym)).fetchone()
            if row is not None:
                participant_id, stored_platform, status, order, raw_ids, stored_token_hash = row
                raw_ids = self._load_json(raw_ids)
                resumed = resumed_raw_ids(status, stored_platform, raw_ids, stored_token_hash, request)
                if resumed is None:
                    conn.execute(_SQLITE_SET_TOKEN, (request.token_hash, participant_id))
                else:
                    conn.execute(_SQLITE_SET_TOKEN_AND_IDS,
                                 (request.token_hash, self._dump_json(resumed), participant_id))
                created = False
            else:
                participant_id = conn.execute(_SQLITE_INSERT, (
                    rs.study.id, rs.digest, request.pseudonym, platform, request.token_hash,
                    self._dump_json(request.raw_ids), self._timestamp(utcnow()))).lastrowid
                order, status = clip_order_text(rs, participant_id), "started"
                conn.execute(_SQLITE_SET_ORDER, (order, participant_id))
                created = True
            body = self._progress(conn, rs, participant_id, request.pseudonym, status, order)
            return {**body, "token": request.token}, created

        return self._write(work, wait)

    def progress(self, rs: RunningStudy, token: str | None, *, wait: bool = False) -> dict | None:
        """The GET /api/session body, or None when the connection is busy; Unauthenticated without a participant."""
        if not self._conn_lock.acquire(blocking=wait):
            return None
        try:
            conn = self._conn
            conn.execute("BEGIN")
            try:
                who = self._participant(conn, rs, token)
                return self._progress(conn, rs, who[0], who[1], who[3], who[4])
            finally:
                conn.execute("COMMIT")
        finally:
            self._conn_lock.release()

    def complete(self, rs: RunningStudy, token: str | None, *, wait: bool = False) -> dict | None:
        """The POST /api/complete body like complete_session, or None: use the ORM path.

        Raises Unauthenticated without a participant, SessionConflict while labels are missing.
        """

        def work(conn: sqlite3.Connection):
            participant_id, name, platform, status, _order, code, raw_ids = self._participant(conn, rs, token)
            attempts, passed, outcome, created_at = conn.execute(_SQLITE_CHECKS, (participant_id,)).fetchone()
            if outcome != "screened_out":
                labels = label_dicts(conn.execute(_SQLITE_LABELS, (participant_id,)))
                now = utcnow()
                new_code, new_status, outcome = completion_of(rs, platform, name, status, code, outcome, attempts,
                                                              passed, self._read_timestamp(created_at), labels, now)
                if status == "started":
                    conn.execute(_SQLITE_COMPLETE, (new_code, new_status, self._timestamp(now), outcome,
                                                    participant_id))
                elif new_code != code:
                    conn.execute(_SQLITE_SET_CODE, (new_code, participant_id))
                code, status = new_code, new_status
            return {"completion_code": code, "status": status, "outcome": outcome,
                    "submit": submit_instructions(rs, platform, self._load_json(raw_ids), code, outcome)}

        return self._write(work, wait)

    def _participant(self, conn: sqlite3.Connection, rs: RunningStudy, token: str | None) -> tuple:
        """The caller's participants row (as _SQLITE_BY_TOKEN selects it); Unauthenticated if none."""
        row = None
        if token and len(token) <= 128:
            row = conn.execute(_SQLITE_BY_TOKEN, (token_hash(token), rs.study.id)).fetchone()
        if row is None:
            raise Unauthenticated()
        return row

    @staticmethod
    def _progress(conn: sqlite3.Connection, rs: RunningStudy, participant_id: int, name: str, status: str,
                  order_text: str) -> dict:
        """The SessionOut body, as the ORM path's labels_of + next_action give it."""
        return progress_body(rs, name, status, order_text,
                             label_dicts(conn.execute(_SQLITE_LABELS, (participant_id,))))

    def _write(self, work, wait: bool = False):
        """``work(conn)`` in one BEGIN IMMEDIATE ... COMMIT under the writer lock; None if that would
        wait for this process's writer lock or this connection (unless ``wait``), or cannot run here.

        An exception from ``work`` rolls back and propagates.
        """
        if not self._commit_ok or not self._write_lock.acquire(blocking=wait):
            return None
        try:
            if not self._conn_lock.acquire(blocking=wait):
                return None
            try:
                conn = self._conn
                try:
                    conn.execute("BEGIN IMMEDIATE")
                except sqlite3.OperationalError:  # "database is locked": another process is writing
                    return None
                try:
                    with traced("session_sql", work=work.__qualname__.split(".")[1]):
                        outcome = work(conn)
                        conn.execute("COMMIT")
                except sqlite3.IntegrityError:  # another process created this participant: the ORM path resumes it
                    rollback(conn)
                    return None
                except BaseException:
                    rollback(conn)
                    raise
                return outcome
            finally:
                self._conn_lock.release()
        finally:
            self._write_lock.release()

    def close(self) -> None:
        with self._conn_lock:
            self._conn.close()


_SQLITE_SESSIONS = PerSQLiteFile(SQLiteSessions)


def sqlite_sessions(engine: Engine) -> SQLiteSessions | None:
    """The SQL session path of a SQLite file ``engine`` (made on first use); None for other databases.

    Its connection closes when the engine is disposed or garbage-collected.
    """
    return _SQLITE_SESSIONS.get(engine)


def _psycopg(sql: str) -> str:
    """A SQLiteSessions statement with psycopg's placeholders: the same SQL on both databases where it can be."""
    return sql.replace("?", "%s")


#: PostgresSessions' statements: SQLiteSessions' own where PostgreSQL reads them the same, and
#: a row lock where SQLite's BEGIN IMMEDIATE already excludes every other writer
#: a new participant of this identity with its clip order, in one statement: (id, true, clip_order); or
#: (id, false, NULL) when the identity has one (then a transaction resumes it); no row when another worker
#: inserted it concurrently (then this runs again and finds it). The id is drawn only for a new participant,
#: so resumes leave no gaps: clip orders cycle by id (``orders``: RunningStudy.clip_orders as stored).
_POSTGRES_INSERT_NEW = """
WITH found AS (
    SELECT id FROM participants WHERE study_id = %(study)s AND pseudonym = %(pseudonym)s
), fresh AS (
    SELECT nextval(pg_get_serial_sequence('participants', 'id'))::int AS id WHERE NOT EXISTS (SELECT FROM found)
), inserted AS (
    INSERT INTO participants (id, study_id, study_digest, pseudonym, platform, token_hash, clip_order, status,
                              raw_ids, created_at)
    SELECT id, %(study)s, %(digest)s, %(pseudonym)s, %(platform)s, %(token_hash)s,
           (%(orders)s::text[])[(id - 1) %% cardinality(%(orders)s::text[]) + 1], 'started', %(raw_ids)s, %(now)s
    FROM fresh
    ON CONFLICT (study_id, pseudonym) DO NOTHING
    RETURNING id, clip_order
)
SELECT id, true, clip_order FROM inserted
UNION ALL
SELECT id, false, NULL FROM found
"""
_POSTGRES_BY_PSEUDONYM = _psycopg(_SQLITE_BY_PSEUDONYM) + " FOR UPDATE"
_POSTGRES_SET_TOKEN = _psycopg(_SQLITE_SET_TOKEN)
_POSTGRES_SET_TOKEN_AND_IDS = _psycopg(_SQLITE_SET_TOKEN_AND_IDS)
_POSTGRES_LABELS = _psycopg(_SQLITE_LABELS)
#: the completing participant, locked: the labels' statements share-lock it (labels.POSTGRES_SAVE), so this
#: waits for every label group holding it to commit, and the labels read next include them all
_POSTGRES_COMPLETING = ("SELECT id, pseudonym, platform, status, completion_code, raw_ids, comprehension_attempts, "
                        "comprehension_passed, outcome, created_at FROM participants "
                        "WHERE token_hash = %s AND study_id = %s FOR UPDATE")
_POSTGRES_FINISH = ("UPDATE participants SET completion_code = %s, status = %s, outcome = %s, "
                    "completed_at = COALESCE(completed_at, %s) WHERE id = %s")
#: GET /api/session in one statement (one snapshot): the participant and its labels, if any
_POSTGRES_PROGRESS = ("SELECT p.pseudonym, p.status, p.clip_order, l.clip, l.step, l.label, l.response_ms, "
                      "l.revision FROM participants p LEFT JOIN labels l ON l.participant_id = p.id "
                      "WHERE p.token_hash = %s AND p.study_id = %s ORDER BY l.clip, l.step")


class PostgresSessions:
    """start_session, the progress read and complete_session in plain SQL on PostgreSQL, on the event loop.

    The same business rules as the ORM path and SQLiteSessions (session_request,
    resumed_raw_ids, completion_of, progress_body), the same statements where the
    dialects allow, on one psycopg async connection per worker (labels.PostgresConnection:
    one transaction at a time, replaced once if PostgreSQL broke it). A new participant is
    one statement; a resume and a completion are one transaction each; GET /api/session is
    one statement. No pipeline mode: for these few statements it cost twice the CPU of
    plain round trips (0.38-0.53 against 0.26 ms per completion, measured on this machine).

    Why: through the ORM in a worker thread a session start or completion was about
    seven round trips, each a GIL hand-off between the thread and the event loop; a
    profile of 2 workers at 200 participants put 35-49 % of the workers' samples there.
    """

    def __init__(self, conninfo: str) -> None:
        self._connection = PostgresConnection(conninfo)

    @classmethod
    def for_engine(cls, engine: Engine) -> PostgresSessions | None:
        """The session path of a ``postgresql+psycopg`` engine's database; None for any other."""
        conninfo = postgres_conninfo(engine)
        return None if conninfo is None else cls(conninfo)

    async def start(self, rs: RunningStudy, platform: str, ids: dict,
                    presented_token: str | None = None) -> tuple[dict, bool]:
        """(SessionStarted body, created), as start_session + the progress read give them.

        Raises PreviewForbidden, SessionConflict and ValueError as start_session does.
        """
        from psycopg.types.json import Json

        request = session_request(rs, platform, ids, presented_token)

        async def work(conn) -> tuple[dict, bool]:
            params = {"study": rs.study.id, "digest": rs.digest, "pseudonym": request.pseudonym, "platform": platform,
                      "token_hash": request.token_hash, "orders": self._orders(rs), "raw_ids": Json(request.raw_ids),
                      "now": utcnow()}
            for _attempt in range(2):
                row = await (await conn.execute(_POSTGRES_INSERT_NEW, params)).fetchone()
                if row is not None:
                    break
            else:
                raise SessionConflict("this participant is being created by another request; try again")
            if row[1]:
                return {**progress_body(rs, request.pseudonym, "started", row[2], []), "token": request.token}, True
            return await self._resume(conn, rs, request)

        return await self._connection.run(work)

    async def _resume(self, conn, rs: RunningStudy, request: SessionRequest) -> tuple[dict, bool]:
        """start's answer for an identity that has a participant: one transaction, its row locked."""
        from psycopg.types.json import Json

        async with conn.transaction():
            row = await (await conn.execute(_POSTGRES_BY_PSEUDONYM, (rs.study.id, request.pseudonym))).fetchone()
            if row is None:  # removed since
                raise SessionConflict("this participant is being created by another request; try again")
            participant_id, stored_platform, status, order, raw_ids, stored_token_hash = row
            # the same token: this request's own start, committed before the connection broke
            # (PostgresConnection.run's retry)
            created = stored_token_hash == request.token_hash
            if not created:
                resumed = resumed_raw_ids(status, stored_platform, raw_ids, stored_token_hash, request)
                if resumed is None:
                    await conn.execute(_POSTGRES_SET_TOKEN, (request.token_hash, participant_id))
                else:
                    await conn.execute(_POSTGRES_SET_TOKEN_AND_IDS, (request.token_hash, Json(resumed), participant_id))
            labels = label_dicts(await (await conn.execute(_POSTGRES_LABELS, (participant_id,))).fetchall())
        return {**progress_body(rs, request.pseudonym, status, order, labels), "token": request.token}, created

    @staticmethod
    def _orders(rs: RunningStudy) -> list[str]:
        """The study's clip orders as clip_order_text stores them, by (arrival - 1) % their number."""
        return [clip_order_text(rs, arrival) for arrival in range(1, len(rs.clip_orders) + 1)]

    async def progress(self, rs: RunningStudy, token: str | None) -> dict:
        """The GET /api/session body; Unauthenticated without a participant."""
        if not token or len(token) > 128:
            raise Unauthenticated()

        async def work(conn) -> list[tuple]:
            return await (await conn.execute(_POSTGRES_PROGRESS, (token_hash(token), rs.study.id))).fetchall()

        rows = await self._connection.run(work)
        if not rows:
            raise Unauthenticated()
        name, status, order = rows[0][:3]
        return progress_body(rs, name, status, order, label_dicts(r[3:] for r in rows if r[3] is not None))

    async def complete(self, rs: RunningStudy, token: str | None) -> dict:
        """The POST /api/complete body, as complete_session gives it.

        Raises Unauthenticated without a participant, SessionConflict while labels are missing.
        """
        if not token or len(token) > 128:
            raise Unauthenticated()

        async def work(conn) -> dict:
            async with conn.transaction():
                row = await (await conn.execute(_POSTGRES_COMPLETING, (token_hash(token), rs.study.id))).fetchone()
                if row is None:
                    raise Unauthenticated()
                participant_id, name, platform, status, code, raw_ids, attempts, passed, outcome, created_at = row
                labels = []
                if outcome != "screened_out":
                    labels = label_dicts(await (await conn.execute(_POSTGRES_LABELS, (participant_id,))).fetchall())
                now = utcnow()
                done = completion_of(rs, platform, name, status, code, outcome, attempts, passed, created_at,
                                     labels, now)
                if done != (code, status, outcome):
                    await conn.execute(_POSTGRES_FINISH, (*done, now, participant_id))
            code, status, outcome = done
            return {"completion_code": code, "status": status, "outcome": outcome,
                    "submit": submit_instructions(rs, platform, raw_ids, code, outcome)}

        return await self._connection.run(work)

    async def close(self) -> None:
        await self._connection.close()


def has_taken_part(db: Session, rs: RunningStudy, platform: str, ids: dict) -> bool:
    """True when this platform identity already finished the study under another assignment,
    so a new session would be refused: the entry page says so before the consent form."""
    identity, assignment = identity_of(platform, ids, rs.one_session_per_worker)
    row = db.execute(
        select(Participant.status, Participant.platform, Participant.raw_ids)
        .where(Participant.study_id == rs.study.id, Participant.pseudonym == pseudonym(rs.pseudonym_secret, identity))
    ).first()
    if row is None or row.status not in FINISHED:
        return False
    # The page carries no session token, so only the platform's full identity resumes here.
    request = SessionRequest(pseudonym="", platform=platform, assignment=assignment,
                             raw_ids={k: ids[k] for k in RAW_ID_FIELDS if ids.get(k)}, token="", token_hash="")
    try:
        resumed_raw_ids(row.status, row.platform, row.raw_ids or {}, "", request)
    except SessionConflict:
        return True
    return False
