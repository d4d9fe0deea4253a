"""The admin replay router and the dashboard's "latest replay" panel, on the real app."""

from __future__ import annotations

import shutil

import pytest
from fastapi.testclient import TestClient

from tests.app.test_replay_cli import classifiers_dir  # noqa: F401 - the module-scoped pretrained fixture
from tests.app.utils.participants import admin_headers, label_each, start_participant


@pytest.fixture
def replay_client(app):
    """The real app (app/main.py includes the replay router)."""
    with TestClient(app) as c:
        yield c


def complete_participants(client, n: int) -> None:
    for i in range(n):
        session = start_participant(client, "synthetic", worker_id=f"W{i}")
        # by the told goal or by the true goal: no participant the study's quality rules exclude
        label_each(client, session, lambda a, i=i: "good" if (a.oracle_good if i % 2 else a.told_good) else "bad")
        assert client.post("/api/complete", headers=session["headers"]).status_code == 200


def test_admin_only(replay_client):
    for method, path in (("post", "/admin/replay"), ("get", "/admin/replay/latest"), ("get", "/admin/replay/status"),
                         ("get", "/admin/replay/latest/replay.json")):
        assert getattr(replay_client, method)(path).status_code == 401


def test_no_classifiers_and_no_replay_yet(replay_client):
    r = replay_client.post("/admin/replay", headers=admin_headers())
    assert r.status_code == 409 and "clear-study pretrain" in r.json()["detail"]
    assert replay_client.get("/admin/replay/latest", headers=admin_headers()).status_code == 404
    page = replay_client.get("/admin", headers=admin_headers()).text
    assert "CLEAR replay of the labels" in page and "No pretrained classifiers yet" in page


def test_dashboard_replay_runs_in_the_background_and_is_shown(replay_client, settings, classifiers_dir):  # noqa: F811 - the imported fixture
    shutil.copytree(classifiers_dir, settings.DATA_DIR / "classifiers")
    complete_participants(replay_client, 3)
    r = replay_client.post("/admin/replay", headers=admin_headers())
    assert r.status_code == 202 and r.json()["state"] == "running"
    # TestClient runs background tasks before returning the response
    status = replay_client.get("/admin/replay/status", headers=admin_headers()).json()
    assert status["state"] == "done", status
    latest = replay_client.get("/admin/replay/latest", headers=admin_headers()).json()
    report = latest["replay"]
    assert latest["run"] == status["run"]
    assert report["participants"] == 3 and report["instances"] == 3 * 12 * 3
    assert report["exclusions"]["synthetic_included"] == 3
    download = replay_client.get("/admin/replay/latest/replay.md", headers=admin_headers())
    assert download.status_code == 200 and "attachment" in download.headers["content-disposition"]
    assert replay_client.get("/admin/replay/latest/grid.svg", headers=admin_headers()).text.startswith("<svg")
    assert replay_client.get("/admin/replay/latest/secrets.txt", headers=admin_headers()).status_code == 404
    page = replay_client.get("/admin", headers=admin_headers()).text
    assert f"Latest replay: {status['run']}" in page and "<svg" in page and "/admin/replay/latest/replay.json" in page
    # the baselines table: one row header per method, CLEAR last
    panel = page.partition(f"Latest replay: {status['run']}")[2]  # the status table above has row headers too
    rows = [line for line in panel.splitlines() if '<th scope="row">' in line]
    assert [r.split('<th scope="row">')[1].split("<")[0] for r in rows] == [
        "raw labels", "majority vote per labelled action", "Dawid-Skene (crowd-kit)", "MACE (crowd-kit)",
        "CLEAR (kept or inverted feedback)"]
    assert "Net turned from wrong to right" in page


def test_form_post_redirects_and_a_failure_is_reported(replay_client, settings, classifiers_dir):  # noqa: F811 - the imported fixture
    shutil.copytree(classifiers_dir, settings.DATA_DIR / "classifiers")
    r = replay_client.post("/admin/replay", headers=admin_headers(), data={"go": "1"}, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/admin#replay"
    status = replay_client.get("/admin/replay/status", headers=admin_headers()).json()
    assert status["state"] == "failed" and "no labels" in status["error"]
    assert "failed: the database has no labels yet" in replay_client.get("/admin", headers=admin_headers()).text
