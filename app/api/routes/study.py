"""The public study description and the participant pages."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request
from fastapi.responses import HTMLResponse, RedirectResponse, Response

from app.api.deps import RunningStudyDep, templates
from app.core.db import SessionDep
from app.services.participants import PREVIEW_ASSIGNMENT, has_taken_part

router = APIRouter(tags=["study"])

Param = Annotated[str | None, Query(max_length=256)]


@router.get("/api/study")
async def read_study(rs: RunningStudyDep) -> Response:
    """What the page needs to show the clips: contract B's public study (serialised once at start-up)."""
    return Response(rs.public_json, media_type="application/json")


@router.get("/", include_in_schema=False)
def root(request: Request) -> RedirectResponse:
    query = request.url.query
    return RedirectResponse(url="/study" + (f"?{query}" if query else ""), status_code=307)


@router.get("/study", response_class=HTMLResponse)
def study_page(
    request: Request,
    rs: RunningStudyDep,
    db: SessionDep,
    assignmentId: Param = None,  # noqa: N803 - MTurk's parameter names
    hitId: Param = None,  # noqa: N803
    workerId: Param = None,  # noqa: N803
    turkSubmitTo: Param = None,  # noqa: N803
    PROLIFIC_PID: Param = None,  # noqa: N803 - Prolific's parameter names
    STUDY_ID: Param = None,  # noqa: N803
    SESSION_ID: Param = None,  # noqa: N803
    pid: Param = None,
    link: Param = None,
    participantId: Param = None,  # noqa: N803 - CloudResearch Connect's parameter names
    projectId: Param = None,  # noqa: N803
):
    """The entry page: MTurk preview (writes nothing), or the study itself for any platform."""
    study = rs.study
    if assignmentId == PREVIEW_ASSIGNMENT:
        rs.preview_views += 1
        return templates.TemplateResponse(
            request=request, name="preview.html",
            context={"study": study, "public": rs.public, "instructions": study.instructions_text()},
        )
    if participantId:  # Connect sends assignmentId too, so it is recognised first
        platform = "connect"
    elif assignmentId:
        platform = "mturk"
    elif PROLIFIC_PID:
        platform = "prolific"
    elif pid or link:
        platform = "link"
    else:
        platform = "debug"
    ids = {"assignment_id": assignmentId, "hit_id": hitId, "worker_id": workerId, "turk_submit_to": turkSubmitTo,
           "prolific_pid": PROLIFIC_PID, "study_id": STUDY_ID, "session_id": SESSION_ID, "pid": pid,
           "participant_id": participantId, "project_id": projectId}
    ids = {k: v for k, v in ids.items() if v}
    if platform not in ("debug", "synthetic") and has_taken_part(db, rs, platform, ids):
        return templates.TemplateResponse(request=request, name="already_taken_part.html",
                                          context={"study": study, "platform": platform})
    page = request.app.state.mode.page  # the mode's own page (app.modes), the same platform handling
    config = {"platform": platform, "ids": ids, **page.config(rs, request.app.state.runtime)}
    return templates.TemplateResponse(
        request=request, name=page.template,
        context={"study": study, "config": config, "instructions": study.instructions_text(),
                 "platform": platform},
    )
