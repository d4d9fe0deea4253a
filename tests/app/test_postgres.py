"""Storage behaviours that must hold on every supported database, run on SQLite and a real PostgreSQL.

The ``database_url`` fixture (tests/conftest.py) gives each test an empty database
of its own on both backends: migrations up and down, the label store's idempotency, and
exactly one row per participant x clip x step when many requests race.
"""

from __future__ import annotations

import asyncio
from types import SimpleNamespace

import httpx
import psycopg
import pytest
import sqlalchemy as sa
from alembic import command
from sqlalchemy.orm import Session

import app.core.db
from app.core.config import load_settings
from app.core.db import alembic_config, make_engine, session_factory, upgrade_to_head
from app.core.faults import RETRY_AFTER_S, STORAGE_FAULT_DETAIL
from app.core.security import token_hash
from app.main import create_app
from app.models import Label, LabelEvent, Participant, StudyMeta
from app.services.labels import RevisionLimit, SessionFinished, Unauthenticated
from app.services.stores import stores_for
from app.services.stores.base import LabelWrite
from app.services.stores.postgres import PostgresLabelWriter, postgres_conninfo
from pipeline.study import load_study
from app import throwaway_postgres as pg
from tests.app.utils.participants import ADMIN_TOKEN, start_participant
from app.crowd_client import run_crowd

TABLES = {"study_meta", "participants", "labels", "label_events"}
#: the session token of the participant_id fixture's participant
TOKEN = "label-store-test-token"
TOKEN_HASH = token_hash(TOKEN)


@pytest.fixture
def engine(database_url):
    upgrade_to_head(database_url)
    engine = make_engine(database_url)
    yield engine
    engine.dispose()


@pytest.fixture
def participant_id(engine) -> int:
    study = load_study()
    with Session(engine) as db:
        db.add(StudyMeta(digest=study.digest(), study_id=study.id, definition={}))
        db.flush()
        p = Participant(study_id=study.id, study_digest=study.digest(), pseudonym="p" * 32, platform="synthetic",
                        token_hash=TOKEN_HASH, clip_order="0-1-2-3", status="started", raw_ids={})
        db.add(p)
        db.commit()
        return p.id


def table_names(url: str) -> set[str]:
    engine = sa.create_engine(url, poolclass=sa.pool.NullPool)
    try:
        return set(sa.inspect(engine).get_table_names())
    finally:
        engine.dispose()


def test_migrations_upgrade_downgrade_upgrade(database_url):
    upgrade_to_head(database_url)
    assert TABLES <= table_names(database_url)
    command.downgrade(alembic_config(database_url), "base")
    assert table_names(database_url) & TABLES == set()
    upgrade_to_head(database_url)
    assert TABLES <= table_names(database_url)


def test_upgrade_on_a_migrated_database_changes_nothing(database_url, engine, participant_id):
    upgrade_to_head(database_url)
    with Session(engine) as db:
        assert db.get(Participant, participant_id) is not None


def rows_for(engine, participant_id: int, model) -> list:
    with Session(engine) as db:
        return db.execute(sa.select(model).where(model.participant_id == participant_id)
                          .order_by(model.id)).scalars().all()


def run_label_stores(engine, n: int, work):
    """``work(*stores)`` with ``n`` label stores of ``engine``'s database (as many server workers) (see run_with)."""
    return run_with(lambda: stores_for(engine, session_factory(engine)).labels, n, work)


#: what the label store reads of the running study
RUNNING = SimpleNamespace(study=load_study(), max_revisions=20)


def save(store, clip, step, label, response_ms=900):
    return store.save_label(RUNNING, TOKEN, clip, step, label, response_ms)


def test_repeating_a_label_is_idempotent_and_a_change_is_one_event(engine, participant_id):
    async def work(store):
        return [await save(store, 0, 0, label, ms) for label, ms in (("good", 900), ("good", 950), ("bad", 1200))]

    assert run_label_stores(engine, 1, work) == [1, 1, 2]
    [row] = rows_for(engine, participant_id, Label)
    assert (row.label, row.response_ms, row.revision) == ("bad", 1200, 2)
    assert [(e.label, e.revision) for e in rows_for(engine, participant_id, LabelEvent)] == [("good", 1), ("bad", 2)]


