"""Plain-ASGI helpers for the fast paths of the label, session, teach and compare routes.

`LabelRoute` and `SessionRoute` answer well-formed SQLite requests themselves and hand
anything else to FastAPI's own handler; :class:`FastPostRoute` does so for a mode's POSTs
(the teach answer, the compare pair and answer). These helpers read the body once, give it
back to FastAPI when the request is handed on, and send the JSON answers the way
`JSONResponse` would.
"""

from __future__ import annotations

import json
from collections.abc import Awaitable, Callable
from typing import Any, ClassVar

from fastapi.routing import APIRoute
from pydantic import BaseModel, ValidationError

#: a fast POST's answer: ``answer(app.state, token, the validated body or None)`` -> (status, JSON body)
FastAnswer = Callable[[Any, "str | None", Any], Awaitable[tuple[int, dict]]]


async def read_body(receive) -> tuple[bytes, dict | None]:
    """The whole request body, and the message that interrupted it (None if complete).

    A message other than ``http.request`` (e.g. ``http.disconnect``: the client left)
    ends the read early; the caller then hands the request on with :func:`replay_receive`.
    """
    body, more = b"", True
    while more:
        message = await receive()
        if message["type"] != "http.request":
            return body, message
        body += message.get("body", b"")
        more = message.get("more_body", False)
    return body, None


def replay_receive(body: bytes, last_message: dict | None, receive):
    """A ``receive`` that first gives back the body already read (and the message after it)."""
    pending = [{"type": "http.request", "body": body, "more_body": False}]
    if last_message is not None:
        pending = [{"type": "http.request", "body": body, "more_body": True}, last_message]

    async def replay():
        return pending.pop(0) if pending else await receive()

    return replay


async def send_json(send, status: int, content: dict, headers: tuple[tuple[bytes, bytes], ...] = ()) -> None:
    """What JSONResponse sends: compact UTF-8 JSON with its length (and any extra ``headers``)."""
    await send_body(send, status, json.dumps(content, ensure_ascii=False, allow_nan=False,
                                             separators=(",", ":")).encode(), headers)


async def send_body(send, status: int, body: bytes, headers: tuple[tuple[bytes, bytes], ...] = ()) -> None:
    """A complete ``application/json`` response whose body is already encoded."""
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-length", str(len(body)).encode()), (b"content-type", b"application/json"),
                            *headers]})
    await send({"type": "http.response.body", "body": body})


def token_and_content_type(scope) -> tuple[str | None, bytes | None]:
    """The request's ``X-Session-Token`` (as text) and ``Content-Type`` (raw bytes), None where absent."""
    token, content_type = None, None
    for name, value in scope["headers"]:
        if name == b"x-session-token":
            token = value.decode("latin-1")
        elif name == b"content-type":
            content_type = value
    return token, content_type


class FastPostRoute(APIRoute):
    """POSTs of the endpoints named in ``fast`` answered without FastAPI's per-request machinery.

    ``fast`` maps an endpoint's name to (the schema of its JSON body, or None for no body;
    its answer). Dependency solving, the Request object and its exit stacks cost more than
    the answer's own work. A well-formed request (a token of at most 128 characters, and a
    JSON body the schema validates from the raw bytes: strict, exactly what FastAPI's
    validation of that one schema accepts) is answered here by ``answer``, which the endpoint
    calls too; anything else (a body that fails validation, an over-long token, every other
    endpoint) goes to FastAPI's own handler, so errors and the OpenAPI schema stay FastAPI's.
    """

    fast: ClassVar[dict[str, tuple[type[BaseModel] | None, FastAnswer]]] = {}

    async def handle(self, scope, receive, send) -> None:
        fast = self.fast.get(self.name) if scope["method"] == "POST" else None
        if fast is None:
            return await super().handle(scope, receive, send)
        schema, answer = fast
        token, content_type = token_and_content_type(scope)
        body, interrupted = await read_body(receive)
        if interrupted is not None or (token is not None and len(token) > 128) or \
                (schema is not None and content_type != b"application/json"):
            return await super().handle(scope, replay_receive(body, interrupted, receive), send)
        request = None
        if schema is not None:
            try:
                request = schema.model_validate_json(body)
            except ValidationError:
                return await super().handle(scope, replay_receive(body, None, receive), send)
        await send_json(send, *await answer(scope["app"].state, token, request))
