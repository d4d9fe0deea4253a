"""The participant store of a SQLite file: plain sqlite3, short transactions, group commit.

Sessions (:class:`SQLiteSessionStore`): each request is one short transaction on the event
loop's own connection; when this process's writer lock, that connection or the file is busy
(or a COMMIT would fsync), the same SQL waits in a worker thread on a connection that waits.
Labels and teach answers (:class:`SQLiteLabelStore`): :class:`SQLiteLabelWriter`'s group
commit, committed on the event loop when nothing else writes, else by its writer thread.

Every write of the process serialises on app.core.db.write_lock, like the ORM's
write_transaction, so the dashboard's and the CLI's ORM writes take their turn with these.
"""

from __future__ import annotations

import asyncio
import json
import queue
import sqlite3
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import anyio.to_thread
from sqlalchemy import DateTime, Engine

from app.core.db import PerSQLiteFile, open_sqlite_connection, rollback, write_lock
from app.core.security import token_hash
from app.core.stalls import traced
from app.models import FINISHED, Participant, utcnow
from app.services.labels import FINISHED_DETAIL, RevisionLimit, SessionFinished, Unauthenticated
from app.services.participants import (SessionConflict, SessionRequest, check_prior_attempt, clip_order_text,
                                       completion_of, label_dicts, progress_body, resumed_raw_ids, session_request,
                                       submit_instructions)
from app.services.stores.base import MAX_GROUP, REFUSALS, LabelWrite, Refusal, token_ok
from app.services.study import RunningStudy
from app.services import compare as compare_rules
from app.services import teach as teach_rules
from app.services.compare import CompareConflict, CompareRuntime
from app.services.teach import TeachConflict, TeachRuntime
from pipeline.teach import DELTA_OF_ANSWER, AnswerOutcome

# ---------------------------------------------------------------- sessions
#: the session statements (qmark style, sqlite3); PostgreSQL's store reuses them where it reads them the same
SQLITE_BY_TOKEN = ("SELECT id, pseudonym, platform, status, clip_order, completion_code, raw_ids FROM participants "
                   "WHERE token_hash = ? AND study_id = ?")
SQLITE_BY_PSEUDONYM = ("SELECT id, platform, status, clip_order, raw_ids, token_hash FROM participants "
                       "WHERE study_id = ? AND pseudonym = ?")
SQLITE_INSERT_PARTICIPANT = (
    "INSERT INTO participants (study_id, study_digest, pseudonym, platform, token_hash, clip_order, "
    "status, raw_ids, completion_code, created_at, completed_at, submitted_at, submission, resume_hash) "
    "VALUES (?, ?, ?, ?, ?, '', 'started', ?, NULL, ?, NULL, NULL, ?, ?)")
#: the session a start's X-Session-Token names (check_prior_attempt)
SQLITE_PRIOR = "SELECT platform, status, raw_ids FROM participants WHERE token_hash = ? AND study_id = ?"
SQLITE_SET_ORDER = "UPDATE participants SET clip_order = ? WHERE id = ?"
SQLITE_SET_TOKEN = "UPDATE participants SET token_hash = ? WHERE id = ?"
SQLITE_SET_TOKEN_AND_IDS = "UPDATE participants SET token_hash = ?, raw_ids = ? WHERE id = ?"
SQLITE_SET_CODE = "UPDATE participants SET completion_code = ? WHERE id = ?"
SQLITE_COMPLETE = ("UPDATE participants SET completion_code = ?, status = ?, completed_at = ?, outcome = ? "
                   "WHERE id = ?")
SQLITE_CHECKS = ("SELECT comprehension_attempts, comprehension_passed, outcome, created_at FROM participants "
                 "WHERE id = ?")
SQLITE_LABELS = ("SELECT clip, step, label, response_ms, revision FROM labels WHERE participant_id = ? "
                 "ORDER BY clip, step")
#: ``_write``'s answer when the event loop may not do the work itself (then a worker thread waits for it)
_BUSY = object()


def _processor(convert: Callable[[Any], Any] | None) -> Callable[[Any], Any]:
    """A column type's bind or result processor (SQLAlchemy's None: the value as it is)."""
    return convert if convert is not None else (lambda value: value)


