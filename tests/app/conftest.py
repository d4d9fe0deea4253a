"""Fixtures: a throwaway database per test (SQLite and PostgreSQL, via tests/conftest.py's
``database_url``), placeholder videos per session; the label study's app (``app``, ``client``)
and the teach study's (``make_teach_app``, ``teach_client``)."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from app.core.config import load_settings
from app.main import create_app
from app.rendering.atlas import write_placeholder_atlas
from app.study_media import write_placeholder_media
from pipeline.study import load_study
from tests.app.utils.participants import ADMIN_TOKEN


@pytest.fixture(scope="session")
def media_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("media")
    write_placeholder_media(load_study(), root)
    return root


@pytest.fixture
def settings(tmp_path, media_root, database_url):
    return load_settings(DATA_DIR=tmp_path, MEDIA_DIR=media_root, DATABASE_URL=database_url, ADMIN_TOKEN=ADMIN_TOKEN,
                         PSEUDONYM_SECRET="test-pseudonym-secret", ENVIRONMENT="development",
                         ONE_SESSION_PER_WORKER=None)


@pytest.fixture
def app(settings):
    application = create_app(settings)
    yield application
    application.state.engine.dispose()


@pytest.fixture
def client(app):
    with TestClient(app) as c:
        yield c


@pytest.fixture
def db(app):
    with app.state.sessionmaker() as session:
        yield session


TEACH_TOML = "pipeline/studies/paper-teach.toml"


@pytest.fixture(scope="module")
def teach_study():
    return load_study(TEACH_TOML)


@pytest.fixture(scope="module")
def teach_media(tmp_path_factory, teach_study):
    return write_placeholder_media(teach_study, tmp_path_factory.mktemp("teach-media"))


@pytest.fixture(scope="module")
def teach_atlas(tmp_path_factory, teach_study):
    return write_placeholder_atlas(teach_study, tmp_path_factory.mktemp("teach-atlas"))


@pytest.fixture
def make_teach_app(settings, teach_study, teach_media, teach_atlas):
    apps = []

    def make():
        application = create_app(settings, study=teach_study, media=teach_media, assets=teach_atlas)
        apps.append(application)
        return application

    yield make
    for application in apps:
        application.state.engine.dispose()


@pytest.fixture
def teach_client(make_teach_app):
    with TestClient(make_teach_app()) as c:
        yield c
