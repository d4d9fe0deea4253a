"""Creating, resuming, completing and submitting participant sessions."""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone

from sqlalchemy import func, select, text, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.core.db import write_transaction
from app.core.security import completion_code, new_session_token, pseudonym, token_hash
from app.models import Label, Participant, utcnow
from app.services.study import RunningStudy

PREVIEW_ASSIGNMENT = "ASSIGNMENT_ID_NOT_AVAILABLE"
RAW_ID_FIELDS = ("worker_id", "assignment_id", "hit_id", "turk_submit_to",
                 "prolific_pid", "study_id", "session_id", "pid")
FINISHED = ("completed", "submitted")
#: platform -> (field naming the person, field naming this assignment/session); debug has none
PERSON_AND_ASSIGNMENT_FIELDS = {
    "mturk": ("worker_id", "assignment_id"),
    "prolific": ("prolific_pid", "session_id"),
    "link": ("pid", "session_id"),
    "synthetic": ("worker_id", "session_id"),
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


def start_session(db: Session, rs: RunningStudy, platform: str, ids: dict) -> SessionStart:
    """Create a participant, or resume the one with the same platform identity.

    Raises PreviewForbidden for MTurk's preview assignment and SessionConflict when
    the worker already finished under another assignment (one session per worker).
    """
    if ids.get("assignment_id") == PREVIEW_ASSIGNMENT:
        raise PreviewForbidden("a HIT preview cannot start a session; accept the HIT first")
    identity, assignment = identity_of(platform, ids, rs.one_session_per_worker)
    name = pseudonym(rs.pseudonym_secret, identity)
    raw = {k: ids[k] for k in RAW_ID_FIELDS if ids.get(k)}
    token = new_session_token()
    for _attempt in range(2):  # a concurrent first request for the same identity -> resume it
        with write_transaction(db):
            existing = db.execute(
                select(Participant).where(Participant.study_id == rs.study.id, Participant.pseudonym == name)
            ).scalar_one_or_none()
            if existing is not None:
                _check_may_resume(existing, assignment, rs.one_session_per_worker)
                existing.token_hash = token_hash(token)
                if existing.status not in FINISHED:
                    existing.raw_ids = {**existing.raw_ids, **raw}  # a new assignment is where to submit
                return SessionStart(existing, token, created=False)
            participant = Participant(
                study_id=rs.study.id, study_digest=rs.digest, pseudonym=name, platform=platform,
                token_hash=token_hash(token), clip_order="", status="started", raw_ids=raw,
            )
            db.add(participant)
            try:
                db.flush()
            except IntegrityError:
                db.rollback()
                continue
            participant.clip_order = "-".join(map(str, rs.order_for(participant.id)))
            return SessionStart(participant, token, created=True)
    raise SessionConflict("this participant is being created by another request; try again")


def _check_may_resume(p: Participant, assignment: str | None, one_session: bool) -> None:
    """A finished participant may come back only under the assignment they finished (a reload)."""
    finished_under = p.raw_ids.get(PERSON_AND_ASSIGNMENT_FIELDS.get(p.platform, (None, ""))[1])
    if p.status in FINISHED and one_session and assignment and finished_under not in (None, assignment):
        raise SessionConflict("you have already taken part in this study; thank you! Please return this HIT")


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
        n = db.execute(select(func.count()).select_from(Label).where(Label.participant_id == who.id)).scalar_one()
        if n < rs.n_actions:
            raise SessionConflict(f"{n} of {rs.n_actions} actions are labelled; label them all first")
        p = db.get(Participant, who.id)
        if p.completion_code is None:
            p.completion_code = (rs.study.platforms.prolific_completion_code if p.platform == "prolific"
                                 else completion_code(rs.pseudonym_secret, p.pseudonym))
        if p.status == "started":
            p.status, p.completed_at = "completed", utcnow()
        code, platform, raw = p.completion_code, p.platform, dict(p.raw_ids)
    return {"completion_code": code, "status": p.status, "submit": submit_instructions(platform, raw, code)}


def submit_instructions(platform: str, raw: dict, code: str) -> dict:
    if platform == "mturk":
        base = raw.get("turk_submit_to", "").rstrip("/")
        return {"kind": "mturk", "action": f"{base}/mturk/externalSubmit",
                "fields": {"assignmentId": raw.get("assignment_id", ""), "completionCode": code}}
    if platform == "prolific":
        return {"kind": "prolific", "redirect": f"https://app.prolific.com/submissions/complete?cc={code}"}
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


def effective_status(status: str, last_activity: datetime | None, now: datetime, abandon_minutes: int) -> str:
    """Stored status, except that a started session idle for ``abandon_minutes`` is "abandoned"."""
    if status == "started" and last_activity is not None:
        if as_utc(last_activity) < now - timedelta(minutes=abandon_minutes):
            return "abandoned"
    return status


def as_utc(t: datetime) -> datetime:
    """SQLite returns naive datetimes; everything stored is UTC."""
    return t.replace(tzinfo=timezone.utc) if t.tzinfo is None else t.astimezone(timezone.utc)