def test_concurrent_identical_puts_leave_one_row_and_one_event(engine, participant_id):
    async def work(one, two):
        return await asyncio.gather(*(save(one if i % 2 else two, 1, 2, "good", 700 + i) for i in range(8)))

    assert run_label_stores(engine, 2, work) == [1] * 8
    assert len(rows_for(engine, participant_id, Label)) == 1
    assert len(rows_for(engine, participant_id, LabelEvent)) == 1


def test_concurrent_different_puts_keep_the_revision_history_exact(engine, participant_id):
    """Racing changes through two workers' stores are serialised: revisions 1..n, one event each, the
    row is the last change (a lost update would write one revision twice)."""
    labels = ["good", "bad"] * 4

    async def work(one, two):
        for clip in range(4):
            await asyncio.gather(*(save(one if i % 2 else two, clip, 0, labels[i], 500 + i)
                                   for i in range(len(labels))))

    run_label_stores(engine, 2, work)
    rows = {r.clip: r for r in rows_for(engine, participant_id, Label)}
    assert sorted(rows) == [0, 1, 2, 3]
    for clip, row in rows.items():
        events = [e for e in rows_for(engine, participant_id, LabelEvent) if e.clip == clip]
        assert [e.revision for e in events] == list(range(1, len(events) + 1))
        assert (row.revision, row.label) == (len(events), events[-1].label)


def test_concurrent_puts_to_every_action_store_each_once(engine, participant_id):
    actions = [(a.clip, a.step) for a in load_study().shown_actions()]
    work = actions * 3  # every action three times, all at once

    async def race(one, two):
        return await asyncio.gather(*(save(one if i % 2 else two, *w, "bad", 1000) for i, w in enumerate(work)))

    assert run_label_stores(engine, 2, race) == [1] * len(work)
    stored = [(r.clip, r.step) for r in rows_for(engine, participant_id, Label)]
    assert sorted(stored) == sorted(actions)


def test_missing_postgres_binaries_fail_with_the_package_to_install(monkeypatch):
    monkeypatch.setattr(pg.glob, "glob", lambda pattern: [])
    with pytest.raises(pg.PostgresUnavailable, match="apt-get install postgresql"):
        pg.ThrowawayPostgres()


def test_more_clients_than_connections_never_deadlock(database_url, media_root, tmp_path, monkeypatch):
    """Requests beyond the pool's capacity wait their turn; none waits forever for a connection.

    The pool is shrunk to 2 connections (SQLAlchemy's own arguments) so that 24 simulated
    participants in flight outnumber it by far, as 300 do the default pools.
    """
    real_create_engine = app.core.db.create_engine

    def two_connection_pool(url, **kwargs):
        if "poolclass" not in kwargs:  # the app's engine, not the migrations' NullPool one
            kwargs.update(pool_size=2, max_overflow=0, pool_timeout=5)
        return real_create_engine(url, **kwargs)

    monkeypatch.setattr(app.core.db, "create_engine", two_connection_pool)
    application = create_app(load_settings(DATA_DIR=tmp_path, MEDIA_DIR=media_root, DATABASE_URL=database_url,
                                           ADMIN_TOKEN=ADMIN_TOKEN, ENVIRONMENT="development"))

    async def crowd():
        async with application.router.lifespan_context(application):  # e.g. the worker-thread limit
            return await run_crowd("http://study.test", 24, concurrency=24, seed=5, timeout_s=120,
                                   transport=httpx.ASGITransport(app=application, raise_app_exceptions=False))

    try:
        runs = asyncio.run(crowd())
    finally:
        application.state.engine.dispose()
    assert [e for r in runs for e in r.errors] == []
    assert all(r.completed for r in runs) and len(runs) == 24


# PostgresLabelWriter: the label fast path on PostgreSQL (one statement per label, group commit)

on_postgres = pytest.mark.parametrize("database_url", [pytest.param("postgres", marks=pytest.mark.postgres)],
                                      indirect=True)


def write(clip=0, step=0, label="good", response_ms=900, *, token=TOKEN_HASH, max_revisions=20) -> LabelWrite:
    return LabelWrite(token, load_study().id, clip, step, label, response_ms, max_revisions)


def run_with(make, n: int, work):
    """``asyncio.run(work(*made))`` with ``n`` objects from ``make()`` (as many server workers, each with
    its own connection), each closed (``await x.close()``) after."""
    async def main():
        made = [make() for _ in range(n)]
        try:
            return await work(*made)
        finally:
            for x in made:
                await x.close()

    return asyncio.run(main())


