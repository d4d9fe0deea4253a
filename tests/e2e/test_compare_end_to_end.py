"""Twenty synthetic comparers answer through the real HTTP API of a live compare-mode server; then
compare-replay reproduces every pair shown and compare-report learns a reward whose best cell is the
true goal's."""

from __future__ import annotations

import json
import sqlite3
from datetime import datetime
from pathlib import Path

import pytest

from app.cli import main
from app.live_server import LiveServer
from app.rendering.atlas import write_placeholder_atlas
from app.study_media import write_placeholder_media
from pipeline.study import load_study

COMPARE_TOML = Path(__file__).resolve().parents[2] / "pipeline" / "studies" / "paper-compare.toml"
ACCURACY = 0.8


@pytest.fixture
def server(tmp_path):
    """The example study with 2-move clips and 8 main pairs (10 pairs of 1.6 s a session: the test's time)."""
    toml = tmp_path / "compare.toml"
    toml.write_text(COMPARE_TOML.read_text().replace("segment_steps = 3", "segment_steps = 2")
                    .replace("pairs = 12", "pairs = 8"))
    study = load_study(toml)
    data_dir = tmp_path / "data"
    write_placeholder_media(study, data_dir / "media")
    write_placeholder_atlas(study, data_dir / "media")
    env = {"DATA_DIR": str(data_dir), "ADMIN_TOKEN": "e2e-admin-token-0123456789", "ENVIRONMENT": "development",
           "STUDY_FILE": str(toml), "DATABASE_URL": "", "MEDIA_DIR": "", "ONE_SESSION_PER_WORKER": ""}
    with LiveServer(tmp_path / "server.log", env) as live:
        yield live.url, data_dir / "clear_study.sqlite", toml


def test_twenty_comparers_then_replay_and_report(server, tmp_path, capsys):
    url, db_path, toml = server
    assert main(["simulate-crowd", "--mode", "compare", "--participants", "20", "--concurrency", "20", "--seed", "1",
                 "--accuracy", str(ACCURACY), "--url", url, "--study", str(toml)]) == 0
    printed = capsys.readouterr().out
    assert "20 participants compared every pair, 200 answers sent" in printed
    with sqlite3.connect(db_path) as conn:
        assert conn.execute("SELECT platform, status FROM participants").fetchall() == [("synthetic", "completed")] * 20
        assert conn.execute("SELECT role, count(*) FROM comparisons GROUP BY role ORDER BY role").fetchall() == \
            [("catch", 20), ("main", 160), ("practice", 20)]
        # every answer came after both clips had played
        times = conn.execute("SELECT t.shown_at, t.watch_ms, c.created_at FROM comparisons c JOIN compare_trials t "
                             "ON t.participant_id = c.participant_id AND t.seq = c.seq").fetchall()
        assert len(times) == 200 and all(
            (datetime.fromisoformat(answered) - datetime.fromisoformat(shown)).total_seconds() * 1000 >= watch
            for shown, watch, answered in times)

    db = f"sqlite:///{db_path}"
    assert main(["compare-replay", "--db", db]) == 0
    assert "200 pairs replayed, 200 exact, 0 differ" in capsys.readouterr().out
    with sqlite3.connect(db_path) as conn:  # a pair that was not the one chosen is found
        conn.execute("UPDATE compare_trials SET left = right, right = left WHERE seq = 3 AND participant_id = "
                     "(SELECT min(participant_id) FROM compare_trials)")
    assert main(["compare-replay", "--db", db]) == 1
    first = capsys.readouterr().out.splitlines()[0]  # the swapped pair, then what its answer changed after it
    assert first.startswith("participant ") and " pair 3: stored ('main'" in first
    with sqlite3.connect(db_path) as conn:
        conn.execute("UPDATE compare_trials SET left = right, right = left WHERE seq = 3 AND participant_id = "
                     "(SELECT min(participant_id) FROM compare_trials)")

    out = tmp_path / "report"
    assert main(["compare-report", "--db", db, "--out", str(out), "--runs", "4", "--episodes", "60",
                 "--bootstrap", "40"]) == 0
    report = json.loads((out / "report.json").read_text())
    summary = report["summary"]
    assert summary["comparisons"] == 160 and summary["participants"] == 20
    assert report["reward"]["goal_above_every_other_cell"] and summary["best_cell"] == [2, 1]
    # the pairs depend on when the server's fits finish (a pair's basis), so the answers, and how well 160 of
    # them rank the clips, vary run to run: Spearman 0.30-0.62 in 8 runs here. Only its sign is held here; the
    # ranking's and the learned reward's quality at a seed is tests/pipeline/test_compare.py's.
    assert report["ranking"]["clips"] and report["ranking"]["spearman_bt_true"] > 0
    assert report["agreement"]["units"] > 0 and report["agreement"]["alpha"] is not None
    learning = report["learning"]["conditions"]
    assert set(learning) == {"learned reward", "true reward", "no reward"}
    assert learning["true reward"]["auc_mean"] > learning["no reward"]["auc_mean"]
    assert all(v["ci95"][0] <= v["auc_mean"] <= v["ci95"][1] for v in learning.values())
    markdown = (out / "report.md").read_text()
    assert "## The learned reward" in markdown and "| learned reward |" in markdown
    for png in ("reward.png", "ranking.png", "learning.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    again = tmp_path / "again"  # the same seed gives the same report
    assert main(["compare-report", "--db", db, "--out", str(again), "--runs", "4", "--episodes", "60",
                 "--bootstrap", "40"]) == 0
    assert (again / "report.md").read_text() == markdown
