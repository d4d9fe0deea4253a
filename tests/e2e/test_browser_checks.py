"""The checks in Debian's chromium against the real server: a Prolific participant fails the
comprehension question once, passes it, labels the practice clip, the catch clips and the
rest, and is redirected with the completion code; another is screened out politely; the
dashboard's tables scroll accessibly on a phone (axe-core's scrollable-region-focusable).

Prolific's completion URL is answered by the test browser itself (``context.route``), so
the redirect is checked without leaving the machine. The ``server`` and ``browser``
fixtures are tests/e2e/conftest.py's; axe-core comes as in test_accessibility.py.
"""

from __future__ import annotations

import pytest
from playwright.sync_api import expect

from pipeline.study import load_study
from tests.e2e.conftest import ADMIN_TOKEN
from tests.e2e.test_accessibility import axe_source  # noqa: F401 - the fixture
from tests.e2e.test_browser_hit import rows
from tests.e2e.test_participant_view import PHONE

pytestmark = pytest.mark.browser

PROLIFIC = "https://app.prolific.com/"


def start(page, base: str, pid: str) -> None:
    page.goto(f"{base}/study?PROLIFIC_PID={pid}&STUDY_ID=STUDY-E2E&SESSION_ID=SESSION-{pid}")
    expect(page.get_by_text("Who runs this study")).to_be_visible()
    expect(page.get_by_text("pseudonymous", exact=False)).to_be_visible()
    page.locator("#consent-button").click()
    page.locator("#start-button").click()


def choose(page, index: int) -> None:
    expect(page.locator("#comprehension-title")).to_be_focused()
    page.locator("input[name=comprehension]").nth(index).check()
    page.locator("#comprehension-button").click()


