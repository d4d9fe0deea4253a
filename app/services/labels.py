"""Saving one answer: the hot path of the server, one short transaction in plain SQL.

The statements are prebuilt ``text()`` constructs run on the session's Connection:
building and ORM-executing Core statements per request cost about ten times more
than the database work itself (measured with cProfile on SQLite).
"""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import text
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from app.core.db import write_transaction
from app.models import utcnow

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


def save_label(db: Session, participant_id: int, clip: int, step: int, label: str, response_ms: int) -> SavedLabel:
    """Upsert the (participant, clip, step) row and log a change; returns after the commit.

    The same label again is a no-op (a retried request must not bump the revision);
    a different label overwrites the row, bumps ``revision`` and appends an event.
    """
    for _attempt in range(2):
        try:
            with write_transaction(db):
                return _save_in_transaction(db, participant_id, clip, step, label, response_ms)
        except IntegrityError:  # the same participant raced itself to insert the row: now update it
            continue
    raise RuntimeError("label upsert failed twice on the unique constraint")


def _save_in_transaction(db: Session, participant_id: int, clip: int, step: int, label: str,
                         response_ms: int) -> SavedLabel:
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
    else:
        revision = row.revision + 1
        conn.execute(UPDATE_LABEL, {"id": row.id, "label": label, "ms": response_ms, "revision": revision,
                                    "now": now})
    conn.execute(INSERT_EVENT, {**key, "label": label, "ms": response_ms, "revision": revision, "now": now})
    return SavedLabel(revision, changed=True)
