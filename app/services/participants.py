"""The rules of participant sessions: identity, resume, completion, progress bodies and hand-offs.

Pure functions that both participant stores call (app.services.stores: SQLite and PostgreSQL,
which do the reads and writes), plus the few ORM writes off the hot path (submitted, playback
failures) and the token lookup that FastAPI's dependencies use.
"""

from __future__ import annotations

import hmac
import uuid
from dataclasses import dataclass
from datetime import datetime, timedelta, UTC
from typing import cast

from sqlalchemy import CursorResult, func, select, text, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.core.db import write_transaction
from app.core.security import check_submit_url, completion_code, new_session_token, pseudonym, token_hash
from app.models import FINISHED, Participant, PlaybackFailure, utcnow
from app.platforms import ID_KEYS, platform as platform_record
from app.services.quality import session_outcome
from app.services.study import RunningStudy

PREVIEW_ASSIGNMENT = "ASSIGNMENT_ID_NOT_AVAILABLE"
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


def identity_of(platform: str, ids: dict, one_session_per_worker: bool) -> tuple[str, str | None]:
    """(identity string that the pseudonym hashes, the assignment it is for).

    With one session per worker the identity is the person alone, so a second
    assignment finds the first session; otherwise each assignment is its own session.
    Participants without a platform ID get a random identity: they cannot resume
    from another browser, and nothing links them to anyone. Who the person is and what the
    assignment is are the platform's ``person_field`` and ``assignment_field`` (app.platforms).
    """
    record = platform_record(platform)
    person = record.person(ids)
    if not person:
        return f"{platform}:anonymous:{uuid.uuid4()}", None
    assignment = ids.get(record.assignment_field) if record.assignment_field else None
    if one_session_per_worker or not assignment:
        return f"{platform}:{person}", assignment
    return f"{platform}:{person}:{assignment}", assignment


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
                          raw_ids_of(ids), token, token_hash(token), presented)


def raw_ids_of(ids: dict) -> dict:
    """The non-empty platform IDs of a request (app.platforms.ID_KEYS), as a session stores them."""
    return {k: ids[k] for k in ID_KEYS if ids.get(k)}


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
    A platform without an assignment field (a plain link) resumes only by the token.
    """
    field = platform_record(platform).assignment_field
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
    raise SessionConflict(STARTED_ELSEWHERE if field else LINK_IN_USE)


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


def check_all_labelled(rs: RunningStudy, n_labelled: int) -> None:
    """SessionConflict (the 409 of POST /api/complete) unless every action has a label."""
    if n_labelled < rs.n_actions:
        raise SessionConflict(f"{n_labelled} of {rs.n_actions} actions are labelled; label them all first")


def completion_code_of(rs: RunningStudy, platform: str, pseudonym_: str, outcome: str) -> str:
    """The study-wide code of the ``outcome`` where the platform's ``codes_section`` names one
    (Prolific, Connect), else the participant's own (MTurk, links)."""
    section = platform_record(platform).codes_section
    if section is not None:
        return getattr(rs.study.platforms, section).codes.of(outcome)
    return completion_code(rs.pseudonym_secret, pseudonym_)


def submit_instructions(rs: RunningStudy, platform: str, raw: dict, code: str, outcome: str | None) -> dict:
    """How the page hands the finished session to the platform (its ``hand_off``): an MTurk form
    post ("mturk"), a redirect ("prolific", "connect"), a code the participant enters on the
    platform ("code") or one shown where they found the study ("link")."""
    return platform_record(platform).hand_off(rs.study.platforms, raw, code, outcome)


def mark_submitted(db: Session, who: CurrentParticipant) -> str:
    """Record that the page handed the completion to the platform; completed -> submitted."""
    with write_transaction(db):
        result = cast(CursorResult, db.execute(  # an UPDATE's result is a CursorResult, with rowcount
            update(Participant).where(Participant.id == who.id, Participant.status.in_(FINISHED))
            .values(status="submitted", submitted_at=func.coalesce(Participant.submitted_at, utcnow()))
        ))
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
    """(completion code, status, outcome) of a session after POST /api/complete.

    A screened-out session keeps what it has (its code came with the last comprehension
    answer). Otherwise SessionConflict while an action has no label; then the outcome
    (kept if already decided), the code (kept if already given) and "completed" for a
    started session. The stores write what changed.
    """
    if outcome == "screened_out":
        return code, status, outcome
    check_all_labelled(rs, len(labels))
    outcome = outcome or session_outcome(rs, labels, attempts, bool(passed), seconds_since(created_at, now))
    if code is None:
        code = completion_code_of(rs, platform, name, outcome)
    return code, "completed" if status == "started" else status, outcome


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
                             raw_ids=raw_ids_of(ids), token="", token_hash="")
    try:
        resumed_raw_ids(row.status, row.platform, row.raw_ids or {}, "", request)
    except SessionConflict:
        return True
    return False