def test_practice_comprehension_failed_once_catch_trials_and_completion(server, browser, axe_source):  # noqa: F811 - the imported fixture
    base, db_path = server
    study = load_study()
    check = study.checks.comprehension
    wrong = (check.correct + 1) % len(check.choices)
    told = {(a.clip, a.step): a.told_good for a in study.shown_actions()}
    practice, catch = set(study.clips_of_role("practice")), set(study.clips_of_role("catch"))
    landed: list[str] = []
    context = browser.new_context(viewport={"width": 1280, "height": 720})

    def prolific(route):
        landed.append(route.request.url)
        route.fulfill(status=200, content_type="text/html", body="<!doctype html><title>Prolific</title><p>Done</p>")

    context.route(f"{PROLIFIC}**", prolific)
    page = context.new_page()
    page.set_default_timeout(30_000)

    start(page, base, "P-E2E")
    choose(page, wrong)
    # back to the instructions, told politely how many answers are left
    expect(page.locator("#instructions-title")).to_be_focused()
    expect(page.locator("#instructions-retry")).to_have_text(
        "That answer does not match the instructions. Please read them again; you can answer 1 more time.")
    page.locator("#start-button").click()
    choose(page, check.correct)

    mine = "FROM participants WHERE raw_ids LIKE '%P-E2E\"%'"
    order = [int(c) for c in rows(db_path, f"SELECT clip_order {mine}")[0][0].split("-")]
    assert order[0] in practice and catch <= set(order[1:])
    scored = [c for c in order if c not in practice]
    for clip in order:
        for step in range(len(study.paths[clip].cells) - 1):
            if clip in practice:
                expect(page.locator("#progress")).to_have_text(f"Practice video · move {step + 1} of 1")
                expect(page.locator("#practice-note")).to_be_visible()
            else:  # a catch clip looks like any other
                expect(page.locator("#progress")).to_contain_text(f"Video {scored.index(clip) + 1} of {len(scored)}")
                expect(page.locator("#practice-note")).to_be_hidden()
            answer = page.get_by_role("button", name="Good" if told[(clip, step)] else "Bad", exact=True)
            expect(answer).to_be_enabled(timeout=30_000)
            answer.click()
    page.wait_for_url(f"{PROLIFIC}**")
    assert landed == [f"{PROLIFIC}submissions/complete?cc={study.platforms.prolific.codes.completed}"]

    # a second participant is screened out after the second wrong answer
    other = context.new_page()
    other.set_default_timeout(30_000)
    start(other, base, "P-SO")
    choose(other, wrong)
    other.locator("#start-button").click()
    choose(other, wrong)
    expect(other.locator("#screened-out-title")).to_be_visible()
    expect(other.get_by_text("not that you did anything wrong", exact=False)).to_be_visible()
    expect(other.locator("#screened-out-code")).to_have_text(study.platforms.prolific.codes.screened_out)
    other.get_by_role("button", name="Return to Prolific").click()
    other.wait_for_url(f"{PROLIFIC}**")
    assert landed[-1].endswith(f"cc={study.platforms.prolific.codes.screened_out}")

    # the dashboard on a phone: every scrolling table can be reached with the keyboard
    phone = browser.new_context(viewport=PHONE, is_mobile=True, has_touch=True, bypass_csp=True)
    admin = phone.new_page()
    admin.goto(f"{base}/admin/login")  # the login form posts the token: it never goes in a URL
    admin.fill("#admin-token", ADMIN_TOKEN)
    admin.get_by_role("button", name="Log in").click()
    expect(admin.get_by_role("heading", name="Quality flags per participant")).to_be_visible()
    admin.add_script_tag(content=axe_source)
    result = admin.evaluate("axe.run(document, {runOnly: ['scrollable-region-focusable', 'region', 'list', "
                            "'label', 'button-name', 'color-contrast', 'svg-img-alt']})")
    serious = [f"{v['id']}: {[n['target'] for n in v['nodes']][:3]}" for v in result["violations"]
               if v["impact"] in ("critical", "serious")]
    assert serious == []
    scrolling = admin.evaluate("[...document.querySelectorAll('.scroll')].filter(e => e.scrollWidth > e.clientWidth)"
                               ".map(e => e.tabIndex)")
    assert scrolling and all(t == 0 for t in scrolling)  # the tables do overflow at 390 px, and are focusable

    # it reloads itself, and the admin can pause that (a meta refresh could not be paused)
    admin.goto(f"{base}/admin?refresh=4")
    with admin.expect_event("load", timeout=20_000):  # the reload after 4 s
        pass
    admin.locator("#refresh-toggle").click()
    expect(admin.locator("#refresh-toggle")).to_have_attribute("aria-pressed", "true")
    origin = admin.evaluate("performance.timeOrigin")
    admin.wait_for_timeout(5000)
    assert admin.evaluate("performance.timeOrigin") == origin  # paused: no reload
    for c in (context, phone):
        c.close()

    (outcome, attempts, passed, status), = rows(db_path, f"SELECT outcome, comprehension_attempts, "
                                                       f"comprehension_passed, status {mine}")
    assert (outcome, attempts, passed, status) == ("completed", 2, 1, "submitted")
    labels = "FROM labels JOIN participants ON labels.participant_id = participants.id WHERE raw_ids LIKE '%P-E2E\"%'"
    assert rows(db_path, f"SELECT COUNT(*) {labels}")[0][0] == len(told)
    catch_labels = rows(db_path, f"SELECT clip, label {labels} AND clip IN ({','.join(map(str, catch))})")
    assert {c: lab for c, lab in catch_labels} == {c: "good" if told[(c, 0)] else "bad" for c in catch}
    (so_status, so_outcome, so_attempts), = rows(db_path, "SELECT status, outcome, comprehension_attempts FROM "
                                                          "participants WHERE raw_ids LIKE '%P-SO\"%'")
    assert (so_status, so_outcome, so_attempts) == ("submitted", "screened_out", 2)


def test_a_connect_participant_screened_out_without_a_redirect_is_asked_to_enter_the_code(server, browser):
    # the page takes Connect's name and its participant from the config the server fills from
    # app/platforms.py: no button (there is nowhere to go), the code and where to enter it
    base, db_path = server
    study = load_study()
    check = study.checks.comprehension
    wrong = (check.correct + 1) % len(check.choices)
    context = browser.new_context(viewport={"width": 1280, "height": 720})
    page = context.new_page()
    page.set_default_timeout(30_000)
    page.goto(f"{base}/study?participantId=C-E2E&assignmentId=CA-E2E&projectId=PRJ-E2E")
    page.locator("#consent-button").click()
    page.locator("#start-button").click()
    choose(page, wrong)
    page.locator("#start-button").click()
    choose(page, wrong)
    expect(page.locator("#screened-out-code")).to_have_text(study.platforms.connect.codes.screened_out)
    expect(page.locator("#screened-out-next")).to_have_text("Please enter this code on CloudResearch Connect to finish.")
    expect(page.locator("#screened-out-continue")).to_be_hidden()
    stored = page.evaluate("Object.keys(localStorage)")
    assert stored == [f"clear-study:{study.id}:connect:C-E2E"]  # the token is kept under Connect's own person
    context.close()
    (platform, outcome), = rows(db_path, "SELECT platform, outcome FROM participants WHERE raw_ids LIKE '%C-E2E\"%'")
    assert (platform, outcome) == ("connect", "screened_out")
