"""One engine per database URL, a session per request, and migrations on start.

SQLite runs in WAL mode so readers never block the writer; ``busy_timeout``
makes other processes (the CLI, a second server) wait instead of failing.
SQLite has one writer at a time, so inside this process writers queue on a
lock (:func:`write_transaction`) rather than in SQLite's busy handler, which
sleeps in 1-100 ms steps and would dominate the latency tail.
"""

from __future__ import annotations

import itertools
import sqlite3
import threading
import time
import weakref
from collections.abc import AsyncIterator, Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Annotated, cast

from fastapi import Depends, Request
from sqlalchemy import Connection, Engine, create_engine, event, pool
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session, sessionmaker
from starlette.concurrency import run_in_threadpool

from app.core.stalls import traced

MIGRATIONS_DIR = Path(__file__).resolve().parents[2] / "migrations"

_WRITE_LOCKS: dict[int, threading.Lock] = {}

#: (pool_size, max_overflow): SQLite connections are cheap, so a request never waits for one;
#: PostgreSQL's are shared with other workers and the server's max_connections.
SQLITE_POOL = (16, 240)
POSTGRES_POOL = (10, 20)
#: a -wal file larger than this (or than the bound, if less) is cut to 0 bytes once writes pause (WalCheckpointer)
WAL_KEEP_BYTES = 4 * 2**20
#: the ``synchronous`` setting each SQLite engine's connections get (for open_sqlite_connection)
_SQLITE_SYNCHRONOUS: weakref.WeakKeyDictionary[Engine, str] = weakref.WeakKeyDictionary()


def pool_capacity(engine: Engine) -> int:
    """How many connections ``engine``'s QueuePool hands out at most (size + max overflow).

    Read from the pool itself (SQLAlchemy keeps max_overflow only as ``_max_overflow``),
    so that whatever built the engine, the answer is the pool's real capacity.
    """
    queue_pool = cast(pool.QueuePool, engine.pool)  # the docstring's premise: Pool itself has no size()
    return queue_pool.size() + max(getattr(queue_pool, "_max_overflow", 0), 0)


def is_sqlite_file(engine: Engine) -> bool:
    """A SQLite database in a file (not in memory), where the label writer runs."""
    return (engine.dialect.name == "sqlite" and engine.url.database not in (None, "", ":memory:")
            and not engine.url.query)  # URI filenames and other driver options: the pool's path only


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
            _apply_sqlite_pragmas(dbapi_connection, sqlite_synchronous, busy_timeout_ms=30000)

        _WRITE_LOCKS[id(engine)] = threading.Lock()
        _SQLITE_SYNCHRONOUS[engine] = sqlite_synchronous
        return engine
    return create_engine(url, pool_size=POSTGRES_POOL[0], max_overflow=POSTGRES_POOL[1], pool_pre_ping=True)


def _apply_sqlite_pragmas(dbapi_connection, synchronous: str, *, busy_timeout_ms: int) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute(f"PRAGMA synchronous={synchronous}")
    cursor.execute(f"PRAGMA busy_timeout={int(busy_timeout_ms)}")
    cursor.execute("PRAGMA foreign_keys=ON")
    # a log that starts over keeps its size: cutting it is left to WalCheckpointer, when writes
    # pause, and never happens in a COMMIT (which would free its blocks with the writer lock held)
    cursor.execute("PRAGMA journal_size_limit=-1")
    cursor.close()


def open_sqlite_connection(engine: Engine, *, busy_timeout_ms: int = 30000) -> sqlite3.Connection:
    """A sqlite3 connection of its own to ``engine``'s file, outside its pool, in autocommit mode.

    Same pragmas as the pool's connections (``synchronous`` as make_engine set it; FULL
    for an engine it did not make). Outside the pool so that a connection kept open for
    good never takes one from requests (DatabaseSlotsMiddleware counts on the pool's capacity).
    """
    assert engine.url.database, "an engine on a SQLite file"
    connection = sqlite3.connect(engine.url.database, timeout=busy_timeout_ms / 1000, check_same_thread=False,
                                 isolation_level=None)
    try:
        _apply_sqlite_pragmas(connection, _SQLITE_SYNCHRONOUS.get(engine, "FULL"), busy_timeout_ms=busy_timeout_ms)
    except BaseException:
        connection.close()
        raise
    return connection


def rollback(connection: sqlite3.Connection) -> None:
    """ROLLBACK an explicit transaction, unless SQLite has already rolled it back.

    It does so itself on SQLITE_FULL and SQLITE_IOERR; a ROLLBACK then fails with
    "cannot rollback - no transaction is active" and would hide the disk-full error.
    """
    if connection.in_transaction:
        connection.execute("ROLLBACK")


