"""Dependencies shared by the routers: the running study, the participant, the admin."""

from __future__ import annotations

import time
from pathlib import Path
from collections.abc import Awaitable
from typing import Annotated
import anyio
from fastapi import Depends, Header, HTTPException, Request
from fastapi.templating import Jinja2Templates

from app.core.config import Settings
from app.core.db import SessionDep
from app.core.security import admin_session_id, admin_token_matches, url_origin
from app.services.admin_access import admin_session_revoked
from app.services.labels import Unauthenticated
from app.services.limits import client_address
from app.services.participants import CurrentParticipant, current_participant
from app.services.study import RunningStudy

TEMPLATES_DIR = Path(__file__).resolve().parents[2] / "templates"
templates = Jinja2Templates(directory=str(TEMPLATES_DIR))

ADMIN_COOKIE = "clear_admin"
UNAUTHENTICATED = "missing or unknown X-Session-Token; start a session first"


async def status_of(call: Awaitable[dict], conflict: type[Exception]) -> tuple[int, dict]:
    """(status, body) of a mode's store call: 200 with its body, 401, 409 for ``conflict``, 422 for ValueError."""
    try:
        return 200, await call
    except Unauthenticated:
        return 401, {"detail": UNAUTHENTICATED}
    except conflict as e:
        return 409, {"detail": str(e)}
    except ValueError as e:
        return 422, {"detail": str(e)}


async def get_running_study(request: Request) -> RunningStudy:
    return request.app.state.running_study


async def get_settings_of_app(request: Request) -> Settings:
    return request.app.state.settings


RunningStudyDep = Annotated[RunningStudy, Depends(get_running_study)]
SettingsDep = Annotated[Settings, Depends(get_settings_of_app)]


SessionTokenHeader = Annotated[str | None, Header(alias="X-Session-Token", max_length=128)]


def get_current_participant(db: SessionDep, rs: RunningStudyDep,
                            x_session_token: SessionTokenHeader = None) -> CurrentParticipant:
    who = current_participant(db, rs, x_session_token)
    if who is None:
        raise HTTPException(status_code=401, detail=UNAUTHENTICATED)
    return who


CurrentParticipantDep = Annotated[CurrentParticipant, Depends(get_current_participant)]


SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})


def bearer_token_of(request: Request) -> str | None:
    """The token of an ``Authorization: Bearer`` header, if any."""
    scheme, _, value = request.headers.get("authorization", "").partition(" ")
    return value.strip() if scheme.lower() == "bearer" and value else None


def check_same_origin(request: Request, required: bool) -> None:
    """403 unless the request's Origin (or, without one, its Referer) is this server's origin,
    scheme, host and port alike, or, where the browser withholds both, its ``Sec-Fetch-Site``
    is ``same-origin``.

    This server's scheme is the request's (``https`` behind a proxy in FORWARDED_ALLOW_IPS
    that says X-Forwarded-Proto: https, which uvicorn's proxy_headers apply), its host and
    port the Host header's. ``required``: a request with neither header is refused too.
    Browsers send Origin on every cross-site POST, so a forged form from another site fails
    here even where SameSite cookies would not stop it (an old browser, a sibling subdomain),
    and so does one from the plain-http twin of an https site.
    """
    source = request.headers.get("origin") or request.headers.get("referer")
    if source in (None, "null") and request.headers.get("sec-fetch-site") == "same-origin":
        # Our pages send no referrer (MTurk IDs are in their URLs), so a browser's own form
        # POST carries "Origin: null"; Sec-Fetch-Site, which no page can set, says it is ours.
        return
    if source is None or source == "null":
        if required or source == "null":
            raise HTTPException(status_code=403, detail="cross-origin admin request refused (no Origin header)")
        return
    host = request.headers.get("host", "")
    ours = url_origin(f"{request.url.scheme}://{host}/") if host else None
    if ours is None or url_origin(source) != ours:
        raise HTTPException(status_code=403, detail="cross-origin admin request refused")


def check_admin_guess(request: Request, token: str | None, expected: str | None) -> bool:
    """Whether ``token`` is the ADMIN_TOKEN, for a client not blocked for guessing (else 429 with
    Retry-After); a wrong token counts against the client (app.services.admin_access)."""
    limits = request.app.state.admin_guesses
    client = client_address(request.scope)
    wait = limits.blocked(client)
    if wait:
        raise HTTPException(status_code=429, detail=f"too many wrong admin tokens from this address; "
                            f"try again in {wait} s", headers={"Retry-After": str(wait)})
    if admin_token_matches(token, expected):
        return True
    limits.wrong(client)
    return False


async def require_admin(request: Request, settings: SettingsDep) -> None:
    """The admin: ``Authorization: Bearer <ADMIN_TOKEN>``, or the signed cookie of a POST /admin/login
    that has not logged out. A wrong Bearer token counts as a guess (check_admin_guess).

    Writes (any method but GET/HEAD/OPTIONS) must come from this server's own pages:
    with the cookie they need a same-origin Origin; with the Bearer header an Origin,
    if sent, must be ours.
    """
    bearer = bearer_token_of(request)
    if bearer is not None:
        ok, by_cookie = check_admin_guess(request, bearer, settings.ADMIN_TOKEN), False
    else:
        session_id = admin_session_id(request.cookies.get(ADMIN_COOKIE), settings.ADMIN_TOKEN, time.time())
        ok, by_cookie = session_id is not None and not await _revoked(request, session_id), True
    if not ok:
        raise HTTPException(status_code=401, detail="admin login required (POST /admin/login, or "
                            "Authorization: Bearer <ADMIN_TOKEN>)", headers={"WWW-Authenticate": "Bearer"})
    if request.method not in SAFE_METHODS:
        check_same_origin(request, required=by_cookie)


async def _revoked(request: Request, session_id: str) -> bool:
    """Whether this login has logged out (a database read, in a worker thread)."""
    def read() -> bool:
        with request.app.state.sessionmaker() as db:
            return admin_session_revoked(db, session_id)

    return await anyio.to_thread.run_sync(read)


AdminDep = Depends(require_admin)
