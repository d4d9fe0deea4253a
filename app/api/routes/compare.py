"""The compare mode's participant API: the next pair, an answer, complete (the comprehension check is
the labelling mode's, app.api.routes.checks);
and the dashboard's compare panel and report files."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Header, HTTPException, Request
from fastapi.responses import FileResponse, JSONResponse
from pydantic import BaseModel, ConfigDict, Field

from app.api.asgi import FastPostRoute
from app.api.deps import CurrentParticipantDep, require_admin, status_of
from app.api.schemas import DAY_MS, CompleteOut, JsonInteger
from app.core.db import SessionDep
from app.core.outputs import COMPARE_REPORT_SUBDIR, latest_output_dir, latest_output_file
from app.services import compare as service
from app.services.compare import CompareConflict, CompareRuntime
from app.services.stores.base import LabelStore


class CompareAnswerIn(BaseModel):
    """An answer to the pair ``seq`` the page showed."""

    model_config = ConfigDict(extra="forbid", strict=True)

    seq: JsonInteger = Field(ge=0, le=10_000, description="the pair shown (from 0)")
    choice: Literal["left", "right", "equal", "cant_tell"]
    response_ms: JsonInteger = Field(ge=0, le=DAY_MS, description="ms from the end of the longer clip to the answer")


class CompareMove(BaseModel):
    mp4: str
    webm: str
    poster: str
    #: seconds into the file where the move starts and ends
    start: float
    end: float
    #: the cells (x, y) the move starts and ends on
    from_: list[int] = Field(alias="from")
    to: list[int]
    action_name: str


class CompareClipOut(BaseModel):
    key: str
    moves: list[CompareMove]
    duration_s: float


class ComparePairOut(BaseModel):
    seq: int
    practice: bool
    left: CompareClipOut
    right: CompareClipOut
    #: no answer counts before this many ms after the pair was shown
    watch_ms: int


class CompareTrialOut(BaseModel):
    trials: int
    answered: int
    done: bool
    allow_equal: bool
    allow_cant_tell: bool
    current: ComparePairOut | None


class CompareAnswerOut(BaseModel):
    seq: int
    choice: str
    answered: int
    trials: int
    done: bool


async def shown(store: LabelStore, rt: CompareRuntime, token: str | None) -> tuple[int, dict]:
    """(status, body) of POST /api/compare/trial: 200 with the pair to answer, 401 or 409."""
    return await status_of(store.next_comparison(rt, token), CompareConflict)


async def answered(store: LabelStore, rt: CompareRuntime, token: str | None,
                   body: CompareAnswerIn) -> tuple[int, dict]:
    """(status, body) of POST /api/compare/answer: 200 once committed, 401, 409 or 422."""
    return await status_of(store.save_comparison(rt, token, body.seq, body.choice, body.response_ms), CompareConflict)


class CompareRoute(FastPostRoute):
    """POST /api/compare/trial and /answer through :class:`app.api.asgi.FastPostRoute` (:func:`shown`,
    :func:`answered`).

    Why: FastAPI's request handling was most of a pair's server CPU once the refit left the
    writer (BENCHMARKS.md, compare mode), as it had been for the teach answer.
    """

    fast = {"trial": (None, lambda state, token, _body: shown(state.stores.labels, state.runtime, token)),
            "answer": (CompareAnswerIn, lambda state, token, body: answered(state.stores.labels, state.runtime,
                                                                            token, body))}


router = APIRouter(prefix="/api/compare", tags=["compare"], route_class=CompareRoute)


async def get_compare_runtime(request: Request) -> CompareRuntime:
    """The running compare study's runtime (app.modes.compare mounts these routers in compare studies only)."""
    return request.app.state.runtime


CompareRuntimeDep = Annotated[CompareRuntime, Depends(get_compare_runtime)]
SessionToken = Annotated[str | None, Header(alias="X-Session-Token", max_length=128)]


@router.post("/trial", response_model=None,
             responses={200: {"model": CompareTrialOut}, 401: {}, 409: {}})
async def trial(request: Request, rt: CompareRuntimeDep, x_session_token: SessionToken = None) -> JSONResponse:
    """The pair to answer now (chosen and stored when first asked for; asked again, the same pair)."""
    status, out = await shown(request.app.state.stores.labels, rt, x_session_token)
    return JSONResponse(out, status_code=status)


@router.post("/answer", response_model=None,
             responses={200: {"model": CompareAnswerOut}, 401: {}, 409: {}, 422: {}})
async def answer(body: CompareAnswerIn, request: Request, rt: CompareRuntimeDep,
                 x_session_token: SessionToken = None) -> JSONResponse:
    """Answer pair ``seq``: 200 only once committed; 409 before both clips have played, or for another pair."""
    status, out = await answered(request.app.state.stores.labels, rt, x_session_token, body)
    return JSONResponse(out, status_code=status)


@router.post("/complete", response_model=CompleteOut, responses={401: {}, 409: {}})
def complete(who: CurrentParticipantDep, db: SessionDep, rt: CompareRuntimeDep) -> dict:
    """409 until every pair is answered; then the completion code and how to submit."""
    try:
        return service.complete(db, rt, who)
    except CompareConflict as e:
        raise HTTPException(status_code=409, detail=str(e)) from None


# ---------------------------------------------------------------- admin: the dashboard's compare panel
admin_router = APIRouter(prefix="/admin/compare", tags=["compare"], dependencies=[Depends(require_admin)])
#: the report files the dashboard links to (written by clear-study compare-report)
REPORT_FILES = ("report.md", "report.json", "reward.png", "ranking.png", "learning.png")


def _latest_report(request: Request) -> Path | None:
    return latest_output_dir(Path(request.app.state.settings.DATA_DIR) / COMPARE_REPORT_SUBDIR, "report.json")


@admin_router.get("/report/{name}", include_in_schema=False)
def latest_report_file(request: Request, name: str) -> FileResponse:
    """One file of the latest compare report."""
    path = latest_output_file(Path(request.app.state.settings.DATA_DIR) / COMPARE_REPORT_SUBDIR, "report.json", REPORT_FILES, name)
    if path is None:
        raise HTTPException(status_code=404, detail=f"no {name!r} in the latest compare report")
    return FileResponse(path)


def compare_panel(request: Request, include_debug: bool) -> dict:
    """What templates/admin/_compare.html shows: answers so far and the latest compare report's numbers."""
    rt: CompareRuntime = request.app.state.runtime
    with request.app.state.sessionmaker() as db:
        trials = service.stored_trials(db, rt.rs.study.id, include_debug)
    answered = [t for t in trials if t["choice"] is not None]
    by_choice = {c: sum(t["choice"] == c for t in answered) for c in ("left", "right", "equal", "cant_tell")}
    catch = [t for t in answered if t["role"] == "catch"]
    panel: dict[str, Any] = {
        "selection": rt.settings.selection, "participants": len({t["participant"] for t in trials}),
        "shown": len(trials), "answered": len(answered), "by_choice": by_choice,
        "catch_failed": sum(t["choice"] != t["expected"] for t in catch), "catch": len(catch), "latest": None}
    directory = _latest_report(request)
    if directory is not None:
        try:
            report = json.loads((directory / "report.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return panel
        panel["latest"] = {"run": directory.name, "summary": report.get("summary", {}),
                           "files": [(name, f"/admin/compare/report/{name}") for name in REPORT_FILES
                                     if (directory / name).is_file()]}
    return panel
