"""The backup and restore of docs/operations/backups.md, done as written, on SQLite and PostgreSQL.

PostgreSQL: ``pg_dump --format=custom`` of the live database, ``createdb`` and
``pg_restore --no-owner`` into an empty one (Debian's client binaries, beside the
throwaway server's). SQLite: the online backup API while the app holds the database.
The restored database must give byte-identical exports, keep the label history, and
take new participants and labels (its id sequences were restored too).
"""

from __future__ import annotations

import sqlite3
import subprocess
import uuid
from pathlib import Path

import sqlalchemy as sa
from fastapi.testclient import TestClient

from app.main import create_app
from tests.app.utils.participants import admin_headers, label_all, mturk_ids, start_participant
from app.throwaway_postgres import find_postgres_bin

EXPORTS = ("/admin/export/labels.csv", "/admin/export/participants.csv", "/admin/export/labels.jsonl")


def libpq(url: str) -> str:
    """A SQLAlchemy ``postgresql+psycopg://`` URL as libpq (pg_dump, pg_restore) reads it."""
    return sa.make_url(url).set(drivername="postgresql").render_as_string(hide_password=False)


def run(*argv: str | Path) -> None:
    done = subprocess.run([str(a) for a in argv], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def backup_and_restore(database_url: str, tmp_path: Path) -> str:
    """Back up ``database_url`` and restore it into a new database; returns the new database's URL."""
    if database_url.startswith("sqlite"):
        backup = tmp_path / "backup.sqlite"
        with sqlite3.connect(sa.make_url(database_url).database) as live, sqlite3.connect(backup) as copy:
            live.backup(copy)
        return f"sqlite:///{backup}"
    bin_dir = find_postgres_bin()
    dump = tmp_path / "clear_study.dump"
    run(bin_dir / "pg_dump", "--format=custom", f"--file={dump}", f"--dbname={libpq(database_url)}")
    source = sa.make_url(database_url)
    restored = source.set(database=f"restored_{uuid.uuid4().hex[:12]}")
    run(bin_dir / "createdb", "-h", source.host, "-p", str(source.port), "-U", source.username, restored.database)
    run(bin_dir / "pg_restore", "--no-owner", f"--dbname={libpq(restored.render_as_string(hide_password=False))}",
        dump)
    return restored.render_as_string(hide_password=False)


def drop(url: str) -> None:
    if url.startswith("postgresql"):
        target = sa.make_url(url)
        run(find_postgres_bin() / "dropdb", "--force", "-h", target.host, "-p", str(target.port),
            "-U", target.username, target.database)


def test_a_restored_backup_has_every_label_and_takes_new_ones(settings, client, database_url, tmp_path):
    first = start_participant(client, **mturk_ids("W-BACKUP-1", "A-BACKUP-1"))
    label_all(client, first, "good")
    label_all(client, first, "bad", skip=6)  # changed answers: the history has two events for these
    assert client.post("/api/complete", headers=first["headers"]).status_code == 200
    second = start_participant(client, **mturk_ids("W-BACKUP-2", "A-BACKUP-2"))
    label_all(client, second, "bad", skip=4)
    before = {path: client.get(path, headers=admin_headers()).content for path in EXPORTS}
    # 15 moves a session (the paper's 12, a practice and two catch): 15 + 11 rows, 9 changed answers
    assert before["/admin/export/labels.csv"].count(b"\n") == 1 + 15 + 11

    restored_url = backup_and_restore(database_url, tmp_path)
    try:
        restored = create_app(settings.model_copy(update={"DATABASE_URL": restored_url}))
        try:
            with TestClient(restored) as again:
                assert {path: again.get(path, headers=admin_headers()).content for path in EXPORTS} == before
                with restored.state.sessionmaker() as db:
                    events = db.execute(sa.text("SELECT COUNT(*) FROM label_events")).scalar_one()
                assert events == 15 + 9 + 11
                # the restored sequences hand out fresh ids: a new participant and labels are stored
                third = start_participant(again, **mturk_ids("W-BACKUP-3", "A-BACKUP-3"))
                label_all(again, third, "good")
                assert again.get("/admin/export/labels.csv", headers=admin_headers()).text.count("\n") == 1 + 41
                # the participant who was half-way resumes where the backup left off
                resumed = start_participant(again, **mturk_ids("W-BACKUP-2", "A-BACKUP-2"))
                assert resumed["status_code"] == 200
                assert sum(1 for label in resumed["labels"] if label.get("label")) == 11
        finally:
            restored.state.engine.dispose()
    finally:
        drop(restored_url)
