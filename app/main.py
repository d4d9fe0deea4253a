"""The FastAPI application: settings, database, study and media, routers, static files.

``create_app()`` builds it (``uvicorn --factory app.main:create_app`` works too);
``clear-study serve`` renders missing videos first and then runs it.
"""

from __future__ import annotations

import asyncio
import gc
from contextlib import asynccontextmanager
from pathlib import Path

import anyio
from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from app.api.routes import admin, export, sessions
from app.api.routes import study as study_routes
from app.core.config import Settings, get_settings
from app.core.db import (WalCheckpointer, ensure_sqlite_directory, is_sqlite_file, make_engine, pool_capacity,
                         session_factory, upgrade_to_head)
from app.core.faults import StorageFaultMiddleware
from app.core.lifecycle import exit_within_after_signal, watch_master
from app.core.stalls import stall_trace
from app.api.openapi import plain_error_openapi
from app.core.http import (BodyLimitMiddleware, DatabaseSlotsMiddleware, SecurityHeadersMiddleware,
                           SingleValuedHeadersMiddleware)
from app.core.security import resolve_pseudonym_secret
from app.services.dashboard import DashboardFigures
from app.services.admin_access import AdminGuessLimits
from app.services.limits import SessionStartLimits
from app.services.participants import fill_resume_codes
from app.services.stores import stores_for
from app.study_media import StudyMedia, find_rendered, load_media_set
from app.services.study import RunningStudy, record_study
from app.modes import mode_of, mode_serving
from app.modes.base import Assets
from pipeline.study import StudyDefinition, load_study

STATIC_DIR = Path(__file__).resolve().parents[1] / "static"
#: the methods a 405's Allow may list
HTTP_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")


def create_app(settings: Settings | None = None, *, study: StudyDefinition | None = None,
               media: StudyMedia | None = None, assets: Assets | None = None) -> FastAPI:
    """The app for ``settings`` (default: the environment). Migrates the database to head.

    ``media`` defaults to the rendered directory of ``study`` under MEDIA_DIR;
    raises ValueError when there is none (run ``clear-study render``). A mode that renders
    more than the clips (the teach mode's move atlas: app.modes) also needs that
    (``assets``, by default found under MEDIA_DIR). The study's mode chooses the
    participant page, the routers, the runtime and the dashboard's panel.
    """
    settings = settings or get_settings()
    study = study or load_study(settings.STUDY_FILE)
    if media is None:
        media = (load_media_set(study, settings.MEDIA_SET) if settings.MEDIA_SET is not None
                 else find_rendered(study, settings.media_dir))
    if media is None:
        raise ValueError(f"no rendered videos for study {study.id!r} under {settings.media_dir}; "
                         "run `clear-study render` or start `clear-study serve` without --no-render")
    url = settings.database_url
    ensure_sqlite_directory(url)
    upgrade_to_head(url)
    engine = make_engine(url, sqlite_synchronous=settings.SQLITE_SYNCHRONOUS)
    sessionmaker = session_factory(engine)
    #: the participant hot paths' stores, chosen once for this database (the routes never ask which)
    stores = stores_for(engine, sessionmaker)
    with sessionmaker() as db:
        record_study(db, study)
    one_session = (settings.ONE_SESSION_PER_WORKER if settings.ONE_SESSION_PER_WORKER is not None
                   else study.platforms.one_session_per_worker)
    running = RunningStudy(
        study=study, media=media,
        pseudonym_secret=resolve_pseudonym_secret(settings.PSEUDONYM_SECRET, settings.DATA_DIR),
        one_session_per_worker=one_session, turk_submit_origins=settings.turk_submit_origins,
        max_revisions=settings.MAX_REVISIONS,
    )

    app = FastAPI(title="CLEAR Study", version="0.1.0", docs_url=None, redoc_url=None,
                  lifespan=_limit_worker_threads(settings.WORKER_THREADS, settings.SHUTDOWN_TIMEOUT_S))
    app.state.settings = settings
    app.state.engine = engine
    if is_sqlite_file(engine):
        app.state.wal_checkpointer = WalCheckpointer(engine, bound_bytes=settings.WAL_BOUND_MB * 2**20)
    app.state.sessionmaker = sessionmaker
    app.state.stores = stores
    app.state.running_study = running
    app.state.session_limits = SessionStartLimits.from_settings(settings)
    app.state.admin_guesses = AdminGuessLimits.from_settings(settings)
    app.state.dashboard = DashboardFigures(running)
    with sessionmaker() as db:  # the dashboard's one full read, here rather than in its first request
        fill_resume_codes(db, running)  # sessions from before continue codes (migration 0010)
        app.state.dashboard.warm_up(db)
    mode = app.state.mode = mode_of(study)
    if mode.render is not None:
        assets = assets or mode.render.find(study, settings.media_dir)
        if assets is None:
            raise ValueError(f"no {mode.render.name} for {mode.name} study {study.id!r} under {settings.media_dir}; "
                             "run `clear-study render` or start `clear-study serve` without --no-render")
    #: the state the mode's endpoints share (the teach mode's learners), or None
    app.state.runtime = mode.runtime(running, assets) if mode.runtime is not None else None
    # Starlette types a handler as taking any Exception, though it passes only the one registered
    app.add_exception_handler(RequestValidationError, _validation_error)  # type: ignore[arg-type]
    app.add_exception_handler(StarletteHTTPException, _http_error)  # type: ignore[arg-type]
    app.openapi = lambda: plain_error_openapi(app)  # type: ignore[method-assign]  # FastAPI's documented way to replace the schema
    # the last added is the outermost: security headers go on every response, a 500 included
    app.add_middleware(StorageFaultMiddleware)  # innermost: its 503s get the headers below
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.MAX_BODY_BYTES)
    app.add_middleware(SingleValuedHeadersMiddleware)
    app.add_middleware(DatabaseSlotsMiddleware, slots=pool_capacity(engine))
    app.add_middleware(SecurityHeadersMiddleware)
    # this mode's own routers, then those of every mode (another mode's endpoints answer 404 here).
    # A request is matched against the routes in this order, each a regular expression, and the
    # mode's first router holds its per-answer endpoint (a label, a teach answer, a comparison):
    # first, it is found after one, not after 25 (no two routes of a mode overlap; tests/app/test_modes.py)
    for router in (*mode.routers, sessions.router, study_routes.router, admin.router, export.router):
        app.include_router(router)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
    app.mount("/media", StaticFiles(directory=media.directory), name="media")
    if mode.render is not None and assets is not None:  # found above, or create_app refused
        app.mount(mode.render.url, StaticFiles(directory=assets.directory), name=mode.render.url.strip("/"))
    return app