class SQLiteSessionStore:
    """start, progress and complete in plain SQL on a SQLite file (the SessionStore of base).

    A request runs first on the event loop's connection, which never waits: not for this
    process's writer lock, not for another process (busy_timeout 0), and not for an fsync
    (it commits there only with synchronous <= NORMAL in WAL). If it would wait, or another
    process created the same participant meanwhile, the same work runs again in a worker
    thread on a second connection that waits (busy_timeout 30 s) for the lock and the file.

    Why: through the ORM each of these requests cost 1.5-3 ms of server CPU, most of it in
    the ORM and in threadpool hops that compete with the event loop for the GIL. And waiting
    in a thread on this same SQL, rather than taking a costlier path whenever the lock is
    busy, matters under load: the label writer holds the lock for most of each second at
    1,000 labels/s, and each ORM fallback (1.5-3 ms of CPU) kept the lock busier still.
    Runs of bench/server.py fell into that state at random (0.55 -> 0.65-0.88 ms of server
    CPU per request, steady p99 65-100 ms instead of 5-40 ms).
    """

    def __init__(self, engine: Engine) -> None:
        # the loop's connection never waits for another process and never checkpoints (the threads' do)
        self._conn = open_sqlite_connection(engine, busy_timeout_ms=0)
        self._conn.execute("PRAGMA wal_autocheckpoint=0")
        self._commit_ok = self._conn.execute("PRAGMA synchronous").fetchone()[0] <= 1
        #: the worker threads' connection: waits for other processes like the pool's connections, and
        #: like the loop's leaves checkpoints to WalCheckpointer (one in a COMMIT would hold the writer lock)
        self._waiting = open_sqlite_connection(engine)
        self._waiting.execute("PRAGMA wal_autocheckpoint=0")
        self._write_lock = write_lock(engine) or threading.Lock()
        #: each connection is used by one thread at a time (tests run several event loops)
        self._conn_lock = threading.Lock()
        self._waiting_lock = threading.Lock()
        columns = Participant.__table__.c
        # values stored and read exactly as the ORM stores and reads them (the admin's and export's reads)
        timestamp_type = columns.created_at.type.dialect_impl(engine.dialect)
        self._timestamp = _processor(timestamp_type.bind_processor(engine.dialect))
        self._read_timestamp = _processor(timestamp_type.result_processor(engine.dialect, None))
        json_type = columns.raw_ids.type.dialect_impl(engine.dialect)
        self._dump_json = _processor(json_type.bind_processor(engine.dialect))
        self._load_json = _processor(json_type.result_processor(engine.dialect, None))

    async def start(self, rs: RunningStudy, platform: str, ids: dict,
                    presented_token: str | None = None) -> tuple[dict, bool]:
        request = session_request(rs, platform, ids, presented_token)
        return await self._write("start", lambda conn: self._start(conn, rs, platform, request))

    def _start(self, conn: sqlite3.Connection, rs: RunningStudy, platform: str,
               request: SessionRequest) -> tuple[dict, bool]:
        if request.check_prior:
            prior = conn.execute(SQLITE_PRIOR, (request.presented_token_hash, rs.study.id)).fetchone()
            if prior is not None:
                check_prior_attempt(request, prior[0], prior[1], self._load_json(prior[2]))
        row = conn.execute(SQLITE_BY_PSEUDONYM, (rs.study.id, request.pseudonym)).fetchone()
        if row is not None:
            participant_id, stored_platform, status, order, raw_ids, stored_token_hash = row
            resumed = resumed_raw_ids(status, stored_platform, self._load_json(raw_ids), stored_token_hash, request)
            if resumed is None:
                conn.execute(SQLITE_SET_TOKEN, (request.token_hash, participant_id))
            else:
                conn.execute(SQLITE_SET_TOKEN_AND_IDS, (request.token_hash, self._dump_json(resumed), participant_id))
            created = False
        else:
            inserted = conn.execute(SQLITE_INSERT_PARTICIPANT, (
                rs.study.id, rs.digest, request.pseudonym, platform, request.token_hash,
                self._dump_json(request.raw_ids), self._timestamp(utcnow()), request.submission,
                request.resume_hash)).lastrowid
            assert inserted is not None  # an INSERT's rowid
            participant_id = inserted
            order, status = clip_order_text(rs, participant_id), "started"
            conn.execute(SQLITE_SET_ORDER, (order, participant_id))
            created = True
        body = self._progress(conn, rs, participant_id, request.pseudonym, status, order)
        return {**body, "token": request.token}, created

    async def progress(self, rs: RunningStudy, token: str | None) -> dict:
        if self._conn_lock.acquire(blocking=False):
            try:
                return self._read(self._conn, rs, token)
            finally:
                self._conn_lock.release()
        return await anyio.to_thread.run_sync(self._read_waiting, rs, token)

    def _read_waiting(self, rs: RunningStudy, token: str | None) -> dict:
        with self._waiting_lock:
            return self._read(self._waiting, rs, token)

    def _read(self, conn: sqlite3.Connection, rs: RunningStudy, token: str | None) -> dict:
        """The SessionOut body, read in one snapshot."""
        conn.execute("BEGIN")
        try:
            who = self._participant(conn, rs, token)
            return self._progress(conn, rs, who[0], who[1], who[3], who[4])
        finally:
            conn.execute("COMMIT")

    async def complete(self, rs: RunningStudy, token: str | None) -> dict:
        return await self._write("complete", lambda conn: self._complete(conn, rs, token))

    def _complete(self, conn: sqlite3.Connection, rs: RunningStudy, token: str | None) -> dict:
        participant_id, name, platform, status, _order, code, raw_ids = self._participant(conn, rs, token)
        attempts, passed, outcome, created_at = conn.execute(SQLITE_CHECKS, (participant_id,)).fetchone()
        if outcome != "screened_out":  # screened out: the code was given with the last comprehension answer
            labels = label_dicts(conn.execute(SQLITE_LABELS, (participant_id,)))
            now = utcnow()
            new_code, new_status, outcome = completion_of(rs, platform, name, status, code, outcome, attempts,
                                                          passed, self._read_timestamp(created_at), labels, now)
            if status == "started":
                conn.execute(SQLITE_COMPLETE, (new_code, new_status, self._timestamp(now), outcome, participant_id))
            elif new_code != code:
                conn.execute(SQLITE_SET_CODE, (new_code, participant_id))
            code, status = new_code, new_status
        return {"completion_code": code, "status": status, "outcome": outcome,
                "submit": submit_instructions(rs, platform, self._load_json(raw_ids), code, outcome)}

    async def close(self) -> None:
        """Nothing lives on the event loop: the connections close with the engine (:meth:`dispose`)."""

    def _participant(self, conn: sqlite3.Connection, rs: RunningStudy, token: str | None) -> tuple:
        """The caller's participants row (as SQLITE_BY_TOKEN selects it); Unauthenticated if none."""
        row = conn.execute(SQLITE_BY_TOKEN, (token_hash(token), rs.study.id)).fetchone() if token_ok(token) else None
        if row is None:
            raise Unauthenticated()
        return row

    @staticmethod
    def _progress(conn: sqlite3.Connection, rs: RunningStudy, participant_id: int, name: str, status: str,
                  order_text: str) -> dict:
        return progress_body(rs, name, status, order_text, label_dicts(conn.execute(SQLITE_LABELS, (participant_id,))))

    async def _write(self, name: str, work: Callable[[sqlite3.Connection], Any]) -> Any:
        """``work(conn)`` in one BEGIN IMMEDIATE ... COMMIT under the writer lock: on the event loop if
        that need not wait, else in a worker thread that waits. An exception from ``work`` rolls back
        and propagates."""
        outcome = self._write_now(name, work)
        if outcome is _BUSY:
            outcome = await anyio.to_thread.run_sync(self._write_waiting, name, work)
        return outcome

    def _write_now(self, name: str, work):
        """``_write`` on the calling thread, never waiting; _BUSY if it would wait or must run again."""
        if not self._commit_ok or not self._write_lock.acquire(blocking=False):
            return _BUSY
        try:
            if not self._conn_lock.acquire(blocking=False):
                return _BUSY
            try:
                conn = self._conn
                try:
                    conn.execute("BEGIN IMMEDIATE")
                except sqlite3.OperationalError:  # "database is locked": another process is writing
                    return _BUSY
                return self._run(conn, name, work)
            except sqlite3.IntegrityError:  # another process created this participant: the retry resumes it
                return _BUSY
            finally:
                self._conn_lock.release()
        finally:
            self._write_lock.release()

    def _write_waiting(self, name: str, work):
        """``_write`` in a worker thread: waits for the writer lock, the connection and the file."""
        for attempt in range(2):
            with self._write_lock, self._waiting_lock:
                conn = self._waiting
                conn.execute("BEGIN IMMEDIATE")
                try:
                    return self._run(conn, name, work)
                except sqlite3.IntegrityError:  # another process inserted this participant meanwhile
                    if attempt:
                        raise SessionConflict("this participant is being created by another request; "
                                              "try again") from None
        raise AssertionError("unreachable")

    @staticmethod
    def _run(conn: sqlite3.Connection, name: str, work):
        """``work(conn)`` then COMMIT, in the transaction just begun; rolled back if anything fails."""
        try:
            with traced("session_sql", work=name):
                outcome = work(conn)
                conn.execute("COMMIT")
        except BaseException:
            rollback(conn)
            raise
        return outcome

    def dispose(self) -> None:
        with self._conn_lock:
            self._conn.close()
        with self._waiting_lock:
            self._waiting.close()


