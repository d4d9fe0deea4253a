"""Saving one answer: the hot path of the server, in plain SQL.

``save_label`` is one short transaction on a Session (PostgreSQL, and any caller with a
Session). Its statements are prebuilt ``text()`` constructs run on the session's
Connection: building and ORM-executing Core statements per request cost about ten times
more than the database work itself (measured with cProfile on SQLite).

On a SQLite file the label route uses ``SQLiteLabelWriter`` instead: the same upsert
and event, group-committed by one writer thread on the raw sqlite3 connection. On
PostgreSQL it uses ``PostgresLabelWriter``: one statement per label (token, state,
revision cap, upsert and event together), group-committed on the event loop through
psycopg's async connection in pipeline mode.
"""

from __future__ import annotations

import asyncio
import queue
import sqlite3
import threading
from collections import deque
from dataclasses import dataclass

from sqlalchemy import DateTime, Engine, text
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.core.db import PerSQLiteFile, open_sqlite_connection, rollback, write_lock, write_transaction
from app.core.stalls import traced
from app.models import FINISHED, utcnow

_SELECT = "SELECT id, label, revision FROM labels WHERE participant_id = :p AND clip = :c AND step = :s"
SELECT_LABEL = text(_SELECT)
#: PostgreSQL: concurrent changes of one row take turns (SQLite has one writer anyway)
SELECT_LABEL_FOR_UPDATE = text(_SELECT + " FOR UPDATE")
INSERT_LABEL = text(
    "INSERT INTO labels (participant_id, clip, step, label, response_ms, revision, created_at, updated_at) "
    "VALUES (:p, :c, :s, :label, :ms, 1, :now, :now)"
)
UPDATE_LABEL = text(
    "UPDATE labels SET label = :label, response_ms = :ms, revision = :revision, updated_at = :now WHERE id = :id"
)
INSERT_EVENT = text(
    "INSERT INTO label_events (participant_id, clip, step, label, response_ms, revision, created_at) "
    "VALUES (:p, :c, :s, :label, :ms, :revision, :now)"
)


@dataclass(frozen=True)
class SavedLabel:
    revision: int
    changed: bool


def save_label(db: Session, participant_id: int, clip: int, step: int, label: str, response_ms: int,
               *, max_revisions: int | None = None) -> SavedLabel:
    """Upsert the (participant, clip, step) row and log a change; returns after the commit.

    The same label again is a no-op (a retried request must not bump the revision);
    a different label overwrites the row, bumps ``revision`` and appends an event,
    unless the row is already at ``max_revisions``: then RevisionLimit (nothing written).
    """
    for _attempt in range(2):
        try:
            with write_transaction(db):
                return _save_in_transaction(db, participant_id, clip, step, label, response_ms, max_revisions)
        except IntegrityError:  # the same participant raced itself to insert the row: now update it
            continue
    raise RuntimeError("label upsert failed twice on the unique constraint")


def _save_in_transaction(db: Session, participant_id: int, clip: int, step: int, label: str,
                         response_ms: int, max_revisions: int | None) -> SavedLabel:
    conn = db.connection()
    key = {"p": participant_id, "c": clip, "s": step}
    select = SELECT_LABEL_FOR_UPDATE if conn.dialect.name == "postgresql" else SELECT_LABEL
    row = conn.execute(select, key).first()
    now = utcnow()
    if row is None:
        revision = 1
        conn.execute(INSERT_LABEL, {**key, "label": label, "ms": response_ms, "now": now})
    elif row.label == label:
        return SavedLabel(row.revision, changed=False)
    elif max_revisions is not None and row.revision >= max_revisions:
        raise RevisionLimit(max_revisions)
    else:
        revision = row.revision + 1
        conn.execute(UPDATE_LABEL, {"id": row.id, "label": label, "ms": response_ms, "revision": revision,
                                    "now": now})
    conn.execute(INSERT_EVENT, {**key, "label": label, "ms": response_ms, "revision": revision, "now": now})
    return SavedLabel(revision, changed=True)


class Unauthenticated(Exception):
    """No participant has this session token (HTTP 401)."""


class RevisionLimit(Exception):
    """The label has been changed the most times a participant may change one (HTTP 409)."""

    def __init__(self, max_revisions: int) -> None:
        super().__init__(f"this label has been changed {max_revisions - 1} times, the most allowed; "
                         "it keeps its last answer")


class SessionFinished(Exception):
    """The participant's session is completed or submitted; its labels are final (HTTP 409)."""


