"""The synthetic crowd teaches through the real HTTP API of a live teach-mode server; then
teach-replay reproduces every session and teach-report writes its JSON, Markdown and plots."""

from __future__ import annotations

import json
import re
import sqlite3

import pytest

from app.cli import main
from tests.e2e.teach_server import TEACH_TOML, live_teach_server


@pytest.fixture
def server(tmp_path):
    with live_teach_server(tmp_path) as live:
        yield live


def test_a_synthetic_crowd_teaches_then_replay_and_report(server, tmp_path, capsys):
    url, db_path = server
    assert main(["simulate-crowd", "--mode", "teach", "--participants", "3", "--concurrency", "3", "--seed", "4",
                 "--url", url, "--study", str(TEACH_TOML)]) == 0
    printed = capsys.readouterr().out
    assert "3 participants taught their learners to the end, 210 answers sent" in printed
    with sqlite3.connect(db_path) as conn:
        assert conn.execute("SELECT platform, status FROM participants").fetchall() == [("synthetic", "completed")] * 3
        assert conn.execute("SELECT count(*) FROM teach_episodes").fetchone()[0] == 3 * 37
        assert conn.execute("SELECT count(*) FROM teach_feedback WHERE answer = 'none'").fetchone()[0] == 0

    db = f"sqlite:///{db_path}"
    assert main(["teach-replay", "--db", db]) == 0
    assert "3 teach sessions replayed, 3 exact, 0 differ" in capsys.readouterr().out

    out = tmp_path / "report"
    assert main(["teach-report", "--db", db, "--out", str(out), "--runs", "3"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert len(report["participants"]) == 3 and all(len(p["returns"]) == 37 for p in report["participants"])
    pooled = report["pooled"]["feedback"]
    assert pooled["answers"] == 210 and sum(pooled["decisions"].values()) == 210
    assert 0.0 < pooled["share_correct_before"] < 1.0
    assert report["pooled"]["curve"]["n"] == [3] * 37
    learners = report["counterfactual"]["learners"]
    assert set(learners) == {"q", "ps-0.1", "ps-0.25", "ps-0.75", "ps-0.9", "clear"}
    assert all(v["ci95"][0] <= v["auc_mean"] <= v["ci95"][1] for v in learners.values())
    assert report["counterfactual"]["assumptions"] and report["versions"]["numpy"]
    markdown = (out / "report.md").read_text()
    assert "| clear |" in markdown and "Assumptions:" in markdown
    for png in ("learning_curves.png", "counterfactual.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the same seed gives the same report
    again = tmp_path / "again"
    assert main(["teach-report", "--db", db, "--out", str(again), "--runs", "3"]) == 0
    assert (again / "report.md").read_text() == markdown


def test_a_teacher_model_crowd_teaches_through_the_server(small_teach_server, capsys):
    # B-Pref's skip teacher at horizon 0 speaks only about moves onto the goal: the rest is "none"
    url, _ = small_teach_server
    assert main(["simulate-crowd", "--mode", "teach", "--participants", "2", "--seed", "1", "--teacher", "skip:horizon=0",
                 "--url", url, "--study", str(TEACH_TOML)]) == 0
    printed = capsys.readouterr().out
    assert "2 participants taught their learners to the end" in printed and "'name': 'skip', 'horizon': 0" in printed
    spoken, silent = (int(n) for n in re.search(r"(\d+) answers and (\d+) none sent", printed).groups())
    assert spoken + silent == 2 * 2 * 4 and silent > 0
