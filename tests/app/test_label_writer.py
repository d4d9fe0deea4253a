"""The SQLite group-commit writer thread: the path a label takes when it cannot be
committed on the event loop (synchronous=FULL, or another writer holds the lock).

The rest of tests/app runs with synchronous=NORMAL, where an uncontended label commits
on the event loop; here FULL forces every label through the writer thread, which must
keep exactly the same semantics: acknowledged = committed, one row per action, events.
"""

import threading

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from app.core.config import load_settings
from app.main import create_app
from app.models import Label, LabelEvent
from app.services.stores import sqlite as sqlite_store
from tests.app.utils.participants import ADMIN_TOKEN, every_action, start_participant


@pytest.fixture
def app(tmp_path, media_root):
    settings = load_settings(DATA_DIR=tmp_path, MEDIA_DIR=media_root,
                             DATABASE_URL=f"sqlite:///{tmp_path / 'clear_study.sqlite'}",
                             ADMIN_TOKEN=ADMIN_TOKEN, PSEUDONYM_SECRET="test-pseudonym-secret",
                             ENVIRONMENT="development", ONE_SESSION_PER_WORKER=None, SQLITE_SYNCHRONOUS="FULL")
    application = create_app(settings)
    yield application
    application.state.engine.dispose()


@pytest.fixture
def queued(monkeypatch):
    """Count the labels handed to the writer thread."""
    calls = []
    real_submit = sqlite_store.SQLiteLabelWriter.submit

    def submit(self, write):
        calls.append((write.clip, write.step))
        return real_submit(self, write)

    monkeypatch.setattr(sqlite_store.SQLiteLabelWriter, "submit", submit)
    return calls


def put(client, session, clip, step, label="good", response_ms=900):
    return client.put(f"/api/labels/{clip}/{step}", json={"label": label, "response_ms": response_ms},
                      headers=session["headers"])


def test_every_label_goes_through_the_thread_with_the_same_semantics(app, queued):
    with TestClient(app) as client:
        s = start_participant(client)
        assert put(client, s, 0, 0).json() == {"clip": 0, "step": 0, "label": "good", "revision": 1}
        assert put(client, s, 0, 0).json()["revision"] == 1  # identical repeat: no-op
        assert put(client, s, 0, 0, "bad").json()["revision"] == 2  # changed: overwrite + event
        assert put(client, s, 0, 1).status_code == 200
        assert client.put("/api/labels/0/2", json={"label": "good", "response_ms": 1},
                          headers={"X-Session-Token": "not-a-token"}).status_code == 401
    assert len(queued) == 5
    with app.state.sessionmaker() as db:
        rows = db.execute(select(Label.clip, Label.step, Label.label, Label.revision).order_by(Label.id)).all()
        assert [tuple(r) for r in rows] == [(0, 0, "bad", 2), (0, 1, "good", 1)]
        events = db.execute(select(LabelEvent.label, LabelEvent.revision).order_by(LabelEvent.id)).all()
        assert [tuple(e) for e in events] == [("good", 1), ("bad", 2), ("good", 1)]


def test_concurrent_labels_are_each_committed_once_before_their_200(app):
    """Many participants at once: each 200 means its row is there, and no row is duplicated."""
    with TestClient(app) as client:
        sessions = [start_participant(client, "synthetic", worker_id=f"T{i}") for i in range(8)]
        acknowledged, failures = [], []

        def participant(s):
            for clip, step in every_action():
                r = put(client, s, clip, step)
                (acknowledged if r.status_code == 200 else failures).append((s["participant"], clip, step))

        threads = [threading.Thread(target=participant, args=(s,)) for s in sessions]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert failures == []
    assert len(acknowledged) == 8 * len(every_action())
    with app.state.sessionmaker() as db:
        assert db.execute(select(func.count()).select_from(Label)).scalar_one() == len(acknowledged)
        duplicated = db.execute(select(Label.participant_id, Label.clip, Label.step)
                                .group_by(Label.participant_id, Label.clip, Label.step)
                                .having(func.count() > 1)).all()
        assert duplicated == []


def test_a_submitted_session_cannot_write_through_the_thread(app):
    with TestClient(app) as client:
        s = start_participant(client)
        for clip, step in every_action():
            assert put(client, s, clip, step).status_code == 200
        assert client.post("/api/complete", headers=s["headers"]).status_code == 200
        assert client.post("/api/submitted", headers=s["headers"]).status_code == 200
        r = put(client, s, 0, 0, "bad")
        assert r.status_code == 409
    with app.state.sessionmaker() as db:
        assert db.execute(select(Label.label).where(Label.clip == 0, Label.step == 0)).scalar_one() == "good"


def test_the_revision_cap_is_a_409_through_the_thread(app, queued):
    """A label changed MAX_REVISIONS - 1 times refuses the next change with 409 (it was a 500 from the thread)."""
    with TestClient(app) as client:
        s = start_participant(client)
        cap = app.state.running_study.max_revisions
        for i in range(cap):
            assert put(client, s, 0, 0, ("good", "bad")[i % 2]).json()["revision"] == i + 1
        refused = put(client, s, 0, 0, ("good", "bad")[cap % 2])
        assert refused.status_code == 409 and "the most allowed" in refused.json()["detail"]
        assert len(queued) == cap + 1
    with app.state.sessionmaker() as db:
        assert db.execute(select(func.count()).select_from(LabelEvent)).scalar_one() == cap


