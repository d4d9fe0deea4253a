"""Participant sessions: start or resume, read progress, complete, mark submitted."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Response
from fastapi.routing import APIRoute
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from app.api.deps import UNAUTHENTICATED, CurrentParticipantDep, RunningStudyDep, SessionTokenHeader
from app.api.asgi import read_body, replay_receive, send_json, token_and_content_type
from app.api.schemas import (CompleteOut, PlaybackFailureIn, PlaybackFailureOut, SessionCreate, SessionOut,
                             SessionStarted, SubmittedOut)
from app.core.db import SessionDep
from app.services.labels import Unauthenticated
from app.services.participants import (
    PreviewForbidden, SessionConflict, complete_session, current_participant, labels_of, mark_submitted,
    record_playback_failure, sqlite_sessions, start_session,
)
from app.services.limits import client_address, platform_id_key
from app.services.study import RunningStudy


#: (endpoint name, method) of the requests SessionRoute answers itself
FAST_PATHS = frozenset({("create_session", "POST"), ("read_session", "GET"), ("complete", "POST")})


class SessionRoute(APIRoute):
    """POST /api/sessions, GET /api/session and POST /api/complete answered without FastAPI's
    per-request machinery, in plain SQL on the event loop: on a SQLite file by
    app.services.participants.SQLiteSessions, on PostgreSQL by PostgresSessions (which the
    lifespan starts; an app served without its lifespan runs the endpoints' own service
    calls in one threadpool call on one Session). POST /api/sessions passes the session
    start limits (app.services.limits) first, on every database.

    Through FastAPI these cost 1.5-3 ms of server CPU each (dependency solving, response
    validation, the ORM, threadpool hops that compete with the event loop for the GIL and
    delay the label PUTs). This route answers a well-formed request itself with the
    bodies and statuses the endpoints below give. Everything else (a body that fails
    validation, an over-long token header, a busy SQLite database) goes to FastAPI's
    own handler, so errors and the OpenAPI schema stay FastAPI's.
    """

    async def handle(self, scope, receive, send) -> None:
        if self.name == "create_session" and scope["method"] == "POST":
            return await self._create(scope, receive, send)
        state = scope["app"].state
        sessions = sqlite_sessions(state.engine)
        postgres = state.postgres_sessions
        if (self.name, scope["method"]) not in FAST_PATHS or (sessions is None and not _on_postgres(state)):
            return await super().handle(scope, receive, send)
        rs: RunningStudy = state.running_study
        token, content_type = token_and_content_type(scope)
        if token is not None and len(token) > 128:  # FastAPI's 422 for the header
            return await super().handle(scope, receive, send)
        try:
            if postgres is not None:
                outcome = await (postgres.complete(rs, token) if self.name == "complete"
                                 else postgres.progress(rs, token))
            elif sessions is None:
                outcome = await run_in_threadpool(_progress_or_complete, state.sessionmaker, rs, token,
                                                  self.name == "complete")
            else:
                method = sessions.progress if self.name == "read_session" else sessions.complete
                outcome = method(rs, token)
                if outcome is None:  # the writer lock or the connection is taken: wait for it in a thread
                    outcome = await run_in_threadpool(method, rs, token, wait=True)
        except Unauthenticated:
            return await send_json(send, 401, {"detail": UNAUTHENTICATED})
        except SessionConflict as e:
            return await send_json(send, 409, {"detail": str(e)})
        if outcome is None:
            return await super().handle(scope, receive, send)
        await send_json(send, 200, outcome)

    async def _create(self, scope, receive, send) -> None:
        """POST /api/sessions on every database: the start limits first, then the SQLite fast path or FastAPI."""
        body, interrupted = await read_body(receive)
        if interrupted is not None:  # client gone: let FastAPI deal with it
            return await super().handle(scope, replay_receive(body, interrupted, receive), send)
        token, content_type = token_and_content_type(scope)
        request = None
        if content_type == b"application/json":
            try:
                request = SessionCreate.model_validate_json(body)
            except ValidationError:
                pass
        person = platform_id_key(request.platform, request.platform_ids()) if request is not None else None
        wait = scope["app"].state.session_limits.check(client_address(scope), person)
        if wait:
            return await send_json(send, 429, {"detail": f"too many sessions started; retry in {wait} s"},
                                   headers=((b"retry-after", str(wait).encode()),))
        state = scope["app"].state
        sessions = sqlite_sessions(state.engine)
        postgres = state.postgres_sessions
        if (request is None or (token is not None and len(token) > 128)
                or (sessions is None and not _on_postgres(state))):
            return await super().handle(scope, replay_receive(body, None, receive), send)
        rs: RunningStudy = state.running_study
        try:
            if postgres is not None:
                outcome = await postgres.start(rs, request.platform, request.platform_ids(), token)
            elif sessions is None:
                outcome = await run_in_threadpool(_start_in_session, state.sessionmaker, rs, request, token)
            else:
                ids = request.platform_ids()
                outcome = sessions.start(rs, request.platform, ids, token)
                if outcome is None:  # the writer lock or the connection is taken: wait for it in a thread
                    outcome = await run_in_threadpool(sessions.start, rs, request.platform, ids, token, wait=True)
        except PreviewForbidden as e:
            return await send_json(send, 403, {"detail": str(e)})
        except SessionConflict as e:
            return await send_json(send, 409, {"detail": str(e)})
        except ValueError as e:
            return await send_json(send, 422, {"detail": str(e)})
        if outcome is None:
            return await super().handle(scope, replay_receive(body, None, receive), send)
        started, created = outcome
        await send_json(send, 201 if created else 200, started)


def _on_postgres(state) -> bool:
    return state.engine.dialect.name == "postgresql"


def _start_in_session(sessionmaker, rs: RunningStudy, request: SessionCreate, token: str | None) -> tuple[dict, bool]:
    with sessionmaker() as db:
        return _start(db, rs, request, token)


def _progress_or_complete(sessionmaker, rs: RunningStudy, token: str | None, complete_it: bool) -> dict:
    """GET /api/session's body, or POST /api/complete's (``complete_it``), on a Session of its own."""
    with sessionmaker() as db:
        who = current_participant(db, rs, token)
        if who is None:
            raise Unauthenticated()
        if complete_it:
            return complete_session(db, rs, who)
        return _progress(db, rs, who.id, who.pseudonym, who.status, who.clip_order)


router = APIRouter(prefix="/api", tags=["sessions"], route_class=SessionRoute)
#: the label mode's own session endpoints (app.modes.label mounts them): its completion and the clips' failures
label_router = APIRouter(prefix="/api", tags=["sessions"], route_class=SessionRoute)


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
             responses={200: {"description": "resumed an existing session"}, 403: {}, 409: {},
                        429: {"description": "too many sessions started by this client or for this platform ID"}})
def create_session(body: SessionCreate, db: SessionDep, rs: RunningStudyDep, response: Response,
                   x_session_token: SessionTokenHeader = None) -> dict:
    """Start a session (201), or resume one (200, with a new token) when the request proves it is
    the session's: its X-Session-Token, or the platform's full identity (same person and same
    assignment / Prolific session). Any other request for an existing participant is a 409."""
    try:
        started, created = _start(db, rs, body, x_session_token)
    except PreviewForbidden as e:
        raise HTTPException(status_code=403, detail=str(e)) from None
    except SessionConflict as e:
        raise HTTPException(status_code=409, detail=str(e)) from None
    except ValueError as e:
        raise HTTPException(status_code=422, detail=str(e)) from None
    if not created:
        response.status_code = 200
    return started


def _start(db, rs: RunningStudy, body: SessionCreate, token: str | None) -> tuple[dict, bool]:
    """(the SessionStarted body, created) of start_session: PreviewForbidden, SessionConflict or ValueError."""
    started = start_session(db, rs, body.platform, body.platform_ids(), token)
    p = started.participant
    order = [int(c) for c in p.clip_order.split("-")]
    return {**_progress(db, rs, p.id, p.pseudonym, p.status, order), "token": started.token}, started.created


@router.get("/session", response_model=SessionOut, responses={401: {}})
def read_session(who: CurrentParticipantDep, db: SessionDep, rs: RunningStudyDep) -> dict:
    return _progress(db, rs, who.id, who.pseudonym, who.status, who.clip_order)


@label_router.post("/complete", response_model=CompleteOut, responses={401: {}, 409: {}})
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


@label_router.post("/playback-failures", status_code=201, response_model=PlaybackFailureOut,
             responses={200: {"description": "already recorded", "model": PlaybackFailureOut}, 401: {}, 404: {}})
def playback_failure(body: PlaybackFailureIn, who: CurrentParticipantDep, db: SessionDep, rs: RunningStudyDep,
                     response: Response) -> dict:
    """The page could not play this action's clip and stopped the study with an apology: record it
    (201; 200 if it was already recorded) so the researcher sees which clip failed for whom."""
    if (body.clip, body.step) not in rs.actions:
        raise HTTPException(status_code=404, detail=f"clip {body.clip} has no step {body.step}")
    recorded = record_playback_failure(db, who, body.clip, body.step, body.reason)
    if not recorded:
        response.status_code = 200
    return {"recorded": recorded}
