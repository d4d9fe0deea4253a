"""The admin dashboard. Token by ``Authorization: Bearer`` or, once, by ``?token=`` (sets a cookie)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import HTMLResponse, RedirectResponse

from app.api.deps import ADMIN_COOKIE, RunningStudyDep, SettingsDep, require_admin, templates
from app.core.db import SessionDep
from app.core.security import admin_token_matches
from app.export import export_label_rows, export_participant_rows
from app.services.dashboard import dashboard_figures

router = APIRouter(prefix="/admin", tags=["admin"])


@router.get("/login", include_in_schema=False)
def login(request: Request, settings: SettingsDep, token: Annotated[str, Query(max_length=512)]) -> RedirectResponse:
    """Exchange ``?token=`` for an HttpOnly SameSite=Strict cookie and drop the token from the URL."""
    if not admin_token_matches(token, settings.ADMIN_TOKEN):
        raise HTTPException(status_code=401, detail="wrong admin token", headers={"WWW-Authenticate": "Bearer"})
    response = RedirectResponse(url="/admin", status_code=303)
    response.set_cookie(ADMIN_COOKIE, token, httponly=True, samesite="strict", path="/admin",
                        secure=request.url.scheme == "https", max_age=12 * 3600)
    return response


@router.get("", response_class=HTMLResponse, dependencies=[Depends(require_admin)])
def dashboard(request: Request, db: SessionDep, rs: RunningStudyDep, settings: SettingsDep,
              include_debug: bool = False) -> HTMLResponse:
    """Participants by status and progress, labels per action (% good), agreement with the oracle."""
    minutes = settings.ABANDON_MINUTES
    participants = export_participant_rows(db, include_debug=include_debug, abandon_minutes=minutes)
    labels = export_label_rows(db, include_debug=include_debug, abandon_minutes=minutes)
    figures = dashboard_figures(rs, participants, labels)
    # The replay panel (templates/admin/_replay.html) gets its data from the Jinja global
    # replay_panel(request) that app/api/routes/replay.py registers.
    context = {"study": rs.study, "figures": figures, "include_debug": include_debug, "abandon_minutes": minutes}
    return templates.TemplateResponse(request=request, name="admin/dashboard.html", context=context)
