"""The compare mode's API on both databases: a pair counts only after both clips have played and once
committed, retries are safe, the catch pairs decide the outcome, and every shown pair replays exactly."""

from __future__ import annotations

import threading

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from app.main import create_app
from app.models import CompareTrial, Comparison, Participant
from app.rendering.atlas import write_placeholder_atlas
from app.services import compare as compare_service
from app.services.labels import FINISHED_DETAIL
from app.study_media import write_placeholder_media
from pipeline.compare import ComparePlan, plan_for
from pipeline.study import load_study
from tests.app.utils.participants import admin_headers, start_participant

COMPARE_TOML = "pipeline/studies/paper-compare.toml"


@pytest.fixture(scope="module")
def compare_study():
    return load_study(COMPARE_TOML)


@pytest.fixture(scope="module")
def compare_assets(tmp_path_factory, compare_study):
    return (write_placeholder_media(compare_study, tmp_path_factory.mktemp("compare-media")),
            write_placeholder_atlas(compare_study, tmp_path_factory.mktemp("compare-atlas")))


@pytest.fixture
def compare_app(settings, compare_study, compare_assets):
    media, atlas = compare_assets
    application = create_app(settings, study=compare_study, media=media, assets=atlas)
    yield application
    application.state.engine.dispose()


@pytest.fixture
def compare_client(compare_app):
    with TestClient(compare_app) as c:
        yield c


@pytest.fixture
def watched(monkeypatch):
    """Every clip has played: the server's clock is an hour ahead when it checks an answer."""
    real = compare_service.now_ms
    monkeypatch.setattr(compare_service, "now_ms", lambda: real() + 3_600_000)


def count(db, model) -> int:
    return db.execute(select(func.count()).select_from(model)).scalar_one()


def begin(client, pid="P1") -> dict:
    session = start_participant(client, platform="link", pid=pid, session_id=f"S-{pid}")
    r = client.post("/api/comprehension", json={"choice": 1}, headers=session["headers"])
    assert r.status_code == 200 and r.json()["passed"], r.text
    return session


def next_pair(client, session) -> dict:
    r = client.post("/api/compare/trial", headers=session["headers"])
    assert r.status_code == 200, r.text
    return r.json()


def answer(client, session, seq, choice="left", expect=200) -> dict:
    r = client.post("/api/compare/answer", json={"seq": seq, "choice": choice, "response_ms": 900},
                    headers=session["headers"])
    assert r.status_code == expect, r.text
    return r.json()


def test_a_whole_session_is_stored_exported_and_replays_exactly(compare_client, db, watched, compare_study):
    plan = plan_for(compare_study)
    session = begin(compare_client)
    state = next_pair(compare_client, session)
    pair = state["current"]
    assert state["trials"] == plan.trials == 14 and pair["seq"] == 0 and pair["practice"]
    # a clip is the atlas's segments, one per move, under /atlas; nothing public names a catch pair
    assert len(pair["left"]["moves"]) == 3 and pair["left"]["moves"][0]["webm"].startswith("/atlas/cell-")
    assert compare_client.get(pair["left"]["moves"][0]["webm"]).status_code == 200
    assert pair["watch_ms"] == pytest.approx(1000 * max(pair["left"]["duration_s"], pair["right"]["duration_s"]), abs=1)
    assert next_pair(compare_client, session)["current"] == pair  # asked again: the same pair, nothing new stored
    r = compare_client.post("/api/compare/complete", headers=session["headers"])
    assert r.status_code == 409 and "answer them all first" in r.json()["detail"]
    seen_catch = 0
    while not state["done"]:
        pair = state["current"]
        trial = db.get(CompareTrial, (db.execute(select(Participant.id)).scalar_one(), pair["seq"]))
        db.expire_all()
        choice = trial.expected or "right"  # catch pairs answered right
        seen_catch += trial.role == "catch"
        out = answer(compare_client, session, pair["seq"], choice)
        assert out["answered"] == pair["seq"] + 1
        assert answer(compare_client, session, pair["seq"], choice)["answered"] == out["answered"]  # a retry: same
        assert answer(compare_client, session, pair["seq"], "equal", expect=409)["detail"].startswith(
            f"pair {pair['seq']} was already answered")
        state = next_pair(compare_client, session)
    assert seen_catch == len(plan.catch) == 1 and count(db, Comparison) == plan.trials
    r = compare_client.post("/api/compare/complete", headers=session["headers"])
    assert r.status_code == 200 and r.json()["status"] == "completed", r.text
    assert db.execute(select(Participant.outcome)).scalar_one() == "completed"
    checked, differences = compare_service.replay(db, compare_client.app.state.runtime.plan, compare_study.id)
    assert checked == plan.trials and differences == []
    # the export's tidy comparisons table
    r = compare_client.get("/admin/export/comparisons.csv", headers=admin_headers())
    assert r.status_code == 200, r.text
    lines = r.text.strip().splitlines()
    assert lines[0].startswith("participant,seq,role,left,right,choice") and len(lines) == 1 + plan.trials
    page = compare_client.get("/admin", headers=admin_headers())
    assert page.status_code == 200 and "Compare mode: the crowd" in page.text


