"""Saving a participant's answer to one action: the hot path of the server."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from app.api.asgi import read_body, replay_receive, send_body, send_json
from app.api.schemas import LabelIn, LabelOut
from app.core.security import token_hash
from app.models import FINISHED
from app.services.labels import (LabelWrite, RevisionLimit, SessionFinished, Unauthenticated, save_label,
                                 sqlite_label_writer)
from app.services.participants import current_participant
from app.services.study import RunningStudy

UNAUTHENTICATED = "missing or unknown X-Session-Token; start a session first"
FINISHED_DETAIL = "this session is completed; its labels are final"


class LabelRoute(APIRoute):
    """The label PUT, answered without FastAPI's per-request machinery (SQLite file, PostgreSQL with psycopg).

    FastAPI's request handler (Request object, exit stacks, dependency solving, pydantic
    validation, a threadpool hop) cost several times the database work of a label. This
    route handles the well-formed request by hand: ASCII-digit path parameters, a JSON
    body that LabelIn (strict) accepts, validated by pydantic from the raw bytes,
    then the same checks in the same order as ``put_label`` and the save through the
    database's group-commit writer (SQLiteLabelWriter, or the PostgresLabelWriter the
    lifespan started). Every other request (malformed, or no writer: an app served
    without its lifespan) is replayed into FastAPI's own handler, so errors and the
    OpenAPI schema are FastAPI's.
    """

    async def handle(self, scope, receive, send) -> None:
        state = scope["app"].state
        writer = ((sqlite_label_writer(state.engine) or state.postgres_label_writer)
                  if scope["method"] == "PUT" else None)
        if writer is None:
            return await super().handle(scope, receive, send)
        body, interrupted = await read_body(receive)
        if interrupted is not None:  # client gone: let FastAPI deal with it
            return await super().handle(scope, replay_receive(body, interrupted, receive), send)
        parsed = _parse_label_put(scope, body)
        if parsed is None:
            return await super().handle(scope, replay_receive(body, None, receive), send)
        clip, step, label, response_ms, token = parsed
        rs: RunningStudy = state.running_study
        if (clip, step) not in rs.actions:
            return await send_json(send, 404, {"detail": f"clip {clip} has no step {step}"})
        if label == "not_sure" and not rs.study.allow_not_sure:
            return await send_json(send, 422, {"detail": "this study does not offer 'not_sure'"})
        if not token or len(token) > 128:
            return await send_json(send, 401, {"detail": UNAUTHENTICATED})
        revision = await writer.save(LabelWrite(token_hash(token), rs.study.id, clip, step, label, response_ms,
                                                rs.max_revisions))
        if isinstance(revision, Unauthenticated):
            return await send_json(send, 401, {"detail": UNAUTHENTICATED})
        if isinstance(revision, SessionFinished):
            return await send_json(send, 409, {"detail": FINISHED_DETAIL})
        if isinstance(revision, RevisionLimit):
            return await send_json(send, 409, {"detail": str(revision)})
        # the JSONResponse body, formatted directly (label is one of LabelIn's literals: nothing to escape)
        await send_body(send, 200, b'{"clip":%d,"step":%d,"label":"%s","revision":%d}'
                    % (clip, step, label.encode(), revision))


def _parse_label_put(scope, body: bytes) -> tuple[int, int, str, int, str | None] | None:
    """(clip, step, label, response_ms, token) of a well-formed request, else None."""
    params = scope.get("path_params", {})
    clip, step = params.get("clip", ""), params.get("step", "")
    if not (clip.isascii() and clip.isdigit() and step.isascii() and step.isdigit()) or len(clip + step) > 12:
        return None
    content_type, token = None, None
    for name, value in scope["headers"]:
        if name == b"content-type":
            content_type = value
        elif name == b"x-session-token":
            token = value.decode("latin-1")
    if content_type != b"application/json":
        return None
    try:
        data = LabelIn.model_validate_json(body)  # strict: exactly what FastAPI's validation of LabelIn accepts
    except ValidationError:
        return None
    return int(clip), int(step), data.label, data.response_ms, token


router = APIRouter(prefix="/api/labels", tags=["labels"], route_class=LabelRoute)


#: documented by hand: read from request.headers, because FastAPI's per-request parameter
#: machinery was the largest single cost of this route in the event loop (cProfile)
TOKEN_HEADER_DOC = {"parameters": [{"name": "X-Session-Token", "in": "header", "required": False,
                                    "schema": {"type": "string", "maxLength": 128}}]}


@router.put("/{clip}/{step}", response_model=LabelOut, responses={401: {}, 404: {}, 409: {}, 413: {}},
            openapi_extra=TOKEN_HEADER_DOC)
async def put_label(clip: int, step: int, body: LabelIn, request: Request) -> JSONResponse:
    """Save the label; the 200 is sent only after the transaction has committed.

    The checks that need no database run on the event loop; the token lookup and
    the upsert run together in one threadpool call on one connection (each
    dependency or sync endpoint would be a thread hop of its own, measured as the
    largest cost of this route).
    """
    # (This docstring is the operation's OpenAPI description.) On a SQLite file,
    # well-formed requests are answered by LabelRoute.handle and never get here.
    rs: RunningStudy = request.app.state.running_study
    if (clip, step) not in rs.actions:
        raise HTTPException(status_code=404, detail=f"clip {clip} has no step {step}")
    if body.label == "not_sure" and not rs.study.allow_not_sure:
        raise HTTPException(status_code=422, detail="this study does not offer 'not_sure'")
    token = request.headers.get("x-session-token")
    revision = await run_in_threadpool(
        _authenticate_and_save, request.app.state.sessionmaker, rs, token, clip, step, body
    )
    return JSONResponse({"clip": clip, "step": step, "label": body.label, "revision": revision})


def _authenticate_and_save(sessionmaker, rs: RunningStudy, token: str | None, clip: int, step: int,
                           body: LabelIn) -> int:
    with sessionmaker() as db:
        who = current_participant(db, rs, token)
        if who is None:
            raise HTTPException(status_code=401, detail=UNAUTHENTICATED)
        if who.status in FINISHED:
            raise HTTPException(status_code=409, detail=FINISHED_DETAIL)
        try:
            return save_label(db, who.id, clip, step, body.label, body.response_ms,
                              max_revisions=rs.max_revisions).revision
        except RevisionLimit as e:
            raise HTTPException(status_code=409, detail=str(e)) from None
