"""The teach mode's participant API: start the learner, read the move to answer, answer it, complete."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Header, HTTPException, Request
from fastapi.responses import FileResponse, JSONResponse
from markupsafe import Markup

from app.api.asgi import FastPostRoute
from app.api.deps import CurrentParticipantDep, require_admin, status_of
from app.api.schemas import CompleteOut, TeachAnswerIn, TeachStateOut
from app.core.db import SessionDep
from app.core.outputs import TEACH_REPORT_SUBDIR, latest_output_dir, latest_output_file
from app.services import teach as service
from app.services.stores.base import LabelStore
from app.services.teach import TeachConflict, TeachRuntime


class TeachRoute(FastPostRoute):
    """POST /api/teach/answer through :class:`app.api.asgi.FastPostRoute` (:func:`answered`)."""

    fast = {"answer": (TeachAnswerIn, lambda state, token, body: answered(state.stores.labels, state.runtime,
                                                                         token, body))}


async def answered(store: LabelStore, rt: TeachRuntime, token: str | None, body: TeachAnswerIn) -> tuple[int, dict]:
    """(status, body) of POST /api/teach/answer: 200 with the state once committed, 401, 409 or 422."""
    return await status_of(store.save_answer(rt, token, body.episode, body.step, body.answer, body.response_ms,
                                             answered_early=body.answered_early, page_hidden=body.page_hidden),
                           TeachConflict)


router = APIRouter(prefix="/api/teach", tags=["teach"], route_class=TeachRoute)


async def get_teach_runtime(request: Request) -> TeachRuntime:
    """The running teach study's runtime (app.modes.teach mounts these routers in teach studies only)."""
    return request.app.state.runtime


TeachRuntimeDep = Annotated[TeachRuntime, Depends(get_teach_runtime)]
SessionToken = Annotated[str | None, Header(alias="X-Session-Token", max_length=128)]


def _conflict(e: Exception) -> HTTPException:
    return HTTPException(status_code=409, detail=str(e))


@router.post("/session", response_model=TeachStateOut, responses={401: {}})
def begin(who: CurrentParticipantDep, db: SessionDep, rt: TeachRuntimeDep) -> dict:
    """Create the participant's learner (once; again returns the same one) and show the first move."""
    return service.begin(db, rt, who)


@router.get("/session", response_model=TeachStateOut, responses={401: {}, 409: {}})
def read(who: CurrentParticipantDep, db: SessionDep, rt: TeachRuntimeDep) -> dict:
    """The move to answer now, progress and the returns so far (a reload resumes here)."""
    try:
        return service.state(db, rt, who)
    except TeachConflict as e:
        raise _conflict(e) from None


@router.post("/answer", response_model=None,
             responses={200: {"model": TeachStateOut}, 401: {}, 409: {}, 422: {}})
async def answer(body: TeachAnswerIn, request: Request, rt: TeachRuntimeDep,
                 x_session_token: SessionToken = None) -> JSONResponse:
    """Answer the current move: 200 only once the answer is committed. 409 for another step.

    The body is TeachStateOut, built by the service in that shape and sent as it is
    (validating the 37 returns again cost more than the learner's step).
    """
    status, out = await answered(request.app.state.stores.labels, rt, x_session_token, body)
    return JSONResponse(out, status_code=status)


@router.post("/complete", response_model=CompleteOut, responses={401: {}, 409: {}})
def complete(who: CurrentParticipantDep, db: SessionDep, rt: TeachRuntimeDep) -> dict:
    """409 until every taught episode is answered; then the completion code and how to submit."""
    try:
        return service.complete(db, rt, who)
    except TeachConflict as e:
        raise _conflict(e) from None


# ---------------------------------------------------------------- admin: the dashboard's teach panel
admin_router = APIRouter(prefix="/admin/teach", tags=["teach"], dependencies=[Depends(require_admin)])
#: the report files the dashboard links to (written by clear-study teach-report)
REPORT_FILES = ("report.md", "report.json", "learning_curves.png", "counterfactual.png")


def _latest_report(request: Request) -> Path | None:
    return latest_output_dir(Path(request.app.state.settings.DATA_DIR) / TEACH_REPORT_SUBDIR, "report.json")


@admin_router.get("/report/{name}", include_in_schema=False)
def latest_report_file(request: Request, name: str) -> FileResponse:
    """One file of the latest teach report."""
    path = latest_output_file(Path(request.app.state.settings.DATA_DIR) / TEACH_REPORT_SUBDIR, "report.json", REPORT_FILES, name)
    if path is None:
        raise HTTPException(status_code=404, detail=f"no {name!r} in the latest teach report")
    return FileResponse(path)


def teach_panel(request: Request, include_debug: bool) -> dict:
    """What templates/admin/_teach.html shows: every session's returns and the latest teach report."""
    with request.app.state.sessionmaker() as db:
        rows = service.dashboard_sessions(db, include_debug, request.app.state.running_study.study.id)
    # the sparklines are built from numbers only (app.services.teach.returns_sparkline)
    panel: dict[str, Any] = {"sessions": [{**row, "svg": Markup(row["svg"])} for row in rows], "latest": None}
    directory = _latest_report(request)
    if directory is not None:
        try:
            report = json.loads((directory / "report.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return panel
        panel["latest"] = {"run": directory.name, "feedback": report["pooled"]["feedback"],
                           "learners": report["counterfactual"]["learners"],
                           "files": [(name, f"/admin/teach/report/{name}") for name in REPORT_FILES]}
    return panel