class PerSQLiteFile:
    """One object per SQLite-file engine (None for other databases), made on first use.

    The object's ``close()`` (or ``close(obj)``, if given) runs when the engine is disposed or
    garbage-collected. Used for the SQLite store's own connections and threads (app.services.stores.sqlite).
    """

    def __init__(self, make, close=None) -> None:
        self._make = make
        self._close = close
        self._objects: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
        self._lock = threading.Lock()

    def get(self, engine: Engine):
        obj = self._objects.get(engine)
        if obj is not None or not is_sqlite_file(engine):
            return obj
        with self._lock:
            obj = self._objects.get(engine)
            if obj is None:
                obj = self._objects[engine] = self._make(engine)
                event.listen(engine, "engine_disposed", self._dispose)
                weakref.finalize(engine, self._closer(obj))
        return obj

    def _closer(self, obj):
        return obj.close if self._close is None else lambda: self._close(obj)

    def _dispose(self, engine: Engine) -> None:
        obj = self._objects.pop(engine, None)
        if obj is not None:
            self._closer(obj)()


#: seconds between WAL checkpoints of a served SQLite file
CHECKPOINT_INTERVAL_S = 0.25
#: a RESTART checkpoint a reader made busy is tried again 2x this much later (s; doubling each time),
#: for up to RESTART_PATIENCE_S
RESTART_RETRY_S = 0.005
RESTART_PATIENCE_S = 2.0
#: bytes of a -wal frame beyond its page, and of the file's header (sqlite.org/fileformat2.html#walformat)
WAL_FRAME_HEADER = 24
WAL_HEADER = 32


