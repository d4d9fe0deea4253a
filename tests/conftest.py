"""Fixtures shared by the whole suite: a real PostgreSQL server and a database URL per backend.

``postgres_url`` (session) is the URL of a throwaway PostgreSQL server started from
Debian's binaries (``app/throwaway_postgres.py``), or ``CLEAR_STUDY_TEST_POSTGRES_URL`` when that is
set (``.ci/run`` may start its own). Missing binaries fail the tests that need them,
with the package to install: the PostgreSQL tests are part of CI, not optional.

``database_url`` is parametrized over ``sqlite`` and ``postgres`` and gives every test
an empty database of its own: a file in ``tmp_path`` or a fresh PostgreSQL database.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator

import pytest
import sqlalchemy as sa

from app.throwaway_postgres import PostgresUnavailable, ThrowawayPostgres

POSTGRES_URL_ENV = "CLEAR_STUDY_TEST_POSTGRES_URL"


@pytest.fixture(scope="session")
def postgres_url() -> Iterator[str]:
    """SQLAlchemy URL (postgresql+psycopg) of a PostgreSQL database that may be written to."""
    given = os.environ.get(POSTGRES_URL_ENV)
    if given:
        yield given
        return
    try:
        server = ThrowawayPostgres().start()
    except PostgresUnavailable as e:
        pytest.fail(str(e), pytrace=False)
    try:
        yield server.url
    finally:
        server.stop()


def _fresh_postgres_database(server_url: str) -> tuple[str, sa.Engine, str]:
    """Create an empty database beside ``server_url``'s; returns (its URL, admin engine, name)."""
    admin = sa.make_url(server_url)
    name = f"test_{uuid.uuid4().hex[:16]}"
    engine = sa.create_engine(admin, isolation_level="AUTOCOMMIT", poolclass=sa.pool.NullPool)
    with engine.connect() as conn:
        conn.execute(sa.text(f'CREATE DATABASE "{name}"'))
    return admin.set(database=name).render_as_string(hide_password=False), engine, name


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def database_url(request: pytest.FixtureRequest, tmp_path) -> Iterator[str]:
    """URL of an empty database of its own for this test, on SQLite or on PostgreSQL."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'clear_study.sqlite'}"
        return
    url, admin, name = _fresh_postgres_database(request.getfixturevalue("postgres_url"))
    try:
        yield url
    finally:
        with admin.connect() as conn:
            conn.execute(sa.text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


@pytest.fixture
def without_ray(monkeypatch):
    """Ray looks not installed (the test extra installs it, for tests/pipeline/test_cluster.py)."""
    import importlib.util

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a, **k: None if name == "ray" else find_spec(name, *a, **k))