def freeze_startup_objects() -> int:
    """Move every object alive now out of the garbage collector's sight, once per process; returns how many.

    Run when a server process starts serving (the lifespan). Python's full (generation-2)
    collections walk every tracked object: ~230k after start-up (FastAPI, pydantic,
    SQLAlchemy, the study), 100-170 ms with the GIL held, and every label in flight
    waited: they were the 50 ms tail's largest bursts (bench/server.py --trace,
    BENCHMARKS.md). Those objects live as long as the process, so the collector gains
    nothing from them; afterwards it walks only what was made since. Start-up's garbage
    is collected first so that none of it is kept for good. Once per process, so that a
    process that builds many apps (the tests) collects and freezes once.
    """
    if gc.get_freeze_count() == 0:
        gc.collect()
        gc.freeze()
    return gc.get_freeze_count()


def _limit_worker_threads(n_threads: int, shutdown_timeout_s: float):
    """Run at most ``n_threads`` sync endpoints/dependencies at once (anyio's default is 40).

    With dozens of threads runnable, the one holding the SQLite writer lock waits
    for the GIL behind all the others and throughput collapsed (bench/server.py:
    ~130 labels/s at 50 concurrent participants with 40 threads). It also starts and
    stops what lives on the serving event loop: the master watch, and at shutdown the stores'
    event-loop connections (PostgreSQL's; they reconnect if the app is served again). From
    SIGTERM on, the process ends within ``shutdown_timeout_s`` (app.core.lifecycle).
    """

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        anyio.to_thread.current_default_thread_limiter().total_tokens = n_threads
        freeze_startup_objects()
        stop_watch = watch_master()  # a worker of `serve --workers N` ends with its master
        exit_within_after_signal(shutdown_timeout_s)
        loop_watch = asyncio.create_task(stall_trace.watch_loop()) if stall_trace is not None else None
        try:
            yield
        finally:
            app.state.dashboard.close()  # its worker process ends with the server
            if loop_watch is not None:
                loop_watch.cancel()
            await app.state.stores.close()
            if stop_watch is not None:
                stop_watch.set()

    return lifespan


async def _http_error(request: Request, exc: StarletteHTTPException):
    """FastAPI's answer to an HTTPException, with a 405's Allow listing every route of the path,
    and a 404 for another study mode's endpoint that says so.

    Starlette's 405 names the methods of the first route whose path matched only, so a path
    served by two routes (GET and POST /api/teach/session) answered ``Allow: POST``.
    """
    if exc.status_code == 404 and exc.detail == "Not Found":  # no route matched (a route's own 404 has its detail)
        owner = mode_serving(request.scope)
        if owner is not None and owner is not request.app.state.mode:
            exc = StarletteHTTPException(404, f"this study is in the {request.app.state.mode.name} mode; "
                                              f"{request.url.path} is the {owner.name} mode's")
    if exc.status_code == 405:
        routes = request.app.router.routes
        allowed = [method for method in HTTP_METHODS
                   if any(route.matches({**request.scope, "method": method})[0] == Match.FULL for route in routes)]
        exc = StarletteHTTPException(405, exc.detail, headers={**(exc.headers or {}), "Allow": ", ".join(allowed)})
    return await http_exception_handler(request, exc)


async def _validation_error(_request: Request, exc: RequestValidationError) -> JSONResponse:
    """422 with a one-line ``detail`` naming the first bad field (malformed JSON included)."""
    parts = []
    for error in exc.errors()[:3]:
        if error.get("type") == "json_invalid":
            reason = (error.get("ctx") or {}).get("error") or error.get("msg", "invalid JSON")
            parts.append(f"malformed JSON body: {reason}")
            continue
        where = ".".join(str(x) for x in error.get("loc", ()) if x != "body") or "body"
        parts.append(f"{where}: {error.get('msg', 'invalid')}".replace("Value error, ", ""))
    return JSONResponse(status_code=422, content={"detail": "; ".join(parts) or "invalid request"})
