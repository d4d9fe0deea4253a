"""One record per study mode (app.modes): a study serves its own mode's page, endpoints, panel
and completion rule, and another mode's endpoints answer 404."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from sqlalchemy import func, select

from app.api.deps import TEMPLATES_DIR, templates
from app.models import Label, Participant, PlaybackFailure, TeachSession
from app.modes import MODES
from pipeline.study import default_study_path, load_study
from tests.app.utils.participants import admin_headers, start_participant

ROOT = Path(__file__).resolve().parents[2]
#: the before-stop check: a mode named in a comparison of the study's mode string
MODE_STRING_TEST = re.compile(r"""mode\s*[!=]=\s*["'](teach|label|compare)["']""")
#: every label-mode participant endpoint, as (method, path, body)
LABELLING = [("PUT", "/api/labels/0/0", {"label": "good", "response_ms": 800}),
             ("POST", "/api/playback-failures", {"clip": 0, "step": 0, "reason": "error"}),
             ("POST", "/api/complete", None)]
TEACHING = [("POST", "/api/teach/session", None), ("GET", "/api/teach/session", None),
            ("POST", "/api/teach/answer", {"episode": 0, "step": 0, "answer": "good", "response_ms": 800}),
            ("POST", "/api/teach/complete", None)]


@pytest.fixture
def served(request, database_url):
    """The test client named by the test's parameter ("client": the label study, "teach_client")."""
    return request.getfixturevalue(request.param)


def count(db, model) -> int:
    return db.execute(select(func.count()).select_from(model)).scalar_one()


def other_mode_detail(mode: str, path: str, owner: str) -> str:
    return f"this study is in the {mode} mode; {path} is the {owner} mode's"


def test_a_teach_study_gives_no_completion_code_for_labels(teach_client, db):
    """The defect this fixes: in a teach study, a label PUT for every move and then POST
    /api/complete gave a completion code with 0 teach answers."""
    rs = teach_client.app.state.running_study
    session = start_participant(teach_client)
    assert len(rs.actions) == 12
    for clip, step in rs.actions:
        r = teach_client.put(f"/api/labels/{clip}/{step}", json={"label": "good", "response_ms": 800},
                             headers=session["headers"])
        assert r.status_code == 404
        assert r.json()["detail"] == other_mode_detail("teach", f"/api/labels/{clip}/{step}", "label")
    r = teach_client.post("/api/complete", headers=session["headers"])
    assert r.status_code == 404 and r.json()["detail"] == other_mode_detail("teach", "/api/complete", "label")
    # the teach mode's own completion rule: every taught move answered, and none is
    r = teach_client.post("/api/teach/complete", headers=session["headers"])
    assert r.status_code == 409 and "answer them all first" in r.json()["detail"]
    assert count(db, Label) == 0
    participant = db.execute(select(Participant)).scalar_one()
    assert participant.completion_code is None and participant.status == "started"


@pytest.mark.parametrize(("method", "path", "body"), LABELLING)
def test_a_teach_study_has_no_labelling_endpoint(teach_client, db, method, path, body):
    session = start_participant(teach_client)
    r = teach_client.request(method, path, json=body, headers=session["headers"])
    assert r.status_code == 404 and r.json()["detail"] == other_mode_detail("teach", path, "label")
    assert count(db, Label) + count(db, PlaybackFailure) == 0


def shared_paths() -> set[str]:
    """The paths of the routers more than one mode mounts (the comprehension check's)."""
    routers = [router for mode in MODES.values() for router in mode.routers]
    return {route.path for router in routers if sum(r is router for r in routers) > 1 for route in router.routes}


def test_both_modes_serve_the_comprehension_check(client, teach_client):
    assert shared_paths() == {"/api/comprehension"}
    for served in (client, teach_client):
        session = start_participant(served)
        state = served.get("/api/comprehension", headers=session["headers"]).json()
        assert state["required"] is True and state["attempts_left"] == 2 and not state["screened_out"]


@pytest.mark.parametrize(("method", "path", "body"), TEACHING)
def test_a_label_study_has_no_teach_endpoint(client, db, method, path, body):
    session = start_participant(client)
    r = client.request(method, path, json=body, headers=session["headers"])
    assert r.status_code == 404 and r.json()["detail"] == other_mode_detail("label", path, "teach")
    assert count(db, TeachSession) == 0
    assert db.execute(select(Participant.completion_code)).scalar_one() is None


def test_each_mode_s_admin_endpoints_are_its_own(client):
    """The teach report's files and the labels' replay are admin endpoints of their modes."""
    r = client.get("/admin/teach/report/report.md", headers=admin_headers())
    assert r.status_code == 404 and r.json()["detail"] == other_mode_detail("label", "/admin/teach/report/report.md",
                                                                           "teach")
    assert client.get("/admin/replay/status", headers=admin_headers()).status_code == 200


def test_a_teach_study_has_no_replay_of_labels(teach_client):
    r = teach_client.post("/admin/replay", headers=admin_headers())
    assert r.status_code == 404 and r.json()["detail"] == other_mode_detail("teach", "/admin/replay", "label")


def test_an_unknown_path_is_a_plain_404(client):
    r = client.get("/api/nothing-here")
    assert r.status_code == 404 and r.json() == {"detail": "Not Found"}


@pytest.mark.parametrize("served", ["client", "teach_client"], indirect=True)
def test_the_schema_lists_the_mode_s_own_endpoints_only(served):
    mode = served.app.state.mode
    paths = served.app.openapi()["paths"]
    assert "post" in paths[mode.completion_path]
    for other in MODES.values():
        own = {route.path for router in other.routers for route in router.routes if route.include_in_schema}
        assert own <= set(paths) if other is mode else not (own - shared_paths()) & set(paths)


@pytest.mark.parametrize(("served", "shown", "absent"), [
    ("client", "CLEAR replay of the labels", "Teach mode: every learner"),
    ("teach_client", "Teach mode: every learner", "CLEAR replay of the labels"),
], indirect=["served"])
def test_the_dashboard_shows_the_mode_s_own_panel(served, shown, absent):
    page = served.get("/admin", headers=admin_headers())
    assert page.status_code == 200 and shown in page.text and absent not in page.text


@pytest.mark.parametrize(("served", "template", "script"), [
    ("client", "study.html", "/static/study.js"),
    ("teach_client", "teach.html", "/static/teach.js"),
], indirect=["served"])
def test_the_study_page_is_the_mode_s(served, template, script):
    assert served.app.state.mode.page.template == template
    page = served.get("/study?pid=P1")
    assert page.status_code == 200 and script in page.text


def test_no_route_module_puts_a_panel_in_the_templates_globals():
    import app.main  # noqa: F401 - imports every route module

    jinja_defaults = {"range", "dict", "lipsum", "cycler", "joiner", "namespace"}
    assert set(templates.env.globals) - jinja_defaults <= {"url_for"}


@pytest.mark.parametrize("name", list(MODES))
def test_each_mode_record_is_whole(name):
    mode = MODES[name]
    assert mode.name == name and load_study(mode.example_study).mode == name
    assert (TEMPLATES_DIR / mode.page.template).is_file() and (TEMPLATES_DIR / mode.panel.template).is_file()
    completions = [route for router in mode.routers for route in router.routes
                   if route.path == mode.completion_path and "POST" in route.methods]
    assert len(completions) == 1 and mode.completion_rule
    others = {route.path for other in MODES.values() if other is not mode for router in other.routers
              for route in router.routes}
    assert others & {route.path for router in mode.routers for route in router.routes} <= shared_paths()


@pytest.mark.parametrize("path", sorted((ROOT / "pipeline" / "studies").glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_study_loads_and_has_a_registered_mode(path):
    study = load_study(path)
    assert study.mode in MODES


def test_the_mode_string_is_compared_in_one_place_only():
    """Code asks the mode's record (app.modes); only the study TOML's validation names a mode."""
    found = [f"{path.relative_to(ROOT)}:{n}" for top in ("app", "pipeline") for path in sorted((ROOT / top).rglob("*.py"))
             for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1)
             if MODE_STRING_TEST.search(line)]
    assert len(found) <= 1 and all(place.startswith("pipeline/study.py:") for place in found), found


def test_simulate_crowd_refuses_a_study_of_another_mode(capsys):
    from app.cli import main

    assert main(["simulate-crowd", "--study", str(MODES["teach"].example_study), "--url", "http://127.0.0.1:1"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is in the teach mode; pass --mode teach" in err


def test_simulate_crowd_counts_the_labels_the_server_stored():
    """Every acknowledged label is stored, practice and catch moves too (the line said 120 where 150 were)."""
    from types import SimpleNamespace

    from app.modes.crowd import CrowdOptions
    from app.modes.label import crowd_summary
    from pipeline.crowd import draw_crowd

    study = load_study(default_study_path())
    shown = study.shown_actions()
    runs = [SimpleNamespace(index=i, acknowledged={(a.clip, a.step): "good" for a in shown}) for i in range(10)]
    options = CrowdOptions(url="http://study.test", participants=10, accuracy=0.575, seed=0, concurrency=1, timeout=5)
    line = crowd_summary(options, study, draw_crowd(study, 10, 0.575, 0), runs)
    assert f"{10 * len(shown)} labels stored by http://study.test" in line
    assert f"({10 * len(study.labelled_actions())} of analysed moves, {10 * (len(shown) - 12)} practice and catch)" in line


@pytest.mark.parametrize(("extra", "says"), [
    (["--teacher", "nobody"], "unknown teacher 'nobody'"),
    (["--teacher", "mistake:error=0.2", "--accuracy", "0.7"], "pass --teacher or --accuracy, not both"),
])
def test_simulate_crowd_refuses_a_bad_teacher_in_one_line(capsys, extra, says):
    from app.cli import main

    assert main(["simulate-crowd", "--url", "http://127.0.0.1:1", *extra]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and says in err


def test_a_silent_teacher_is_refused_where_the_study_does_not_allow_not_sure():
    # the paper's study has allow_not_sure = false; refused before any request (the URL is unreachable)
    from app.modes.crowd import CrowdOptions
    from app.modes.label import run_crowd

    options = CrowdOptions(url="http://127.0.0.1:1", participants=3, accuracy=0.575, seed=0, concurrency=1, timeout=1,
                           teacher="skip:horizon=1")
    with pytest.raises(ValueError, match=r"teacher skip is silent on 15 analysed moves, and study 'clear-paper-6x6' does not allow"):
        run_crowd(options, load_study(default_study_path()))


@pytest.mark.parametrize("served", ["client", "teach_client"], indirect=True)
def test_no_two_routes_of_a_mode_match_one_request(served):
    """app.main includes the mode's routers first (its per-answer endpoint is matched first), which
    changes which route answers only where two routes could match one path and method."""
    def flat(routes):
        for route in routes:  # an included router keeps its routes under original_router
            inner = getattr(route, "original_router", None)
            yield from flat(inner.routes) if inner is not None else [route]

    routes = [route for route in flat(served.app.routes) if getattr(route, "methods", None)]
    assert len(routes) > 20
    for route in routes:
        concrete = re.sub(r"\{[^}]+\}", "1", route.path)
        others = [other.path for other in routes if other is not route and other.methods & route.methods
                  and other.path_regex.match(concrete)]
        assert not others, (route.path, others)