class WalCheckpointer:
    """Keeps SQLite's write-ahead log under ``bound_bytes`` (plus one interval's writes) while writes continue.

    The label and session fast paths commit on connections that never checkpoint
    (``wal_autocheckpoint=0``: a checkpoint must not run on the event loop), so without
    this the ``-wal`` file would grow without bound over a study: 920 MB in 15 s of
    session floods (#11). PASSIVE checkpoints alone do not stop that: they copy pages back
    into the database and never block a writer, but the log can only start over once a
    checkpoint has copied *everything* before the next write, which under continuous
    writes never happens (bench/wal.py: 20 MB/s of growth with a PASSIVE checkpoint every
    second). So every ``interval_s`` a PASSIVE checkpoint copies what it can while
    writers go on, and when the log holds more than ``bound_bytes`` of frames a RESTART
    checkpoint runs under this process's writer lock: it copies only the few frames
    written since and makes the next writer start the log over from its beginning, so
    the file is written again in place and never grows past the bound plus one
    interval's writes. Writers wait for it rather than in SQLite's busy handler, and it
    never waits for a reader while holding them (see _restart).

    The file is cut (TRUNCATE, to 0 bytes) only when writes have paused for an interval
    (see _cut): cutting 20 MB of log freed its blocks for 12-19 ms (ext4 here), which,
    under the writer lock, every label in flight waited for. Connections therefore keep
    a reset log at its size (``journal_size_limit=-1``) rather than cut it as they commit.
    It runs on this thread's own connection, outside the pool.
    """

    def __init__(self, engine: Engine, interval_s: float | None = None, *, bound_bytes: int = 16 * 2**20) -> None:
        self._engine = engine
        self._interval_s = CHECKPOINT_INTERVAL_S if interval_s is None else interval_s
        self._bound_bytes = bound_bytes
        self._wal_path = Path(f"{engine.url.database}-wal")
        #: for the bench and the tests: RESTART checkpoints that reset the log, those a reader made
        #: busy, and TRUNCATE checkpoints that cut the file while writes paused
        self.restarts = 0
        self.busy_restarts = 0
        self.truncations = 0
        self._start_empty()
        # the pool's connections leave checkpoints to this thread too (an ORM COMMIT holds the writer lock)
        event.listen(engine, "checkout", _leave_checkpoints_to_the_checkpointer)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sqlite-wal-checkpoint", daemon=True)
        self._thread.start()
        event.listen(engine, "engine_disposed", lambda _engine: self.stop())

    def _start_empty(self) -> None:
        """Cut the log start-up wrote (migrations: ~2 MB) before serving, when nobody waits for it.

        Otherwise it would stay that size: a log that starts over keeps its file. Busy or
        locked (another process at work): left to the checkpoints that follow.
        """
        try:
            connection = open_sqlite_connection(self._engine, busy_timeout_ms=0)
        except sqlite3.OperationalError:
            return
        try:
            connection.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
        except sqlite3.OperationalError:
            pass
        finally:
            connection.close()

    def _run(self) -> None:
        connection: sqlite3.Connection | None = None
        frame_bytes = 0
        last: tuple[int, int] | None = None
        try:
            while not self._stop.wait(self._interval_s):
                try:
                    if connection is None:  # opened here, so that a locked file at start-up is retried too
                        connection = open_sqlite_connection(self._engine, busy_timeout_ms=0)
                        connection.execute("PRAGMA wal_autocheckpoint=0")  # _start_log_over's COMMIT: no copy
                        frame_bytes = connection.execute("PRAGMA page_size").fetchone()[0] + WAL_FRAME_HEADER
                    with traced("checkpoint_passive") as details:
                        _busy, log, done = connection.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchone()
                        details.update(busy=_busy, log=log, done=done)
                    if (log, done) == last and log == done:  # nothing written for an interval, all copied
                        if self._wal_bytes() > min(WAL_KEEP_BYTES, self._bound_bytes):
                            self._cut(connection)
                    elif WAL_HEADER + log * frame_bytes > self._bound_bytes:
                        self._restart(connection)
                    elif log == done > 1:  # all copied: the next writer would start the log over
                        with write_lock(self._engine) or nullcontext():
                            self._start_log_over(connection)
                    last = (log, done)
                except sqlite3.OperationalError:  # busy or locked: try again next time
                    pass
        finally:
            if connection is not None:
                connection.close()

    def _wal_bytes(self) -> int:
        try:
            return self._wal_path.stat().st_size
        except OSError:
            return 0

    def _restart(self, connection: sqlite3.Connection) -> None:
        """RESTART under this process's writer lock, never waiting there for a reader.

        A reader still on the log makes the checkpoint busy: the lock is then released at
        once, writers go on, and it tries again 2 x RESTART_RETRY_S later (doubling each
        time, at most the interval), for up to RESTART_PATIENCE_S (then at the next
        interval). Waiting under the lock instead (SQLite's busy handler, formerly up to
        2 s) held every writer of the process for as long as the slowest reader; each
        attempt now holds it only for the copy of the frames written since the PASSIVE
        checkpoint just before, and two fsyncs.
        """
        lock = write_lock(self._engine) or nullcontext()
        deadline = time.monotonic() + RESTART_PATIENCE_S
        for attempt in itertools.count(1):
            with traced("checkpoint_restart", attempt=attempt) as details:
                with lock:  # this process's writers wait here rather than in SQLite's busy handler
                    busy, details["log"], details["done"] = connection.execute(
                        "PRAGMA wal_checkpoint(RESTART)").fetchone()
                    if not busy:
                        self._start_log_over(connection)
            if not busy:
                self.restarts += 1
                return
            self.busy_restarts += 1
            # backing off: against a long reader (another process's backup) each attempt's copy
            # and fsyncs would otherwise hold the writers every few milliseconds
            delay = min(RESTART_RETRY_S * 2**attempt, self._interval_s)
            if time.monotonic() > deadline or self._stop.wait(delay):
                return

    @staticmethod
    def _start_log_over(connection: sqlite3.Connection) -> None:
        """Be the first writer after a checkpoint that copied the whole log, with the writer lock held.

        That writer starts the log over from its beginning, and with synchronous=NORMAL it
        fsyncs the new log header before its COMMIT returns. Left to the next writer, that
        fsync would often be the event loop's (a label or session committed inline), and
        the whole server would wait for the disk. Writing ``user_version`` back unchanged
        is one page of log and changes nothing; with a reader still on the old log it is
        just appended (SQLite starts over only when no reader needs the old frames).
        """
        with traced("log_start_over"):
            version = connection.execute("PRAGMA user_version").fetchone()[0]
            connection.execute(f"PRAGMA user_version={int(version)}")

    def _cut(self, connection: sqlite3.Connection) -> None:
        """TRUNCATE the log to 0 bytes under the writer lock, once: busy (a reader) means next time."""
        lock = write_lock(self._engine) or nullcontext()
        with lock, traced("checkpoint_truncate", wal_bytes=self._wal_bytes()) as details:
            busy, details["log"], details["done"] = connection.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchone()
        if not busy:
            self.truncations += 1

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=10)


