"""Tiny-budget smoke test of bench/load.py: the default single process, 2 workers on PostgreSQL, refused on SQLite."""

from __future__ import annotations

import json

import pytest

from bench import load
from app.live_server import ServerDidNotStart


def test_default_run_verifies_every_label(tmp_path, capsys):
    out = tmp_path / "figures.json"
    assert load.main(["--participants", "6", "--concurrency", "3", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "labels/s" in printed and "-> OK" in printed
    record = json.loads(out.read_text())
    assert record["figures"]["labels_acknowledged"] == 6 * 15  # the paper's 12, a practice and two catch moves
    assert record["verified"] == {"acknowledged": 90, "missing": 0, "different": 0, "duplicated": 0, "ok": True}
    assert set(record["figures"]["latency_ms"]) == {"study", "session", "label", "complete"}


def test_two_workers_on_postgresql_and_a_refusal_on_sqlite(database_url, tmp_path):
    out = tmp_path / "figures.json"
    command = ["--participants", "6", "--concurrency", "6", "--workers", "2", "--database-url", database_url,
               "--json", str(out)]
    if database_url.startswith("sqlite"):  # SQLite has one writer: serve refuses --workers above 1 (issue #11)
        with pytest.raises(ServerDidNotStart, match="--workers above 1 needs PostgreSQL"):
            load.main(command)
        return
    assert load.main(command) == 0
    record = json.loads(out.read_text())
    assert record["backend"] == database_url.split(":")[0].split("+")[0]
    assert record["verified"]["ok"] and record["figures"]["completed"] == 6


def test_url_must_be_loopback(capsys):
    with pytest.raises(SystemExit) as exited:
        load.parse_args(["--url", "http://example.org", "--database-url", "sqlite:///x.sqlite"])
    assert exited.value.code == 2
    assert "loopback" in capsys.readouterr().err