def test_the_write_ahead_log_is_checkpointed_while_serving(tmp_path, media_root, monkeypatch):
    """The fast paths never checkpoint on the event loop (wal_autocheckpoint=0), so only the
    server's checkpointer moves committed labels from the -wal file into the database file;
    without it the -wal file grows without bound over a study and the database file not at all."""
    import time

    import app.core.db

    monkeypatch.setattr(app.core.db, "CHECKPOINT_INTERVAL_S", 0.05)
    db_path = tmp_path / "clear_study.sqlite"
    settings = load_settings(DATA_DIR=tmp_path, MEDIA_DIR=media_root, DATABASE_URL=f"sqlite:///{db_path}",
                             ADMIN_TOKEN=ADMIN_TOKEN, PSEUDONYM_SECRET="test-pseudonym-secret",
                             ENVIRONMENT="development", ONE_SESSION_PER_WORKER=None)
    application = create_app(settings)
    checkpointer = application.state.wal_checkpointer
    try:
        with TestClient(application) as client:
            time.sleep(0.3)  # let the start-up writes be checkpointed first
            size_before = db_path.stat().st_size
            for i in range(30):
                s = start_participant(client, "synthetic", worker_id=f"C{i}")
                for clip, step in every_action():
                    assert put(client, s, clip, step).status_code == 200
            deadline = time.monotonic() + 10
            while db_path.stat().st_size <= size_before and time.monotonic() < deadline:
                time.sleep(0.05)
            assert db_path.stat().st_size > size_before
    finally:
        application.state.engine.dispose()
    assert not checkpointer._thread.is_alive()  # stopped with the engine


def test_the_checkpointer_outlives_a_locked_database_at_start_up(tmp_path):
    """Seen under load: the checkpointer's first connection found the file locked (a
    migration holding it) and its thread died, so the log was never checkpointed again."""
    import sqlite3
    import time

    from app.core.db import WalCheckpointer, make_engine

    db_path = tmp_path / "locked.sqlite"
    holder = sqlite3.connect(db_path, isolation_level=None)  # rollback journal: WAL needs the file to itself
    holder.execute("CREATE TABLE t (x BLOB)")
    holder.execute("BEGIN EXCLUSIVE")
    engine = make_engine(f"sqlite:///{db_path}")
    checkpointer = WalCheckpointer(engine, interval_s=0.02)
    try:
        time.sleep(0.3)  # several attempts, all on a locked file
        assert checkpointer._thread.is_alive()
        holder.execute("ROLLBACK")
        holder.close()
        writer = sqlite3.connect(db_path, isolation_level=None)
        writer.execute("PRAGMA journal_mode=WAL")
        writer.execute("PRAGMA wal_autocheckpoint=0")
        size_before = db_path.stat().st_size
        writer.execute("INSERT INTO t VALUES (zeroblob(200000))")
        deadline = time.monotonic() + 10
        while db_path.stat().st_size <= size_before and time.monotonic() < deadline:
            time.sleep(0.02)
        assert db_path.stat().st_size > size_before  # only a checkpoint moves the row into the file
        writer.close()
    finally:
        engine.dispose()
    assert not checkpointer._thread.is_alive()


def _wal_bytes(db_path) -> int:
    wal = db_path.with_name(db_path.name + "-wal")
    return wal.stat().st_size if wal.exists() else 0


def test_the_log_stays_bounded_while_writes_continue(tmp_path):
    """Writes that never pause (under the writer lock, as the app's writers take it) never let a
    PASSIVE checkpoint start the log over; the RESTART above the bound does, each time."""
    import time

    from app.core.db import WAL_KEEP_BYTES, WalCheckpointer, make_engine, open_sqlite_connection, write_lock

    db_path = tmp_path / "busy.sqlite"
    engine = make_engine(f"sqlite:///{db_path}")
    writer = open_sqlite_connection(engine)
    writer.execute("PRAGMA wal_autocheckpoint=0")
    writer.execute("CREATE TABLE t (x BLOB)")
    bound = 256 * 1024
    checkpointer = WalCheckpointer(engine, interval_s=0.02, bound_bytes=bound)
    sizes = []
    try:
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:
            with write_lock(engine):
                writer.execute("INSERT INTO t VALUES (zeroblob(8000))")
            sizes.append(_wal_bytes(db_path))
            time.sleep(0.001)  # ~8 MB/s, more than 1,000 labels/s write (threading.Lock is not fair: no pause, no turn)
        assert checkpointer.restarts >= 2  # the log started over in place, under the writer lock
        # the bound plus what was written in one interval (about 20 ms of inserts here)
        assert max(sizes) < 4 * bound, max(sizes)
        cuts = checkpointer.truncations  # a pause of one interval under load may have cut it already
        with write_lock(engine):  # one last large write, then a pause: the file is cut to 0 bytes
            writer.execute("INSERT INTO t VALUES (zeroblob(5000000))")
        assert _wal_bytes(db_path) > WAL_KEEP_BYTES
        deadline = time.monotonic() + 10
        while checkpointer.truncations == cuts and time.monotonic() < deadline:
            time.sleep(0.02)
        assert checkpointer.truncations > cuts and _wal_bytes(db_path) == 0  # cut once the writes paused
    finally:
        writer.close()
        engine.dispose()


