"""Where the participant hot paths read and write: one store per database, chosen once at start-up.

``base`` holds the interfaces (:class:`~app.services.stores.base.SessionStore`,
:class:`~app.services.stores.base.LabelStore`); ``sqlite`` and ``postgres`` hold the two
implementations, and :func:`stores_for` here, which the app factory calls once, chooses one (here,
above the three, so that no implementation and its interface import each other). The
business rules they share (identity, resume, completion, the bodies) are the pure functions of
:mod:`app.services.participants` and :mod:`app.services.teach`; a store only reads and writes.
"""

from __future__ import annotations

from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker

from app.services.stores.base import Stores


def stores_for(engine: Engine, sessions: sessionmaker[Session]) -> Stores:
    """The stores of ``engine``'s database: a SQLite file or PostgreSQL through psycopg.

    Raises ValueError (one line) for any other database: the participant requests have no
    other implementation (an in-memory SQLite database is one per connection and loses the
    migrated tables anyway).
    """
    from app.core.db import is_sqlite_file

    if is_sqlite_file(engine):
        from app.services.stores.sqlite import SQLiteLabelStore, SQLiteSessionStore

        return Stores(SQLiteSessionStore(engine), SQLiteLabelStore(engine))
    if engine.dialect.name == "postgresql" and engine.dialect.driver == "psycopg":
        from app.services.stores.postgres import PostgresLabelStore, PostgresSessionStore, postgres_conninfo

        conninfo = postgres_conninfo(engine)
        return Stores(PostgresSessionStore(conninfo), PostgresLabelStore(conninfo, sessions))
    shown = engine.url.render_as_string(hide_password=True)
    raise ValueError(f"database {shown}: the server stores participants in a SQLite file or in PostgreSQL "
                     "through psycopg (postgresql+psycopg://...)")
