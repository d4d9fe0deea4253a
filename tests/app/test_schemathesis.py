"""Property-based fuzzing of every operation in the app's OpenAPI schema: no input may cause a 5xx.

Schemathesis (4.x) generates valid and invalid requests from /openapi.json and
sends them to the app in-process. Requests carry a live participant's session
token and the admin token, so the label, session and export code paths run, not
only the 401 checks. Bounded: MAX_EXAMPLES per operation and generation mode,
derandomized (the same examples on every run), no deadline.

The schema is loaded from the per-test ``app`` fixture inside the test, and each
operation gets its own Hypothesis run: ``schemathesis.pytest.from_fixture`` would
be the usual way, but schemathesis 4.32 reads ``Function._nodeid``, which pytest 9
no longer has.
"""

from __future__ import annotations

import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode

from tests.app.utils.participants import admin_headers, start_participant

MAX_EXAMPLES = 15
MODES = (GenerationMode.POSITIVE, GenerationMode.NEGATIVE)


def operations(app) -> list:
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    return [result.ok() for result in schema.get_all_operations()]


def test_the_schema_lists_every_participant_and_admin_operation(app):
    labels = {op.label for op in operations(app)}
    assert {"GET /api/study", "POST /api/sessions", "GET /api/session", "PUT /api/labels/{clip}/{step}",
            "POST /api/complete", "GET /admin", "GET /admin/export/labels.csv"} <= labels


def test_no_operation_answers_5xx(app, client):
    auth = {**start_participant(client)["headers"], **admin_headers()}
    failures: list[str] = []
    tried: set[str] = set()
    for operation in operations(app):
        for mode in MODES:

            @given(case=operation.as_strategy(generation_mode=mode))
            @settings(max_examples=MAX_EXAMPLES, deadline=None, derandomize=True, database=None,
                      suppress_health_check=list(HealthCheck))
            def no_server_error(case) -> None:
                response = case.call(app=app, headers=auth)
                tried.add(operation.label)
                if response.status_code >= 500:
                    failures.append(f"{case.method} {case.formatted_path} ({mode.value}): {response.status_code} "
                                    f"{response.text[:200]}")

            try:
                no_server_error()
            except Unsatisfiable:
                # An operation without parameters or body has no invalid request to generate.
                assert mode is GenerationMode.NEGATIVE, operation.label
    assert failures == []
    assert tried == {op.label for op in operations(app)}