def test_the_checkpointer_never_holds_the_writers_while_a_reader_is_on_the_log(tmp_path):
    """A reader on the log makes the TRUNCATE busy. Waiting for it under the writer lock (SQLite's
    busy handler, up to 2 s) held every writer of the process for as long as the reader read;
    now the lock is given back at once, and the log starts over as soon as the reader is done."""
    import time

    from app.core.db import WalCheckpointer, make_engine, open_sqlite_connection, write_lock

    db_path = tmp_path / "read.sqlite"
    engine = make_engine(f"sqlite:///{db_path}")
    writer = open_sqlite_connection(engine)
    writer.execute("PRAGMA wal_autocheckpoint=0")
    writer.execute("CREATE TABLE t (x BLOB)")
    writer.execute("INSERT INTO t VALUES (zeroblob(400000))")  # the log is above the bound below
    reader = open_sqlite_connection(engine)
    reader.execute("BEGIN")
    assert reader.execute("SELECT count(*) FROM t").fetchone() == (1,)  # a snapshot on the log, held
    checkpointer = WalCheckpointer(engine, interval_s=0.02, bound_bytes=100_000)
    lock = write_lock(engine)
    waits = []
    try:
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            started = time.perf_counter()
            assert lock.acquire(timeout=1.0)
            waits.append(time.perf_counter() - started)
            lock.release()
            time.sleep(0.005)
        assert checkpointer.busy_restarts >= 2 and checkpointer.restarts == 0
        assert max(waits) < 0.5, max(waits)  # each attempt holds the lock for milliseconds
        reader.execute("COMMIT")
        deadline = time.monotonic() + 10
        while checkpointer.restarts == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert checkpointer.restarts >= 1
        writer.execute("INSERT INTO t VALUES (zeroblob(1000))")  # the first write after the restart ...
        assert writer.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchone()[1] < 10  # ... starts the log over
    finally:
        reader.close()
        writer.close()
        engine.dispose()


def test_no_connection_of_the_server_checkpoints_in_a_commit(app):
    """Only the checkpointer's thread checkpoints: a COMMIT on the label writer's or the pool's
    connection that checkpointed (SQLite's default from 1,000 pages of log on) would copy pages
    and fsync twice with the process's writer lock held, and every label would wait for it."""
    engine = app.state.engine
    writer = sqlite_store.sqlite_label_writer(engine)
    assert writer._conn.execute("PRAGMA wal_autocheckpoint").fetchone()[0] == 0
    assert writer._inline.execute("PRAGMA wal_autocheckpoint").fetchone()[0] == 0
    with engine.connect() as first, engine.connect() as second:  # a connection the pool had, and a new one
        for connection in (first, second):
            assert connection.exec_driver_sql("PRAGMA wal_autocheckpoint").scalar() == 0


def test_the_checkpointer_starts_the_log_over_before_the_next_writer_does(tmp_path):
    """Once a checkpoint has copied the whole log, the first writer starts it over and, with
    synchronous=NORMAL, fsyncs its new header before its COMMIT returns. The checkpointer writes
    first after each checkpoint that copied everything (WalCheckpointer._start_log_over), so the label
    committed next (on the event loop, say) only appends. A start-over changes the header's salts."""
    from pathlib import Path

    from app.core.db import WalCheckpointer, make_engine, open_sqlite_connection

    db_path = tmp_path / "over.sqlite"
    wal = Path(f"{db_path}-wal")
    engine = make_engine(f"sqlite:///{db_path}")
    writer, checkpointer = open_sqlite_connection(engine), open_sqlite_connection(engine)
    for connection in (writer, checkpointer):
        connection.execute("PRAGMA wal_autocheckpoint=0")
    writer.execute("CREATE TABLE t (x BLOB)")

    def salts() -> bytes:
        return wal.read_bytes()[16:24]

    def copy_all() -> None:
        _busy, log, done = checkpointer.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchone()
        assert log == done > 0

    try:
        writer.execute("INSERT INTO t VALUES (zeroblob(20000))")
        copy_all()
        before = salts()
        writer.execute("INSERT INTO t VALUES (zeroblob(100))")  # left to it, the next writer starts over
        assert salts() != before
        copy_all()
        before = salts()
        WalCheckpointer._start_log_over(checkpointer)
        started = salts()
        assert started != before
        writer.execute("INSERT INTO t VALUES (zeroblob(100))")  # after the checkpointer's: it appends
        assert salts() == started
        assert writer.execute("PRAGMA user_version").fetchone()[0] == 0  # written back unchanged
        assert writer.execute("SELECT count(*) FROM t").fetchone()[0] == 3
    finally:
        writer.close()
        checkpointer.close()
        engine.dispose()