#: the writer thread's plain-DBAPI statements (qmark style, sqlite3)
_SQLITE_PARTICIPANT = "SELECT id, status FROM participants WHERE token_hash = ? AND study_id = ?"
_SQLITE_SELECT = "SELECT id, label, revision FROM labels WHERE participant_id = ? AND clip = ? AND step = ?"
_SQLITE_INSERT = ("INSERT INTO labels (participant_id, clip, step, label, response_ms, revision, created_at, "
                  "updated_at) VALUES (?, ?, ?, ?, ?, 1, ?, ?)")
_SQLITE_UPDATE = "UPDATE labels SET label = ?, response_ms = ?, revision = ?, updated_at = ? WHERE id = ?"
_SQLITE_EVENT = ("INSERT INTO label_events (participant_id, clip, step, label, response_ms, revision, created_at) "
                 "VALUES (?, ?, ?, ?, ?, ?, ?)")
#: labels committed together at most; bounds how long one group holds the writer lock (~30 us per label)
MAX_GROUP = 256


@dataclass(slots=True)
class LabelWrite:
    """One label PUT: who (by token hash), what, and (when queued) the loop and future its request awaits."""

    token_hash: str
    study_id: str
    clip: int
    step: int
    label: str
    response_ms: int
    #: the most revisions one label may reach (RunningStudy.max_revisions)
    max_revisions: int
    loop: asyncio.AbstractEventLoop | None = None
    future: asyncio.Future | None = None
    #: statements run for it so far (PostgresLabelWriter runs one again after a concurrent change)
    tries: int = 0


#: what a writer's ``save`` returns besides a revision (the route answers 401 / 409 / 409)
Refusal = Unauthenticated | SessionFinished | RevisionLimit
REFUSALS = (Unauthenticated, SessionFinished, RevisionLimit)


