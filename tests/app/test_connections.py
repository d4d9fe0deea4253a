"""The receive buffer of a guarded connection (app.core.connections): one request's headers' worth while
they arrive, what the kernel gave the socket at accept once they have ended, and small again for a
keep-alive connection's next request. Run on uvloop, as ``serve`` runs, over a real loopback socket."""

from __future__ import annotations

import asyncio
import socket

import uvicorn
import uvloop
from uvicorn.server import ServerState

from app.core.connections import ConnectionLimits, GuardedHttpToolsProtocol

BOUND = 4096


async def echo_length(scope, receive, send) -> None:
    """A minimal ASGI app: answers 200 with the length of the request body."""
    body = b""
    while True:
        message = await receive()
        body += message.get("body", b"")
        if not message.get("more_body"):
            break
    answer = str(len(body)).encode()
    await send({"type": "http.response.start", "status": 200,
                "headers": [(b"content-type", b"text/plain"), (b"content-length", str(len(answer)).encode())]})
    await send({"type": "http.response.body", "body": answer})


async def answer(reader: asyncio.StreamReader) -> bytes:
    """The body of a 200 response to echo_length."""
    head = await reader.readuntil(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 200 "), head
    length = int(head.lower().split(b"content-length: ")[1].split(b"\r\n")[0])
    return await reader.readexactly(length)


async def until(condition, timeout_s: float = 5.0) -> None:
    deadline = asyncio.get_running_loop().time() + timeout_s
    while not condition():
        assert asyncio.get_running_loop().time() < deadline, "timed out"
        await asyncio.sleep(0.005)


async def walk_one_connection() -> dict[str, int]:
    """SO_RCVBUF of the server's socket at each point of two requests on one keep-alive connection."""
    config = uvicorn.Config(app=echo_length, log_level="warning", lifespan="off")
    config.load()
    state = ServerState()
    protocols: list[GuardedHttpToolsProtocol] = []

    def protocol() -> GuardedHttpToolsProtocol:
        protocols.append(GuardedHttpToolsProtocol(config=config, server_state=state, app_state={}))
        return protocols[-1]

    server = await asyncio.get_running_loop().create_server(protocol, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    seen: dict[str, int] = {}
    try:
        writer.write(b"POST / HTTP/1.1\r\nHost: x\r\n")  # headers not ended yet
        await until(lambda: bool(protocols) and protocols[0]._header_bytes not in (0, None))
        guarded = protocols[0]
        server_socket = guarded.transport.get_extra_info("socket")

        def rcvbuf() -> int:
            return server_socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)

        seen["accepted"] = guarded._accepted_rcvbuf
        seen["headers"] = rcvbuf()
        writer.write(b"Content-Length: 10\r\n\r\n12345")  # headers end, half the body
        await until(lambda: guarded._header_bytes is None)
        seen["body"] = rcvbuf()
        writer.write(b"67890")
        assert await answer(reader) == b"10"
        seen["next request"] = rcvbuf()
        # the next request, as large as the bound allows, is read and served as usual
        writer.write(b"GET / HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * (BOUND - 100) + b"\r\n\r\n")
        assert await answer(reader) == b"0"
    finally:
        writer.close()
        server.close()
        await server.wait_closed()
    return seen


def test_the_receive_buffer_holds_one_requests_headers_until_they_end(monkeypatch):
    monkeypatch.setattr(GuardedHttpToolsProtocol, "limits", ConnectionLimits(10, 10, 100, 100, max_header_bytes=BOUND))
    with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        seen = runner.run(walk_one_connection())
    # Linux doubles what is asked for its bookkeeping (socket(7))
    assert seen["headers"] == 2 * BOUND
    assert seen["accepted"] > 2 * BOUND and seen["body"] == seen["accepted"]
    assert seen["next request"] == 2 * BOUND