# ---------------------------------------------------------------- labels: group commit
#: a label's statements (qmark style, sqlite3)
SQLITE_PARTICIPANT_STATUS = "SELECT id, status FROM participants WHERE token_hash = ? AND study_id = ?"
SQLITE_LABEL = "SELECT id, label, revision FROM labels WHERE participant_id = ? AND clip = ? AND step = ?"
SQLITE_INSERT_LABEL = ("INSERT INTO labels (participant_id, clip, step, label, response_ms, revision, "
                       "created_at, updated_at, answered_early, page_hidden) VALUES (?, ?, ?, ?, ?, 1, ?, ?, ?, ?)")
SQLITE_UPDATE_LABEL = ("UPDATE labels SET label = ?, response_ms = ?, revision = ?, updated_at = ?, answered_early = ?, "
                       "page_hidden = ? WHERE id = ?")
SQLITE_INSERT_EVENT = ("INSERT INTO label_events (participant_id, clip, step, label, response_ms, revision, "
                       "created_at, answered_early, page_hidden) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)")


class _Queued(Protocol):
    """A write as the group commit queues it: the loop and future its request awaits."""

    loop: asyncio.AbstractEventLoop | None
    future: asyncio.Future | None


W = TypeVar("W", bound=_Queued)


class GroupCommitWriter(Generic[W]):
    """Group commit for SQLite: one thread owns one connection and saves queued writes together.

    Each request's future gets its outcome only after the COMMIT of the group that holds
    its write has returned (acknowledged = committed). A subclass's ``_save`` does one
    write's work in the group's transaction (the token lookup and the status check
    included, so a session submitted just before cannot write). A group is one
    ``BEGIN IMMEDIATE`` ... ``COMMIT`` under this process's writer lock
    (app.core.db.write_lock), so it serialises with every other writer of the process.

    Why: on a 2-core machine a threadpool hop per label (and a commit per label) cost
    more than the database work itself; with 200 participants the queue fills while one
    group commits and the next group takes all of it. When nothing is committing,
    ``save_now`` commits the label on the event loop itself, which is cheaper still.
    """

    def __init__(self, engine: Engine) -> None:
        self._conn = open_sqlite_connection(engine)  # autocommit mode: the writer issues BEGIN/COMMIT itself
        # checkpoints are WalCheckpointer's: one run by a COMMIT here (SQLite's default once the log
        # holds 1,000 pages) copies pages and fsyncs twice with the writer lock held, and every label waits
        self._conn.execute("PRAGMA wal_autocheckpoint=0")
        self._lock = write_lock(engine) or threading.Lock()
        #: timestamps stored exactly as the ORM and the text() path store them
        timestamp_type = DateTime(timezone=True).dialect_impl(engine.dialect)
        self._timestamp = _processor(timestamp_type.bind_processor(engine.dialect))
        self._queue: queue.SimpleQueue[W | None] = queue.SimpleQueue()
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

    def submit(self, write: W) -> None:
        with self._pending_lock:
            self._pending += 1
        self._queue.put(write)

    def save_now(self, write: W) -> Any:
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

    async def save(self, write: W) -> Any:
        """The revision once the label is committed, or why it was refused: on the loop or through the thread."""
        outcome = self.save_now(write)
        if outcome is not None:
            return outcome
        return await self.save_queued(write)

    async def save_queued(self, write: W) -> Any:
        """The outcome of ``write`` saved by the writer thread (never on the event loop)."""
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

    def _commit_group(self, group: list[W]) -> list:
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

    def _transaction(self, group: list[W]) -> list:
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

    def _save(self, conn: sqlite3.Connection, w: W) -> Any:
        """One write's work in the group's open transaction: its outcome (an exception object: nothing written)."""
        raise NotImplementedError


