"""One engine per database URL, a session per request, and migrations on start.

SQLite runs in WAL mode so readers never block the writer; ``busy_timeout``
makes other processes (the CLI, a second server) wait instead of failing.
SQLite has one writer at a time, so inside this process writers queue on a
lock (:func:`write_transaction`) rather than in SQLite's busy handler, which
sleeps in 1-100 ms steps and would dominate the latency tail.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy import Engine, create_engine, event
from sqlalchemy.orm import Session, sessionmaker

MIGRATIONS_DIR = Path(__file__).resolve().parents[2] / "migrations"

_WRITE_LOCKS: dict[int, threading.Lock] = {}

#: (pool_size, max_overflow): SQLite connections are cheap, so a request never waits for one;
#: PostgreSQL's are shared with other workers and the server's max_connections.
SQLITE_POOL = (16, 240)
POSTGRES_POOL = (10, 20)


def pool_capacity(engine: Engine) -> int:
    """How many connections ``engine``'s QueuePool hands out at most (size + max overflow).

    Read from the pool itself (SQLAlchemy keeps max_overflow only as ``_max_overflow``),
    so that whatever built the engine, the answer is the pool's real capacity.
    """
    return engine.pool.size() + max(getattr(engine.pool, "_max_overflow", 0), 0)


def make_engine(url: str, *, sqlite_synchronous: str = "NORMAL") -> Engine:
    """An engine for ``url``; SQLite files get WAL, the chosen ``synchronous`` and a busy timeout."""
    if url.startswith("sqlite"):
        engine = create_engine(
            url,
            connect_args={"check_same_thread": False, "timeout": 30},
            pool_size=SQLITE_POOL[0],
            max_overflow=SQLITE_POOL[1],
        )

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_connection, _record) -> None:
            cursor = dbapi_connection.cursor()
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute(f"PRAGMA synchronous={sqlite_synchronous}")
            cursor.execute("PRAGMA busy_timeout=30000")
            cursor.execute("PRAGMA foreign_keys=ON")
            cursor.close()

        _WRITE_LOCKS[id(engine)] = threading.Lock()
        return engine
    return create_engine(url, pool_size=POSTGRES_POOL[0], max_overflow=POSTGRES_POOL[1], pool_pre_ping=True)


@contextmanager
def write_transaction(db: Session) -> Iterator[Session]:
    """Run the block as one transaction that is committed on exit (rolled back on error).

    On SQLite the block holds this process's writer lock, so it should be short.
    """
    lock = _WRITE_LOCKS.get(id(db.get_bind()))
    # Check out the connection before taking the lock: every path takes them in the
    # order connection -> lock, so a thread holding the lock never waits for the pool
    # while pool-holding threads wait for the lock (a deadlock seen at 200 clients).
    db.connection()
    with lock if lock is not None else nullcontext():
        try:
            yield db
            db.commit()
        except BaseException:
            db.rollback()
            raise


#: pg_advisory_lock key held while migrating, so worker processes starting together take turns
MIGRATION_LOCK_KEY = 727_001


def upgrade_to_head(url: str) -> None:
    """Apply every Alembic migration in ``migrations/`` to the database at ``url``.

    On PostgreSQL the upgrade holds an advisory lock: concurrent CREATE TABLEs of
    several starting workers would otherwise collide. (SQLite serialises writers itself.)
    """
    from alembic import command

    config = alembic_config(url)
    if not url.startswith("postgresql"):
        command.upgrade(config, "head")
        return
    from sqlalchemy import pool, text

    engine = create_engine(url, poolclass=pool.NullPool)
    try:
        with engine.connect() as connection:
            connection.execute(text("SELECT pg_advisory_lock(:key)"), {"key": MIGRATION_LOCK_KEY})
            connection.commit()
            try:
                config.attributes["connection"] = connection
                command.upgrade(config, "head")
                connection.commit()
            finally:
                connection.execute(text("SELECT pg_advisory_unlock(:key)"), {"key": MIGRATION_LOCK_KEY})
                connection.commit()
    finally:
        engine.dispose()


def alembic_config(url: str):
    """An Alembic Config built in code: no alembic.ini is needed at run time."""
    from alembic.config import Config

    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return config


def ensure_sqlite_directory(url: str) -> None:
    """Create the directory of a SQLite database file, if ``url`` names one."""
    prefix = "sqlite:///"
    if url.startswith(prefix) and url != "sqlite:///:memory:":
        Path(url[len(prefix):]).parent.mkdir(parents=True, exist_ok=True)


def get_db(request: Request) -> Iterator[Session]:
    with request.app.state.sessionmaker() as session:
        yield session


SessionDep = Annotated[Session, Depends(get_db)]


def session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(bind=engine, expire_on_commit=False)
