"""Saving a participant's answer to one action: the hot path of the server."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from app.api.schemas import LabelIn, LabelOut
from app.services.labels import save_label
from app.services.participants import current_participant
from app.services.study import RunningStudy

router = APIRouter(prefix="/api/labels", tags=["labels"])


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
            raise HTTPException(status_code=401, detail="missing or unknown X-Session-Token; start a session first")
        if who.status == "submitted":
            raise HTTPException(status_code=409, detail="this session is submitted; its labels are final")
        return save_label(db, who.id, clip, step, body.label, body.response_ms).revision