class SQLiteLabelWriter(GroupCommitWriter[LabelWrite]):
    """The labels' group commit: a revision, or why the label was refused.

    Why: on a 2-core machine a threadpool hop per label (and a commit per label) cost
    more than the database work itself; with 200 participants the queue fills while one
    group commits and the next group takes all of it. When nothing is committing,
    ``save_now`` commits the label on the event loop itself, which is cheaper still.
    """

    def _save(self, conn: sqlite3.Connection, w: LabelWrite) -> int | Refusal:
        who = conn.execute(SQLITE_PARTICIPANT_STATUS, (w.token_hash, w.study_id)).fetchone()
        if who is None:
            return Unauthenticated()
        participant_id, status = who
        if status in FINISHED:
            return SessionFinished()
        row = conn.execute(SQLITE_LABEL, (participant_id, w.clip, w.step)).fetchone()
        now = self._timestamp(utcnow())
        if row is None:
            revision = 1
            conn.execute(SQLITE_INSERT_LABEL, (participant_id, w.clip, w.step, w.label, w.response_ms, now, now,
                                               w.answered_early, w.page_hidden))
        elif row[1] == w.label:
            return row[2]
        elif row[2] >= w.max_revisions:
            return RevisionLimit(w.max_revisions)
        else:
            revision = row[2] + 1
            conn.execute(SQLITE_UPDATE_LABEL, (w.label, w.response_ms, revision, now, w.answered_early, w.page_hidden,
                                               row[0]))
        conn.execute(SQLITE_INSERT_EVENT, (participant_id, w.clip, w.step, w.label, w.response_ms, revision, now,
                                           w.answered_early, w.page_hidden))
        return revision


def _deliver(group: list[W], outcomes: list) -> None:
    """Hand each outcome to its request's event loop: one wake-up per loop, not per label."""
    by_loop: dict[asyncio.AbstractEventLoop, list] = {}
    for write, outcome in zip(group, outcomes):
        assert write.loop is not None  # set by save before submit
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