class SQLiteLabelWriter:
    """Group commit for SQLite: one thread owns one connection and saves queued labels together.

    Each request's future gets its revision only after the COMMIT of the group that holds
    its label has returned (acknowledged = committed). The token lookup and the status
    check run in that same transaction, so a session submitted just before cannot write.
    A group is one ``BEGIN IMMEDIATE`` ... ``COMMIT`` under this process's writer lock
    (app.core.db.write_lock), so it serialises with every other writer of the process.

    Why: on a 2-core machine a threadpool hop per label (and a commit per label) cost
    more than the database work itself; with 200 participants the queue fills while one
    group commits and the next group takes all of it. When nothing is committing,
    ``save_now`` commits the label on the event loop itself, which is cheaper still.
    """

    def __init__(self, engine: Engine) -> None:
        self._conn = open_sqlite_connection(engine)  # autocommit mode: the writer issues BEGIN/COMMIT itself
        self._lock = write_lock(engine) or threading.Lock()
        #: timestamps stored exactly as the ORM and the text() path store them
        self._timestamp = DateTime(timezone=True).dialect_impl(engine.dialect).bind_processor(engine.dialect)
        self._queue: queue.SimpleQueue[LabelWrite | None] = queue.SimpleQueue()
        #: writes submitted and not yet committed (or failed)
        self._pending = 0
        self._pending_lock = threading.Lock()
        # The event loop's own connection for save_now: never waits for another process
        # (busy_timeout 0) and never checkpoints (that is left to the threads' connections).
        self._inline = open_sqlite_connection(engine, busy_timeout_ms=0)
        self._inline.execute("PRAGMA wal_autocheckpoint=0")
        #: commit on the caller's thread only where a COMMIT does not fsync (WAL, synchronous <= NORMAL)
        self._inline_ok = self._inline.execute("PRAGMA synchronous").fetchone()[0] <= 1
        self._thread = threading.Thread(target=self._run, name="sqlite-label-writer", daemon=True)
        self._thread.start()

    def submit(self, write: LabelWrite) -> None:
        with self._pending_lock:
            self._pending += 1
        self._queue.put(write)

    def save_now(self, write: LabelWrite):
        """Save on the calling thread (the event loop) when that cannot wait; else None.

        Returns the outcome (revision or Unauthenticated/SessionFinished/RevisionLimit) after COMMIT,
        or None when another writer of this process holds the lock, a submitted write
        has not committed yet (this one must not overtake it), another process holds
        the database, or a COMMIT would fsync: then ``submit`` it to the writer thread,
        which waits. The transaction is ~0.05 ms; handing it to the thread and back
        costs ~0.15 ms of the loop's CPU.
        """
        if not self._inline_ok or not self._lock.acquire(blocking=False):
            return None
        conn = self._inline
        try:
            if self._pending:
                return None
            try:
                conn.execute("BEGIN IMMEDIATE")
            except sqlite3.OperationalError:  # "database is locked": another process is writing
                return None
            try:
                outcome = self._save(conn, write)
                conn.execute("COMMIT")
            except BaseException:
                rollback(conn)
                raise
            return outcome
        finally:
            self._lock.release()

    async def save(self, write: LabelWrite) -> int | Refusal:
        """The revision once the label is committed, or why it was refused: on the loop or through the thread."""
        outcome = self.save_now(write)
        if outcome is not None:
            return outcome
        write.loop = asyncio.get_running_loop()
        write.future = write.loop.create_future()
        self.submit(write)
        try:
            return await write.future
        except REFUSALS as refusal:
            return refusal

    def close(self) -> None:
        """Finish what is queued, stop the thread and close its connection."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join(timeout=30)

    def _run(self) -> None:
        try:
            while True:
                first = self._queue.get()
                if first is None:
                    return
                group = [first]
                while len(group) < MAX_GROUP:
                    try:
                        item = self._queue.get_nowait()
                    except queue.Empty:
                        break
                    if item is None:
                        self._queue.put(None)  # stop after this group
                        break
                    group.append(item)
                outcomes = self._commit_group(group)
                with self._pending_lock:
                    self._pending -= len(group)
                _deliver(group, outcomes)
        finally:
            self._conn.close()
            with self._lock:
                self._inline.close()

    def _commit_group(self, group: list[LabelWrite]) -> list:
        """Revisions or exceptions, one per write, all from one committed transaction.

        If the group's transaction fails, each write is retried alone, so one bad write
        fails only its own request.
        """
        try:
            return self._transaction(group)
        except Exception as e:
            if len(group) == 1:
                return [e]
        outcomes = []
        for write in group:
            try:
                outcomes.extend(self._transaction([write]))
            except Exception as e:
                outcomes.append(e)
        return outcomes

    def _transaction(self, group: list[LabelWrite]) -> list:
        conn = self._conn
        with self._lock, traced("label_group", size=len(group)):
            conn.execute("BEGIN IMMEDIATE")
            try:
                outcomes = [self._save(conn, w) for w in group]
                conn.execute("COMMIT")
            except BaseException:
                rollback(conn)
                raise
        return outcomes

    def _save(self, conn, w: LabelWrite):
        who = conn.execute(_SQLITE_PARTICIPANT, (w.token_hash, w.study_id)).fetchone()
        if who is None:
            return Unauthenticated()
        participant_id, status = who
        if status in FINISHED:
            return SessionFinished()
        row = conn.execute(_SQLITE_SELECT, (participant_id, w.clip, w.step)).fetchone()
        now = self._timestamp(utcnow())
        if row is None:
            revision = 1
            conn.execute(_SQLITE_INSERT, (participant_id, w.clip, w.step, w.label, w.response_ms, now, now))
        elif row[1] == w.label:
            return row[2]
        elif row[2] >= w.max_revisions:
            return RevisionLimit(w.max_revisions)
        else:
            revision = row[2] + 1
            conn.execute(_SQLITE_UPDATE, (w.label, w.response_ms, revision, now, row[0]))
        conn.execute(_SQLITE_EVENT, (participant_id, w.clip, w.step, w.label, w.response_ms, revision, now))
        return revision


def _deliver(group: list[LabelWrite], outcomes: list) -> None:
    """Hand each outcome to its request's event loop: one wake-up per loop, not per label."""
    by_loop: dict[asyncio.AbstractEventLoop, list] = {}
    for write, outcome in zip(group, outcomes):
        by_loop.setdefault(write.loop, []).append((write.future, outcome))
    for loop, pairs in by_loop.items():
        try:
            loop.call_soon_threadsafe(_resolve, pairs)
        except RuntimeError:  # that loop has closed: nobody is waiting any more
            pass


def _resolve(pairs: list) -> None:
    for future, outcome in pairs:
        if future.done():  # the request was cancelled (client gone); its label is committed anyway
            continue
        if isinstance(outcome, BaseException):
            future.set_exception(outcome)
        else:
            future.set_result(outcome)


_WRITERS = PerSQLiteFile(SQLiteLabelWriter)


def sqlite_label_writer(engine: Engine) -> SQLiteLabelWriter | None:
    """The group-commit writer of a SQLite file ``engine`` (started on first use); None otherwise.

    It stops when the engine is disposed or garbage-collected.
    """
    return _WRITERS.get(engine)


