"""A 405's Allow header lists every method the path serves (two routes on one path: tests/app/test_teach.py)."""

import pytest


@pytest.mark.parametrize(("method", "path", "allow"), [
    ("delete", "/api/session", "GET"),
    ("get", "/api/labels/0/0", "PUT"),
])
def test_405_names_every_method_of_the_path(client, method, path, allow):
    response = getattr(client, method)(path)
    assert response.status_code == 405
    assert response.headers["allow"] == allow
    assert response.json() == {"detail": "Method Not Allowed"}