# ---------------------------------------------------------------- teach answers: the same group commit
#: a teach answer's statements (the learner's rebuild reads the session and its answers)
SQLITE_TEACH_COUNT = "SELECT count(*) FROM teach_feedback WHERE participant_id = ?"
SQLITE_TEACH_SESSION = "SELECT seed, plan, classifier FROM teach_sessions WHERE participant_id = ?"
SQLITE_TEACH_ANSWERS = "SELECT answer FROM teach_feedback WHERE participant_id = ? ORDER BY seq"
SQLITE_TEACH_EPISODES = ("SELECT episode, taught, episode_return FROM teach_episodes WHERE participant_id = ? "
                         "ORDER BY episode")
SQLITE_TEACH_STORED = "SELECT answer FROM teach_feedback WHERE participant_id = ? AND episode = ? AND step = ?"
_FEEDBACK_COLUMNS = ("participant_id", "seq", "episode", "step", "state_x", "state_y", "action", "answer", "decision",
                     "value", "reward", "response_ms", "created_at", "answered_early", "page_hidden")
_EPISODE_COLUMNS = ("participant_id", "episode", "taught", "episode_return", "created_at")
SQLITE_INSERT_FEEDBACK = (f"INSERT INTO teach_feedback ({', '.join(_FEEDBACK_COLUMNS)}) "
                          f"VALUES ({', '.join('?' * len(_FEEDBACK_COLUMNS))})")
SQLITE_INSERT_EPISODE = (f"INSERT INTO teach_episodes ({', '.join(_EPISODE_COLUMNS)}) "
                         f"VALUES ({', '.join('?' * len(_EPISODE_COLUMNS))})")


@dataclass(slots=True)
class TeachWrite:
    """One answer for :class:`SQLiteTeachWriter`: who (by token hash), what, and (when queued) the
    loop and future its request awaits. ``_advanced``: the learner and outcome of an answer that
    moved a learner on in memory and waits for its COMMIT."""

    runtime: TeachRuntime
    token_hash: str
    episode: int
    step: int
    answer: str
    response_ms: int
    loop: asyncio.AbstractEventLoop | None = None
    future: asyncio.Future | None = None
    #: what the page saw (TeachAnswerIn's answered_early, page_hidden); None: it did not say
    answered_early: bool | None = None
    page_hidden: bool | None = None
    _participant: int | None = None
    _live: teach_rules._Live | None = None
    _advanced: AnswerOutcome | None = None


class SQLiteTeachWriter(GroupCommitWriter[TeachWrite]):
    """The same group commit as the labels', saving teach answers: one answer = the participant lookup,
    the learner's step and its rows, in the group's ``BEGIN IMMEDIATE`` ... ``COMMIT``.

    Every learner change of an answer on this file happens under the process's writer lock
    (on the event loop through ``save_now``, or in the writer thread), so answers of one
    participant take turns without the learner's own lock. The answer count is checked in
    the transaction, so a learner behind what another process committed is rebuilt first.
    After the COMMIT the in-memory copy takes the answer (its count, its episodes) and the
    reply is built; if the transaction fails, every learner the group moved on is dropped
    (the next request rebuilds it from what was committed) and each answer is retried alone.

    Why: through the ORM an answer cost about 1.6 ms of server CPU besides the learner's
    0.3 ms (BENCHMARKS.md, teach mode); the label PUT's plain-sqlite3 path costs a fraction.
    """

    def save_now(self, write: TeachWrite) -> Any:
        try:
            outcome = super().save_now(write)
        except BaseException:
            _abort(write)
            raise
        return None if outcome is None else _finish(write, outcome)

    def _transaction(self, group: list[TeachWrite]) -> list:
        try:
            outcomes = super()._transaction(group)
        except BaseException:
            for write in group:
                _abort(write)
            raise
        return [_finish(w, o) for w, o in zip(group, outcomes)]

    def _save(self, conn: sqlite3.Connection, w: TeachWrite) -> Any:
        """The answer's work in the open transaction: an exception object (nothing written) or True."""
        rt = w.runtime
        who = conn.execute(SQLITE_PARTICIPANT_STATUS, (w.token_hash, rt.rs.study.id)).fetchone()
        if who is None:
            return Unauthenticated()
        participant_id, status = who
        if status in FINISHED:
            return TeachConflict(FINISHED_DETAIL)
        try:
            teach_rules._check_answer_offered(rt, w.answer)
        except ValueError as e:
            return e
        answered = conn.execute(SQLITE_TEACH_COUNT, (participant_id,)).fetchone()[0]
        live = rt._slot(participant_id)
        if live is None or live.answered != answered:
            live = _sqlite_rebuild(conn, rt, participant_id)
            if live is None:
                return TeachConflict("this session has no learner yet; POST /api/teach/session first")
        learner = live.learner
        w._participant, w._live = participant_id, live
        if (w.episode, w.step) != (learner.episode_, learner.step_) or learner.done_:
            stored = conn.execute(SQLITE_TEACH_STORED, (participant_id, w.episode, w.step)).fetchone()
            try:
                teach_rules.check_retry(stored and stored[0], w.episode, w.step, w.answer, learner)
            except TeachConflict as e:
                return e
            return True
        w._advanced = outcome = learner.answer(DELTA_OF_ANSWER[w.answer])
        feedback, episodes = teach_rules.outcome_rows(participant_id, live.answered, outcome, w.answer,
                                                      w.response_ms, rt.plan, self._timestamp(utcnow()),
                                                      answered_early=w.answered_early, page_hidden=w.page_hidden)
        conn.execute(SQLITE_INSERT_FEEDBACK, tuple(feedback[c] for c in _FEEDBACK_COLUMNS))
        if episodes:
            conn.executemany(SQLITE_INSERT_EPISODE, [tuple(e[c] for c in _EPISODE_COLUMNS) for e in episodes])
        return True