def _leave_checkpoints_to_the_checkpointer(dbapi_connection, connection_record, _proxy) -> None:
    """``wal_autocheckpoint=0`` on a pool connection, once: SQLite's own checkpoint in a COMMIT
    (from 1,000 pages of log on) would copy pages and fsync with this process's writer lock held."""
    if not connection_record.info.get("no_autocheckpoint"):
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA wal_autocheckpoint=0")
        cursor.close()
        connection_record.info["no_autocheckpoint"] = True


def write_lock(engine: Engine | Connection) -> threading.Lock | None:
    """This process's SQLite writer lock for ``engine`` (None for other databases)."""
    return _WRITE_LOCKS.get(id(engine))


@contextmanager
def write_transaction(db: Session) -> Iterator[Session]:
    """Run the block as one transaction that is committed on exit (rolled back on error).

    On SQLite the block holds this process's writer lock, so it should be short.
    """
    lock = write_lock(db.get_bind())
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
    from sqlalchemy import text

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


def check_writable(url: str) -> None:
    """Raise ValueError (one line) unless the database at ``url`` accepts writes.

    A read-only SQLite file (or directory: WAL needs its ``-wal`` and ``-shm`` files
    beside it) or a read-only PostgreSQL (a standby, ``default_transaction_read_only``)
    would start and then fail every participant's first write. SQLite takes and drops
    creates a table in a transaction it rolls back; PostgreSQL is asked whether a transaction may write.
    """
    ensure_sqlite_directory(url)
    where = url.split("@")[-1]  # never a password in a message
    engine = create_engine(url, poolclass=pool.NullPool)
    try:
        with engine.connect() as connection:
            if engine.dialect.name == "sqlite":
                # a real write, rolled back: with a -wal and -shm left beside it, a file on a
                # read-only filesystem still opens and even takes the write lock
                connection.exec_driver_sql("BEGIN IMMEDIATE")
                try:
                    connection.exec_driver_sql("CREATE TABLE clear_study_write_probe (x INTEGER)")
                finally:
                    connection.exec_driver_sql("ROLLBACK")
            elif connection.exec_driver_sql("SHOW transaction_read_only").scalar() == "on":
                raise ValueError(f"database {where} is read-only (transaction_read_only = on); "
                                 "the server needs to write labels")
    except DBAPIError as e:
        reason = str(e.orig).strip().splitlines()[0] if e.orig is not None else str(e)
        raise ValueError(f"database {where} does not accept writes: {reason}") from None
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


async def get_db(request: Request) -> AsyncIterator[Session]:
    """The request's Session, made on the event loop (it connects only when first used).

    Async so that making and closing it costs no threadpool hop: each hop waits for one
    of the few worker threads and for the GIL, which the busy event loop holds (measured:
    POST /api/sessions p50 ~400 ms at 200 paced participants with a sync generator here).
    Closing returns the connection to the pool with a rollback: instant on SQLite; on
    other databases a network round trip, so it stays in a worker thread there.
    """
    session = request.app.state.sessionmaker()
    try:
        yield session
    finally:
        if session.get_bind().dialect.name == "sqlite":
            session.close()
        else:
            await run_in_threadpool(session.close)


SessionDep = Annotated[Session, Depends(get_db)]


def session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(bind=engine, expire_on_commit=False)


@contextmanager
def existing_database(url: str, what: str) -> Iterator[Session]:
    """A session on the existing database at ``url`` for a CLI command (nothing is migrated).

    Raises ValueError (one line naming ``--db`` and ``what`` the command reads) for a bad
    URL, a missing SQLite file, a missing driver, or a database error while reading.
    """
    import sqlalchemy as sa
    from sqlalchemy.exc import ArgumentError, SQLAlchemyError

    try:
        parsed = sa.make_url(url)
    except ArgumentError:
        raise ValueError(f"--db {url!r} is not a database URL (e.g. sqlite:///data/clear_study.sqlite)") from None
    shown = parsed.render_as_string(hide_password=True)
    if parsed.get_backend_name() == "sqlite" and parsed.database not in (None, "", ":memory:"):
        if not Path(parsed.database).is_file():
            raise ValueError(f"--db: database file not found: {parsed.database}")
    try:
        engine = sa.create_engine(parsed)
    except (ArgumentError, ImportError) as e:
        raise ValueError(f"--db {shown}: {' '.join(str(e).split())}") from None
    try:
        with Session(engine) as db:
            yield db
    except SQLAlchemyError as e:
        orig = getattr(e, "orig", None)
        first = str(orig if orig is not None else e).splitlines()[0]
        raise ValueError(f"--db {shown}: cannot read {what}: {first}") from None
    finally:
        engine.dispose()