_FINISHED_SQL = ", ".join(f"'{status}'" for status in FINISHED)
#: PostgreSQL: one label, one statement (psycopg placeholders). ``who`` finds the participant
#: by token hash and share-locks its row: a completion (an UPDATE of the status) waits for
#: this label's COMMIT, and a label after a committed completion sees the new status. The
#: upsert writes only a label that differs from the stored one and is under the cap; the
#: event is appended from what it wrote (an INSERT in WITH always runs to completion). The
#: SELECT gives the status, the new revision (NULL when nothing was written) and the row as
#: this statement's snapshot saw it, which tells a repeat from the cap.
POSTGRES_SAVE = f"""
WITH who AS (
    SELECT id, status FROM participants WHERE token_hash = %(token)s AND study_id = %(study)s FOR SHARE
), saved AS (
    INSERT INTO labels AS l (participant_id, clip, step, label, response_ms, revision, created_at, updated_at)
    SELECT id, %(clip)s, %(step)s, %(label)s, %(ms)s, 1, %(now)s, %(now)s FROM who
    WHERE status NOT IN ({_FINISHED_SQL})
    ON CONFLICT (participant_id, clip, step) DO UPDATE
        SET label = excluded.label, response_ms = excluded.response_ms, revision = l.revision + 1,
            updated_at = excluded.updated_at
        WHERE l.label <> excluded.label AND l.revision < %(max)s
    RETURNING participant_id, revision
), logged AS (
    INSERT INTO label_events (participant_id, clip, step, label, response_ms, revision, created_at)
    SELECT participant_id, %(clip)s, %(step)s, %(label)s, %(ms)s, revision, %(now)s FROM saved
)
SELECT who.status, (SELECT revision FROM saved), old.label, old.revision
FROM who LEFT JOIN labels old ON old.participant_id = who.id AND old.clip = %(clip)s AND old.step = %(step)s
"""
#: statements one label may take before PostgresLabelWriter gives up (each retry follows a concurrent change)
MAX_TRIES = 5


def postgres_outcome(row: tuple | None, write: LabelWrite) -> int | Refusal | None:
    """What one POSTGRES_SAVE row means: the revision, a refusal, or None (run it again).

    None when nothing was written and the snapshot does not say why: another transaction
    (the same participant's request on another worker) inserted or changed the row while
    the statement ran. A repeat and the cap are answered from the snapshot, which is
    consistent: nothing was written, so the request takes effect at the snapshot.
    """
    if row is None:
        return Unauthenticated()
    status, revision, stored_label, stored_revision = row
    if status in FINISHED:
        return SessionFinished()
    if revision is not None:
        return revision
    if stored_label == write.label:
        return stored_revision
    if stored_revision is not None and stored_revision >= write.max_revisions:
        return RevisionLimit(write.max_revisions)
    return None