def _sqlite_rebuild(conn, rt: TeachRuntime, participant_id: int) -> teach_rules._Live | None:
    """:func:`_load_live`'s rebuild, read through the writer's sqlite3 connection."""
    row = conn.execute(SQLITE_TEACH_SESSION, (participant_id,)).fetchone()
    if row is None:
        return None
    seed, plan, classifier = row
    answers = [a for (a,) in conn.execute(SQLITE_TEACH_ANSWERS, (participant_id,))]
    episodes = [{"episode": e, "taught": bool(t), "return": r}
                for e, t, r in conn.execute(SQLITE_TEACH_EPISODES, (participant_id,))]
    return teach_rules._live_from_stored(rt, participant_id, json.loads(plan), seed,
                             None if classifier is None else json.loads(classifier), answers, episodes)


def _abort(w: TeachWrite) -> None:
    """The transaction of ``w`` failed: drop the learner it used (moved on, or rebuilt from rows of
    this transaction that are now rolled back), so the next request rebuilds it from what was committed."""
    if w._participant is not None:
        w.runtime.forget(w._participant)
    w._participant, w._live, w._advanced = None, None, None


def _finish(w: TeachWrite, outcome):
    """After the COMMIT: the in-memory copy takes the answer; the reply's state (or the outcome's exception)."""
    if isinstance(outcome, BaseException):
        return outcome
    live, advanced = w._live, w._advanced
    assert live is not None  # _save set it for every answer it did not refuse
    w._participant, w._live, w._advanced = None, None, None
    if advanced is not None:
        teach_rules._committed(live, advanced)
    return teach_rules.state_body(w.runtime, live.learner, live.episodes, live.answered)


# ---------------------------------------------------------------- comparisons: the same group commit
SQLITE_COMPARE_TRIAL = ("SELECT role, left, right, ready_at_ms FROM compare_trials "
                        "WHERE participant_id = ? AND seq = ?")
SQLITE_COMPARE_STORED = "SELECT choice FROM comparisons WHERE participant_id = ? AND seq = ?"
SQLITE_COMPARE_COUNT = "SELECT count(*) FROM comparisons WHERE participant_id = ?"
SQLITE_INSERT_COMPARISON = ("INSERT INTO comparisons (participant_id, seq, role, left_key, right_key, choice, "
                            "response_ms, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?)")


@dataclass(slots=True)
class CompareWrite:
    """One answer for :class:`SQLiteCompareWriter`: who (by token hash), which pair, the choice."""

    runtime: CompareRuntime
    token_hash: str
    seq: int
    choice: str
    response_ms: int
    at_ms: int
    loop: asyncio.AbstractEventLoop | None = None
    future: asyncio.Future | None = None


SQLITE_COMPARE_WHO = "SELECT id, status, comprehension_passed FROM participants WHERE token_hash = ? AND study_id = ?"
SQLITE_COMPARE_SHOWN = "SELECT count(*) FROM compare_trials WHERE participant_id = ?"
SQLITE_COMPARE_LAST = "SELECT seq, role, left, right, watch_ms FROM compare_trials WHERE participant_id = ? AND seq = ?"
SQLITE_COMPARE_COUNT_MAIN = ("SELECT count(*) FROM comparisons JOIN participants ON participants.id = "
                             "comparisons.participant_id WHERE participants.study_id = ? AND comparisons.role = 'main'")
SQLITE_COMPARE_MAIN_ANSWERS = (
    "SELECT comparisons.id, comparisons.choice, compare_trials.left, compare_trials.right FROM comparisons "
    "JOIN compare_trials ON compare_trials.participant_id = comparisons.participant_id "
    "AND compare_trials.seq = comparisons.seq JOIN participants ON participants.id = comparisons.participant_id "
    "WHERE participants.study_id = ? AND comparisons.role = 'main' AND comparisons.id > ? "
    "ORDER BY comparisons.id LIMIT ?")