def test_an_answer_before_both_clips_have_played_is_refused(compare_client, db):
    session = begin(compare_client)
    pair = next_pair(compare_client, session)["current"]
    assert answer(compare_client, session, pair["seq"], expect=409)["detail"] == compare_service.TOO_EARLY
    assert answer(compare_client, session, pair["seq"] + 1, expect=409)["detail"].endswith("POST /api/compare/trial first")
    assert answer(compare_client, session, pair["seq"], "cant_tell", expect=422)["detail"] == \
        "this study does not offer 'cant_tell'"
    assert count(db, Comparison) == 0


def test_a_failed_catch_pair_ends_with_failed_checks_and_the_pair_needs_the_check_first(compare_client, db, watched):
    session = start_participant(compare_client, platform="link", pid="P2", session_id="S2")
    r = compare_client.post("/api/compare/trial", headers=session["headers"])
    assert r.status_code == 409 and "question about the task first" in r.json()["detail"]
    r = compare_client.post("/api/comprehension", json={"choice": 1}, headers=session["headers"])
    assert r.status_code == 200
    state = next_pair(compare_client, session)
    while not state["done"]:
        seq = state["current"]["seq"]
        trial = db.get(CompareTrial, (db.execute(select(Participant.id)).scalar_one(), seq))
        db.expire_all()
        answer(compare_client, session, seq, {"left": "right", "right": "left"}.get(trial.expected, "left"))
        state = next_pair(compare_client, session)
    r = compare_client.post("/api/compare/complete", headers=session["headers"])
    assert r.status_code == 200 and db.execute(select(Participant.outcome)).scalar_one() == "failed_checks"
    assert answer(compare_client, session, 0, expect=409)["detail"] == FINISHED_DETAIL


def test_the_other_modes_endpoints_answer_404_in_a_compare_study(compare_client):
    session = start_participant(compare_client, platform="link", pid="P3", session_id="S3")
    for method, path in (("PUT", "/api/labels/0/0"), ("POST", "/api/complete"), ("POST", "/api/teach/answer")):
        r = compare_client.request(method, path, json={}, headers=session["headers"])
        assert r.status_code == 404 and "this study is in the compare mode" in r.json()["detail"], (path, r.text)
    assert "/static/compare.js" in compare_client.get("/study?pid=P9").text


def test_the_compare_endpoints_answer_404_in_a_label_study(client):
    session = start_participant(client)
    for method, path in (("POST", "/api/compare/trial"), ("POST", "/api/compare/answer"),
                         ("POST", "/api/compare/complete"), ("GET", "/admin/compare/report/report.md")):
        r = client.request(method, path, json={"seq": 0, "choice": "left", "response_ms": 1}, headers=session["headers"])
        assert r.status_code == 404 and r.json()["detail"] == \
            f"this study is in the label mode; {path} is the compare mode's", (path, r.text)


def test_no_request_waits_for_the_ensembles_fit_and_the_pairs_replay_exactly(settings, compare_study, compare_assets,
                                                                           db, watched, monkeypatch):
    """A fit held on an event: the pair asked for meanwhile is chosen from the ensemble before (its stored
    basis), the answer to it commits, and once the fit is let go the next pairs use it; all replay exactly."""
    assert compare_study.compare is not None
    study = compare_study.model_copy(update={"compare": compare_study.compare.model_copy(update={"refit_every": 1})})
    released, fitting = threading.Event(), threading.Event()
    real_fitted = ComparePlan.fitted

    def held_fit(plan, answers):
        if answers:  # basis 0 is fitted when the runtime is built
            fitting.set()
            assert released.wait(timeout=20), "the test never let the fit go"
        return real_fitted(plan, answers)

    monkeypatch.setattr(ComparePlan, "fitted", held_fit)
    media, atlas = compare_assets
    application = create_app(settings, study=study, media=media, assets=atlas)
    try:
        with TestClient(application) as client:
            rt = application.state.runtime
            session = begin(client)
            participant = db.execute(select(Participant.id)).scalar_one()

            def basis(seq: int) -> int:
                db.expire_all()
                return db.get_one(CompareTrial, (participant, seq)).basis

            state, bases = next_pair(client, session), []
            while not fitting.is_set():  # answer until a pair finds basis 1 due and its fit starts
                answer(client, session, state["current"]["seq"])
                state = next_pair(client, session)
                bases.append(basis(state["current"]["seq"]))
            assert fitting.wait(timeout=20) and not released.is_set()
            # the fit is held: the pair shown meanwhile is chosen from basis 0, and its answer commits
            assert bases[-1] == 0
            seq = state["current"]["seq"]
            assert answer(client, session, seq)["answered"] == seq + 1
            state = next_pair(client, session)
            assert basis(state["current"]["seq"]) == 0 and not released.is_set()
            released.set()
            rt._fits.submit(lambda: None).result(timeout=20)  # the fit thread's queue: behind the fit
            while not state["done"]:
                answer(client, session, state["current"]["seq"], "right")
                state = next_pair(client, session)
                if not state["done"]:
                    bases.append(basis(state["current"]["seq"]))
            assert max(bases) >= 2  # the fits let go of were used (a pair's basis: its fit had finished)
            checked, differences = compare_service.replay(db, rt.plan, study.id)
            assert checked == rt.plan.trials and differences == []
    finally:
        released.set()
        application.state.engine.dispose()