class PostgresLabelWriter:
    """Group commit for PostgreSQL on the event loop: one connection, one round trip and one COMMIT per group.

    Labels that arrive while a group commits wait and form the next group (up to
    MAX_GROUP). A group is BEGIN, one POSTGRES_SAVE per label and COMMIT, sent together in
    psycopg's pipeline mode, so it costs one round trip and one WAL flush whatever its
    size. Each request's future is resolved only after COMMIT has returned (acknowledged
    = committed). If the group fails, each label is tried alone, so one failing label
    fails only its own request; a storage fault reaches the request as psycopg's error
    (StorageFaultMiddleware answers 503).

    Why: through FastAPI and the ORM a label was five sequential round trips made from
    the 4-thread pool (token, lock, write, event, COMMIT), 2.2 ms of worker CPU per
    request, and 218-276 labels/s at p99 1.2-1.5 s with 2 workers on this machine.

    The connection is made on first use by the loop that uses it; the app's lifespan
    makes one writer per served loop and closes it (``close``) at shutdown.
    """

    def __init__(self, conninfo: str) -> None:
        self._connection = PostgresConnection(conninfo)
        self._queue: deque[LabelWrite] = deque()
        self._task: asyncio.Task | None = None

    @classmethod
    def for_engine(cls, engine: Engine) -> PostgresLabelWriter | None:
        """A writer for a ``postgresql+psycopg`` engine's database; None for any other."""
        conninfo = postgres_conninfo(engine)
        return None if conninfo is None else cls(conninfo)

    async def save(self, write: LabelWrite) -> int | Refusal:
        """The revision once the label's group has committed, or why it was refused.

        Raises psycopg's error if it could not be saved. A cancelled request (client gone)
        does not cancel its label: the group commits it anyway.
        """
        write.future = asyncio.get_running_loop().create_future()
        self._queue.append(write)
        if self._task is None:
            self._task = asyncio.create_task(self._commit_queued())
        return await write.future

    async def close(self) -> None:
        """Commit what is queued, then close the connection."""
        if self._task is not None:
            await asyncio.shield(self._task)
        await self._connection.close()

    async def _commit_queued(self) -> None:
        group: list[LabelWrite] = []
        try:
            while self._queue:
                group = [self._queue.popleft() for _ in range(min(len(self._queue), MAX_GROUP))]
                outcomes = await self._commit_group(group)
                again = []
                for write, outcome in zip(group, outcomes):
                    write.tries += 1
                    if outcome is None and write.tries < MAX_TRIES:
                        again.append(write)
                        continue
                    if outcome is None:
                        outcome = RuntimeError(f"label {write.clip}/{write.step} kept changing concurrently")
                    _settle(write.future, outcome)
                self._queue.extendleft(reversed(again))
                group = []
        except BaseException as e:  # cancelled at shutdown, or a bug: no request may wait for ever
            for write in [*group, *self._queue]:
                _settle(write.future, e if isinstance(e, Exception) else RuntimeError("the label writer stopped"))
            self._queue.clear()
            raise
        finally:
            self._task = None

    async def _commit_group(self, group: list[LabelWrite]) -> list:
        """Outcomes (see postgres_outcome) or exceptions, one per write."""
        try:
            return await self._transaction(group)
        except Exception as e:
            if len(group) == 1:
                return [e]
        outcomes = []
        for write in group:
            try:
                outcomes.extend(await self._transaction([write]))
            except Exception as e:
                outcomes.append(e)
        return outcomes

    async def _transaction(self, group: list[LabelWrite]) -> list:
        """One group's outcomes from one transaction (PostgresConnection.run: on a new connection, once,
        if the old one has broken).

        Running a group again is safe even if its COMMIT had gone through before the
        connection broke: a label already stored is a repeat, answered with its revision.
        """

        async def work(conn) -> list:
            async with conn.pipeline():
                async with conn.transaction():  # its exit sends COMMIT and waits for every result
                    cursors = [await conn.execute(POSTGRES_SAVE, _postgres_params(w)) for w in group]
            return [await cursor.fetchone() for cursor in cursors]

        rows = await self._connection.run(work)
        return [postgres_outcome(row, w) for row, w in zip(rows, group)]


def postgres_conninfo(engine: Engine) -> str | None:
    """psycopg's connection string for a ``postgresql+psycopg`` engine's database; None for any other."""
    if engine.dialect.name != "postgresql" or engine.dialect.driver != "psycopg":
        return None
    return engine.url.set(drivername="postgresql").render_as_string(hide_password=False)


class PostgresConnection:
    """One psycopg async connection in autocommit mode, made on first use by the loop that uses it,
    used by one transaction at a time (``run``), and replaced once when PostgreSQL has broken it.

    Why: the label writer and the session path run their own BEGIN ... COMMIT on the event
    loop; SQLAlchemy's pool, with its pre-ping round trip per checkout, is for the threads.
    """

    def __init__(self, conninfo: str) -> None:
        self._conninfo = conninfo
        self._conn = None
        self._lock = asyncio.Lock()

    async def run(self, work):
        """``await work(conn)`` alone on the connection; once more on a new one if the old one broke.

        ``work`` must be safe to run again after a COMMIT whose answer was lost.
        Raises psycopg's error otherwise (a storage fault: StorageFaultMiddleware answers 503).
        """
        import psycopg

        async with self._lock:
            for attempt in range(2):
                if self._conn is None:
                    self._conn = await psycopg.AsyncConnection.connect(self._conninfo, autocommit=True)
                conn = self._conn
                try:
                    return await work(conn)
                except psycopg.Error:
                    if not (conn.broken or conn.closed) or attempt:
                        raise
                    self._conn = None  # PostgreSQL restarted, or terminated this backend

    async def close(self) -> None:
        async with self._lock:
            if self._conn is not None:
                await self._conn.close()
                self._conn = None


def _postgres_params(w: LabelWrite) -> dict:
    return {"token": w.token_hash, "study": w.study_id, "clip": w.clip, "step": w.step, "label": w.label,
            "ms": w.response_ms, "max": w.max_revisions, "now": utcnow()}


def _settle(future: asyncio.Future, outcome) -> None:
    """Resolve a request's future with a revision or refusal (its result) or an error (raised)."""
    if future.done():  # the request was cancelled (client gone); its label is committed anyway
        return
    if isinstance(outcome, Exception) and not isinstance(outcome, REFUSALS):
        future.set_exception(outcome)
    else:
        future.set_result(outcome)
