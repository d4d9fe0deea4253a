"""Participant sessions: start or resume, read progress, complete, mark submitted."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Response

from app.api.deps import CurrentParticipantDep, RunningStudyDep
from app.api.schemas import CompleteOut, SessionCreate, SessionOut, SessionStarted, SubmittedOut
from app.core.db import SessionDep
from app.services.participants import (
    PreviewForbidden, SessionConflict, complete_session, labels_of, mark_submitted,
    start_session,
)
from app.services.study import RunningStudy

router = APIRouter(prefix="/api", tags=["sessions"])


def _progress(db, rs: RunningStudy, participant_id: int, pseudonym: str, status: str, order: list[int]) -> dict:
    labels = labels_of(db, participant_id)
    return {
        "participant": pseudonym,
        "status": status,
        "clip_order": order,
        "labels": labels,
        "next": rs.next_action(order, {(lab["clip"], lab["step"]) for lab in labels}),
    }


@router.post("/sessions", status_code=201, response_model=SessionStarted,
             responses={200: {"description": "resumed an existing session"}, 403: {}, 409: {}})
def create_session(body: SessionCreate, db: SessionDep, rs: RunningStudyDep, response: Response) -> dict:
    """Start a session (201), or resume the same platform identity's session (200) with a new token."""
    try:
        started = start_session(db, rs, body.platform, body.platform_ids())
    except PreviewForbidden as e:
        raise HTTPException(status_code=403, detail=str(e)) from None
    except SessionConflict as e:
        raise HTTPException(status_code=409, detail=str(e)) from None
    if not started.created:
        response.status_code = 200
    p = started.participant
    order = [int(c) for c in p.clip_order.split("-")]
    return {**_progress(db, rs, p.id, p.pseudonym, p.status, order), "token": started.token}


@router.get("/session", response_model=SessionOut, responses={401: {}})
def read_session(who: CurrentParticipantDep, db: SessionDep, rs: RunningStudyDep) -> dict:
    return _progress(db, rs, who.id, who.pseudonym, who.status, who.clip_order)


@router.post("/complete", response_model=CompleteOut, responses={401: {}, 409: {}})
def complete(who: CurrentParticipantDep, db: SessionDep, rs: RunningStudyDep) -> dict:
    """409 until every action has a committed label; then the completion code and how to submit."""
    try:
        return complete_session(db, rs, who)
    except SessionConflict as e:
        raise HTTPException(status_code=409, detail=str(e)) from None


@router.post("/submitted", response_model=SubmittedOut, responses={401: {}, 409: {}})
def submitted(who: CurrentParticipantDep, db: SessionDep) -> dict:
    """The page calls this just before it posts to MTurk or redirects to Prolific."""
    try:
        return {"status": mark_submitted(db, who)}
    except SessionConflict as e:
        raise HTTPException(status_code=409, detail=str(e)) from None