def run_writers(engine, n_writers: int, work):
    """``work(*writers)`` with ``n_writers`` label writers on ``engine`` (see run_with)."""
    return run_with(lambda: PostgresLabelWriter(postgres_conninfo(engine)), n_writers, work)


@on_postgres
def test_postgres_writer_keeps_every_rule_of_a_label_save(engine, participant_id):
    """Repeat is a no-op, a change bumps the revision and logs an event, the cap refuses, unknown tokens
    and finished sessions are refused: the rules of app.services.labels, as the SQLite store keeps them."""
    async def work(writer):
        outcomes = [await writer.save(write(label=label, max_revisions=3)) for label in
                    ("good", "good", "bad", "good", "bad", "bad")]
        outcomes.append(await writer.save(write(token="u" * 64)))
        with Session(engine) as db:
            db.get(Participant, participant_id).status = "completed"
            db.commit()
        outcomes.append(await writer.save(write(clip=1)))
        return outcomes

    outcomes = run_writers(engine, 1, work)
    assert outcomes[:4] == [1, 1, 2, 3]  # then "bad" twice: over the cap of 3
    assert [type(o) for o in outcomes[4:]] == [RevisionLimit, RevisionLimit, Unauthenticated, SessionFinished]
    [row] = rows_for(engine, participant_id, Label)
    assert (row.label, row.revision) == ("good", 3)
    assert [(e.label, e.revision) for e in rows_for(engine, participant_id, LabelEvent)] == [
        ("good", 1), ("bad", 2), ("good", 3)]


@on_postgres
def test_concurrent_labels_are_committed_together_before_their_answers(engine, participant_id, monkeypatch):
    """60 labels at once: fewer transactions than labels, and each label is in the database when its save returns."""
    transactions = []
    real = PostgresLabelWriter._transaction

    async def counted(self, group, **kwargs):
        transactions.append(len(group))
        return await real(self, group, **kwargs)

    monkeypatch.setattr(PostgresLabelWriter, "_transaction", counted)
    actions = [(a.clip, a.step) for a in load_study().shown_actions()]
    work = [(clip, step, label) for clip, step in actions for label in ("good", "bad", "good", "bad")]

    async def one(writer, clip, step, label):
        revision = await writer.save(write(clip, step, label))
        with Session(engine) as db:  # committed: another connection sees it
            stored = db.execute(sa.select(Label.revision).where(
                Label.participant_id == participant_id, Label.clip == clip, Label.step == step)).scalar_one()
        return revision, stored

    results = run_writers(engine, 1, lambda writer: asyncio.gather(*(one(writer, *w) for w in work)))
    assert all(stored >= revision for revision, stored in results)
    assert sum(transactions) == len(work) and len(transactions) < len(work) / 4
    events = rows_for(engine, participant_id, LabelEvent)
    assert len(events) == len(work)  # every one alternates the label: 4 changes per action
    assert sorted((r.clip, r.step, r.revision) for r in rows_for(engine, participant_id, Label)) == sorted(
        (clip, step, 4) for clip, step in actions)


@on_postgres
def test_labels_racing_through_two_writers_keep_the_revision_history_exact(engine, participant_id):
    """Two workers' writers change the same labels at once: revisions 1..n without gaps, one event each,
    the row holds the last change; the same label sent twice at once is one row and one event."""
    labels = ["good", "bad"] * 4

    async def work(a, b):
        await asyncio.gather(*((a if i % 2 else b).save(write(clip, 0, labels[i], 500 + i))
                               for clip in range(4) for i in range(len(labels))))
        return await asyncio.gather(a.save(write(0, 1)), b.save(write(0, 1)))

    assert run_writers(engine, 2, work) == [1, 1]
    rows = {(r.clip, r.step): r for r in rows_for(engine, participant_id, Label)}
    events = rows_for(engine, participant_id, LabelEvent)
    for (clip, step), row in rows.items():
        history = [e for e in events if (e.clip, e.step) == (clip, step)]
        assert [e.revision for e in history] == list(range(1, len(history) + 1))
        assert (row.revision, row.label) == (len(history), history[-1].label)
    assert len([e for e in events if (e.clip, e.step) == (0, 1)]) == 1


