"""Alembic: upgrade an empty database to head, then back down to base."""

from alembic import command
from sqlalchemy import create_engine, inspect

from app.core.db import alembic_config
from app.models import Base

TABLES = {"study_meta", "participants", "labels", "label_events"}


def test_upgrade_to_head_and_downgrade_to_base(tmp_path):
    url = f"sqlite:///{tmp_path / 'm.sqlite'}"
    config = alembic_config(url)
    engine = create_engine(url)
    command.upgrade(config, "head")
    tables = set(inspect(engine).get_table_names())
    assert TABLES <= tables and "alembic_version" in tables
    # the migration creates what the models declare
    for name in TABLES:
        migrated = {c["name"] for c in inspect(engine).get_columns(name)}
        assert migrated == set(Base.metadata.tables[name].columns.keys()), name
    uniques = {u["name"] for u in inspect(engine).get_unique_constraints("labels")}
    assert "uq_label_participant_clip_step" in uniques
    command.downgrade(config, "base")
    assert not TABLES & set(inspect(engine).get_table_names())
    engine.dispose()