SQLITE_COMPARE_SHOWN_MAIN = ("SELECT left, right FROM compare_trials WHERE participant_id = ? AND role = 'main' "
                             "ORDER BY seq")
_TRIAL_COLUMNS = ("participant_id", "seq", "role", "left", "right", "expected", "basis", "watch_ms", "ready_at_ms",
                  "shown_at")
SQLITE_INSERT_TRIAL = (f"INSERT INTO compare_trials ({', '.join(_TRIAL_COLUMNS)}) "
                       f"VALUES ({', '.join('?' * len(_TRIAL_COLUMNS))})")


@dataclass(slots=True)
class CompareTrialWrite:
    """A request for the next pair for :class:`SQLiteCompareWriter`: who (by token hash)."""

    runtime: CompareRuntime
    token_hash: str
    loop: asyncio.AbstractEventLoop | None = None
    future: asyncio.Future | None = None


class SQLiteCompareWriter(GroupCommitWriter[CompareWrite | CompareTrialWrite]):
    """The labels' group commit, saving comparisons and the pairs shown.

    An answer: the participant lookup, the shown pair, the rules of app.services.compare
    (check_answer, answer_body) and one INSERT, in the group's transaction. The next pair:
    the participant lookup, the counts, and when a new pair is due its choice
    (app.services.compare.new_trial, from the answers read in the same transaction) and one
    INSERT; always in the writer thread, as choosing is CPU work the event loop must not do.

    Why: through the ORM the pair's request cost ~47 ms of server CPU under load (BENCHMARKS.md,
    compare mode), and the answers waited behind it on the same event loop.
    """

    async def save(self, write: CompareWrite | CompareTrialWrite) -> Any:
        if isinstance(write, CompareTrialWrite):
            return await self.save_queued(write)
        return await super().save(write)

    def _transaction(self, group: list[CompareWrite | CompareTrialWrite]) -> list:
        try:
            outcomes = super()._transaction(group)
        except BaseException:
            # a pair's choice may have read answers of this rolled-back transaction into the runtime
            for write in group:
                write.runtime.forget_answers()
            raise
        for write in group:  # a pair found a newer basis due: its fit starts now, on committed answers
            if isinstance(write, CompareTrialWrite):
                write.runtime.start_due_fit()
        return outcomes

    def _save(self, conn: sqlite3.Connection, w: CompareWrite | CompareTrialWrite) -> Any:
        if isinstance(w, CompareTrialWrite):
            return self._save_trial(conn, w)
        rt = w.runtime
        who = conn.execute(SQLITE_PARTICIPANT_STATUS, (w.token_hash, rt.rs.study.id)).fetchone()
        if who is None:
            return Unauthenticated()
        participant_id, status = who
        if status in FINISHED:
            return CompareConflict(FINISHED_DETAIL)
        row = conn.execute(SQLITE_COMPARE_TRIAL, (participant_id, w.seq)).fetchone()
        trial = None if row is None else (row[0], compare_rules.Clip.from_dict(json.loads(row[1])).key,
                                          compare_rules.Clip.from_dict(json.loads(row[2])).key, row[3])
        stored = conn.execute(SQLITE_COMPARE_STORED, (participant_id, w.seq)).fetchone()
        try:
            new = compare_rules.check_answer(rt, trial, stored and stored[0], w.seq, w.choice, w.at_ms)
        except (CompareConflict, ValueError) as e:
            return e
        if new:
            assert trial is not None  # check_answer refuses a pair not shown
            conn.execute(SQLITE_INSERT_COMPARISON, (participant_id, w.seq, trial[0], trial[1], trial[2], w.choice,
                                                    w.response_ms, self._timestamp(utcnow())))
        answered = conn.execute(SQLITE_COMPARE_COUNT, (participant_id,)).fetchone()[0]
        return compare_rules.answer_body(rt, w.seq, w.choice, answered)

    def _save_trial(self, conn: sqlite3.Connection, w: CompareTrialWrite) -> Any:
        """app.services.compare.next_trial through this connection: the CompareTrialOut body, or the refusal."""
        rt = w.runtime
        who = conn.execute(SQLITE_COMPARE_WHO, (w.token_hash, rt.rs.study.id)).fetchone()
        if who is None:
            return Unauthenticated()
        participant_id, status, passed = who
        try:
            compare_rules.check_may_see_pairs(rt, status, None if passed is None else bool(passed))
        except CompareConflict as e:
            return e
        answered = conn.execute(SQLITE_COMPARE_COUNT, (participant_id,)).fetchone()[0]
        shown = conn.execute(SQLITE_COMPARE_SHOWN, (participant_id,)).fetchone()[0]
        if shown > answered:  # the pair shown last is not answered yet: show it again
            seq, role, left, right, watch_ms = conn.execute(SQLITE_COMPARE_LAST, (participant_id, shown - 1)).fetchone()
            return compare_rules.trial_body(rt, (seq, role, json.loads(left), json.loads(right), watch_ms), answered)
        if shown >= rt.plan.trials:
            return compare_rules.trial_body(rt, None, answered)
        study_id = rt.rs.study.id

        def fetch(after: int, limit: int) -> list[tuple]:
            return [(i, choice, json.loads(left), json.loads(right)) for i, choice, left, right in
                    conn.execute(SQLITE_COMPARE_MAIN_ANSWERS, (study_id, after, limit))]

        n_main = conn.execute(SQLITE_COMPARE_COUNT_MAIN, (study_id,)).fetchone()[0]
        shown_main = [(compare_rules.Clip.from_dict(json.loads(left)).key,
                       compare_rules.Clip.from_dict(json.loads(right)).key)
                      for left, right in conn.execute(SQLITE_COMPARE_SHOWN_MAIN, (participant_id,))]
        values = compare_rules.new_trial(rt, participant_id, shown, n_main,
                                         lambda basis: rt.main_answers_from(fetch, basis), shown_main)
        stored = {**values, "left": json.dumps(values["left"]), "right": json.dumps(values["right"]),
                  "shown_at": self._timestamp(values["shown_at"])}
        conn.execute(SQLITE_INSERT_TRIAL, tuple(stored[c] for c in _TRIAL_COLUMNS))
        return compare_rules.trial_body(rt, compare_rules.shown_pair(values), answered)