@on_postgres
def test_a_failing_label_fails_alone_and_a_cancelled_request_still_commits(engine, participant_id):
    async def work(writer):
        bad = write(0, 1, response_ms=2**40)  # beyond PostgreSQL's integer: that statement fails
        results = await asyncio.gather(writer.save(write(0, 0)), writer.save(bad), writer.save(write(1, 0)),
                                       return_exceptions=True)
        gone = asyncio.ensure_future(writer.save(write(2, 0)))
        await asyncio.sleep(0)
        gone.cancel()  # the client left: its label is committed anyway
        return results

    first, failed, third = run_writers(engine, 1, work)
    assert (first, third) == (1, 1) and isinstance(failed, psycopg.errors.NumericValueOutOfRange)
    assert sorted((r.clip, r.step) for r in rows_for(engine, participant_id, Label)) == [(0, 0), (1, 0), (2, 0)]


@on_postgres
def test_label_puts_on_postgres_take_the_writer_and_a_full_disk_is_a_503(client, monkeypatch):
    calls = []
    real = PostgresLabelWriter._transaction

    async def counted(self, group, **kwargs):
        calls.append(len(group))
        return await real(self, group, **kwargs)

    monkeypatch.setattr(PostgresLabelWriter, "_transaction", counted)
    session = start_participant(client)
    first = client.put("/api/labels/0/0", json={"label": "good", "response_ms": 900}, headers=session["headers"])
    assert first.json() == {"clip": 0, "step": 0, "label": "good", "revision": 1} and calls == [1]

    async def disk_full(self, group, **kwargs):
        raise psycopg.errors.DiskFull("could not extend file: No space left on device")

    monkeypatch.setattr(PostgresLabelWriter, "_transaction", disk_full)
    full = client.put("/api/labels/0/1", json={"label": "bad", "response_ms": 900}, headers=session["headers"])
    assert full.status_code == 503 and full.headers["retry-after"] == str(RETRY_AFTER_S)
    assert full.json() == {"detail": STORAGE_FAULT_DETAIL}
    monkeypatch.setattr(PostgresLabelWriter, "_transaction", real)
    labels = client.get("/api/session", headers=session["headers"]).json()["labels"]
    assert [(lab["clip"], lab["step"]) for lab in labels] == [(0, 0)]


@on_postgres
def test_the_writer_reconnects_when_its_connection_is_terminated(engine, participant_id):
    """PostgreSQL restarting (or an admin terminating the backend) costs no request: the group runs on a new connection."""
    async def work(writer):
        first = await writer.save(write(0, 0))
        terminated = writer._connection._conn
        with engine.connect() as admin:
            admin.execute(sa.text("SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                                  "WHERE pid <> pg_backend_pid() AND datname = current_database()"))
        outcomes = first, await writer.save(write(0, 1)), await writer.save(write(0, 0, "bad"))
        assert terminated.closed and writer._connection._conn is not terminated
        return outcomes

    assert run_writers(engine, 1, work) == (1, 1, 2)
    assert len(rows_for(engine, participant_id, LabelEvent)) == 3


@on_postgres
def test_one_group_statement_keeps_each_labels_own_answer(engine, participant_id, monkeypatch):
    """Writes queued together: the same label twice goes to the next group (in order), an unknown token
    is refused alone, a repeat is answered from the stored row, and the rest is one statement."""
    transactions = []
    real = PostgresLabelWriter._transaction

    async def counted(self, group, **kwargs):
        transactions.append([(w.clip, w.step, w.label) for w in group])
        return await real(self, group, **kwargs)

    monkeypatch.setattr(PostgresLabelWriter, "_transaction", counted)

    async def work(writer):
        await writer.save(write(3, 0, "bad"))
        return await asyncio.gather(writer.save(write(0, 0, "good")), writer.save(write(0, 0, "bad")),
                                    writer.save(write(1, 0, token="u" * 64)), writer.save(write(3, 0, "bad")),
                                    writer.save(write(2, 0, "good")))

    first, changed, unknown, repeat, other = run_writers(engine, 1, work)
    assert (first, changed, repeat, other) == (1, 2, 1, 1) and isinstance(unknown, Unauthenticated)
    assert transactions[1:] == [[(0, 0, "good"), (1, 0, "good"), (3, 0, "bad"), (2, 0, "good")], [(0, 0, "bad")]]
    assert [(e.clip, e.label, e.revision) for e in rows_for(engine, participant_id, LabelEvent)] == [
        (3, "bad", 1), (0, "good", 1), (2, "good", 1), (0, "bad", 2)]