# ---------------------------------------------------------------- the store
_SESSION_STORES = PerSQLiteFile(SQLiteSessionStore, close=SQLiteSessionStore.dispose)
_LABEL_WRITERS = PerSQLiteFile(SQLiteLabelWriter)
_TEACH_WRITERS = PerSQLiteFile(SQLiteTeachWriter)
_COMPARE_WRITERS = PerSQLiteFile(SQLiteCompareWriter)


def sqlite_session_store(engine: Engine) -> SQLiteSessionStore:
    """The session store of a SQLite file ``engine`` (made on first use; closed with the engine)."""
    return _SESSION_STORES.get(engine)


def sqlite_label_writer(engine: Engine) -> SQLiteLabelWriter:
    """The label group-commit writer of a SQLite file ``engine`` (started on first use; stops with the engine)."""
    return _LABEL_WRITERS.get(engine)


def sqlite_teach_writer(engine: Engine) -> SQLiteTeachWriter:
    """The teach answers' group-commit writer of a SQLite file ``engine``, likewise."""
    return _TEACH_WRITERS.get(engine)


class SQLiteLabelStore:
    """save_label and save_answer through the file's group-commit writers (the LabelStore of base).

    The writers start on first use (a label study never starts the teach writer) and stop
    with the engine, after committing what is queued.
    """

    def __init__(self, engine: Engine) -> None:
        self._engine = engine

    async def save_label(self, rs: RunningStudy, token: str | None, clip: int, step: int, label: str,
                         response_ms: int, *, answered_early: bool | None = None,
                         page_hidden: bool | None = None) -> int | Refusal:
        if not token_ok(token):
            return Unauthenticated()
        return await sqlite_label_writer(self._engine).save(
            LabelWrite(token_hash(token), rs.study.id, clip, step, label, response_ms, rs.max_revisions,
                       answered_early=answered_early, page_hidden=page_hidden))

    async def save_answer(self, rt: TeachRuntime, token: str | None, episode: int, step: int, answer: str,
                          response_ms: int, *, answered_early: bool | None = None,
                          page_hidden: bool | None = None) -> dict:
        if not token_ok(token):
            raise Unauthenticated()
        outcome = await sqlite_teach_writer(self._engine).save(
            TeachWrite(rt, token_hash(token), episode, step, answer, response_ms, answered_early=answered_early,
                       page_hidden=page_hidden))
        if isinstance(outcome, BaseException):  # a refusal from the loop; a queued one other than 401 is raised
            raise outcome
        return outcome

    async def save_comparison(self, rt: CompareRuntime, token: str | None, seq: int, choice: str,
                              response_ms: int) -> dict:
        if not token_ok(token):
            raise Unauthenticated()
        outcome = await _COMPARE_WRITERS.get(self._engine).save(
            CompareWrite(rt, token_hash(token), seq, choice, response_ms, compare_rules.now_ms()))
        if isinstance(outcome, BaseException):  # a refusal from the loop; a queued one other than 401 is raised
            raise outcome
        return outcome

    async def next_comparison(self, rt: CompareRuntime, token: str | None) -> dict:
        if not token_ok(token):
            raise Unauthenticated()
        outcome = await _COMPARE_WRITERS.get(self._engine).save(CompareTrialWrite(rt, token_hash(token)))
        if isinstance(outcome, BaseException):
            raise outcome
        return outcome

    async def close(self) -> None:
        """Nothing lives on the event loop: the writers stop with the engine."""
