"""Bounded connections for uvicorn: read deadlines, an open-connection limit, one per client.

uvicorn closes a connection that is idle *between* requests (keep-alive timeout) but
never one that is slow *inside* a request: a client that sends a header line every few
seconds, or a Content-Length and then nothing, holds its connection (and a file
descriptor) for ever, and 1,100 of them exhausted the process's descriptors (#11).
``GuardedHttpToolsProtocol`` is uvicorn's httptools protocol with:

- a header deadline: from the connection's first byte (or its accept) to the end of the
  request's headers, at most ``HEADER_TIMEOUT_S``; otherwise the connection is closed
  with 408 (nothing of the request has reached the app);
- a body deadline: from the end of the headers to the end of the body, at most
  ``BODY_TIMEOUT_S``; otherwise 408 and close (the app sees ``http.disconnect`` and
  writes nothing);
- at most ``MAX_CONNECTIONS`` open connections per process, and at most
  ``MAX_CONNECTIONS_PER_CLIENT`` from one client address: the one over the limit is
  closed at once, before it can take a descriptor's worth of work from anyone else;
- a header size bound: a request line and headers over ``MAX_HEADER_BYTES`` (counted as
  the bytes arrive, before the parser sees them) get 431 and a closed connection. httptools
  has no cap of its own, and its cost grows faster than the size (#21: 32 MiB of one
  header took 0.31 s of CPU, 64 MiB 5.5 s, with every participant waiting); the parser
  now never sees more than the bound;
- a small receive buffer while the headers arrive: the accepted socket's ``SO_RCVBUF`` is
  ``MAX_HEADER_BYTES`` (Linux doubles it for its bookkeeping) until the request's headers have
  ended, then what the kernel gave the socket at accept; set again for a keep-alive
  connection's next request. A client streaming an endless header gets little more than the
  bound into the server's kernel before the parser has seen the bound; what does not fit is
  dropped by the kernel and must be sent again, after the sender's retransmission timeout
  (#21, on loopback: one streaming client made ~500 connections/s and cost the server ~22 % of
  a core; now ~25/s and ~1 %). A legitimate request fits: its headers are at most the bound,
  and a body that arrives with them (at most ``MAX_BODY_BYTES``, 16 KiB by default) fits in
  the doubled buffer; the rest of a larger body arrives after the headers, at the full buffer.

Every response written here (400 for a request httptools cannot parse, 408, 431) carries
the same security headers as the app's (app.core.http.security_headers).

The limits are read from the settings (the environment) when the first connection of a
process arrives, so ``serve --workers N`` workers read the same values.
"""

from __future__ import annotations

import asyncio
import json
import socket
from collections import Counter
from contextlib import suppress
from functools import cache

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

REASONS = {400: b"Bad Request", 408: b"Request Timeout", 431: b"Request Header Fields Too Large"}


def server_response(status: int, detail: str, default_headers=()) -> bytes:
    """A whole ``status`` response with a JSON ``detail``, the security headers and ``connection: close``.

    ``default_headers``: uvicorn's (server, date) as (name, value) byte pairs.
    """
    body = json.dumps({"detail": detail}).encode()
    head = b"".join(name + b": " + value + b"\r\n" for name, value in default_headers)
    return (b"HTTP/1.1 %d %s\r\n%scontent-type: application/json\r\ncontent-length: %d\r\n%s"
            b"connection: close\r\n\r\n%s" % (status, REASONS[status], head, len(body), _security_headers(), body))


@cache
def _security_headers() -> bytes:
    """The security headers of every response written here: no path is known yet, so framed by nobody.

    Imported on first use, not with this module: ``serve --workers N`` hands this protocol to
    each worker by name, and a worker that imports the app (pydantic, the study) before it
    answers its supervisor's first health check was killed and restarted, again and again,
    on a loaded machine.
    """
    from app.core.http import security_headers

    return b"".join(name + b": " + value + b"\r\n" for name, value in security_headers("", https=False))


class ConnectionLimits:
    """The per-process limits and the open connections counted against them."""

    def __init__(self, header_timeout_s: float, body_timeout_s: float, max_connections: int,
                 max_per_client: int, max_header_bytes: int = 16 * 1024) -> None:
        self.header_timeout_s = header_timeout_s
        self.max_header_bytes = max_header_bytes
        self.body_timeout_s = body_timeout_s
        self.max_connections = max_connections
        self.max_per_client = max_per_client
        self.open = 0
        self.by_client: Counter[str] = Counter()

    @classmethod
    def from_settings(cls) -> ConnectionLimits:
        from app.core.config import get_settings

        s = get_settings()
        return cls(s.HEADER_TIMEOUT_S, s.BODY_TIMEOUT_S, s.MAX_CONNECTIONS, s.MAX_CONNECTIONS_PER_CLIENT,
                   s.MAX_HEADER_BYTES)


class GuardedHttpToolsProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with read deadlines and connection limits (module docstring)."""

    #: set on first use in each process (see ConnectionLimits.from_settings); tests may replace it
    limits: ConnectionLimits | None = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]  # a TCP server hands a Transport
        super().connection_made(transport)
        limits = type(self).limits
        if limits is None:
            limits = type(self).limits = ConnectionLimits.from_settings()
        self._limits = limits
        self._deadline: asyncio.TimerHandle | None = None
        #: bytes of the current request's line and headers so far; None once its headers are complete
        self._header_bytes: int | None = 0
        self._counted_as = self.client[0] if self.client else ""
        limits.open += 1
        limits.by_client[self._counted_as] += 1
        if limits.open > limits.max_connections or limits.by_client[self._counted_as] > limits.max_per_client:
            transport.abort()  # refused before any work: the client sees a reset and may retry
            return
        self._socket = transport.get_extra_info("socket")
        self._accepted_rcvbuf = 0  # not known: then the buffer is left as the kernel made it
        with suppress(OSError, AttributeError):  # AttributeError: a transport without a socket
            self._accepted_rcvbuf = self._socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        self._set_rcvbuf(limits.max_header_bytes)
        self._arm("headers", limits.header_timeout_s)

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        if hasattr(self, "_limits"):
            self._limits.open -= 1
            self._limits.by_client[self._counted_as] -= 1
            if self._limits.by_client[self._counted_as] <= 0:
                del self._limits.by_client[self._counted_as]
            del self._limits
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        """Feed the parser no more than MAX_HEADER_BYTES of a request's line and headers; 431 beyond."""
        if self._header_bytes is None:
            return super().data_received(data)
        room = self._limits.max_header_bytes - self._header_bytes
        if len(data) <= room:
            self._header_bytes += len(data)
            return super().data_received(data)
        super().data_received(data[:room])  # the headers may end within the bound (the rest is body)
        if self._header_bytes is None and not self.transport.is_closing():
            return super().data_received(data[room:])
        if not self.transport.is_closing():
            self._refuse(431, f"request line and headers larger than {self._limits.max_header_bytes} bytes")

    def send_400_response(self, msg: str) -> None:
        """uvicorn's answer to a request httptools cannot parse, with the security headers."""
        self._refuse(400, msg)

    def on_message_begin(self) -> None:
        super().on_message_begin()
        if self._deadline is None:  # a keep-alive connection's next request: the clock starts now
            self._arm("headers", self._limits.header_timeout_s)

    def on_headers_complete(self) -> None:
        self._header_bytes = None
        self._set_rcvbuf(self._accepted_rcvbuf // 2)  # getsockopt reports the doubled size
        self._disarm()
        super().on_headers_complete()
        self._arm("body", self._limits.body_timeout_s)

    def on_message_complete(self) -> None:
        self._header_bytes = 0  # a keep-alive connection's next request starts its own count
        self._set_rcvbuf(self._limits.max_header_bytes)
        self._disarm()
        super().on_message_complete()

    def _set_rcvbuf(self, size: int) -> None:
        """The socket's receive buffer (``size`` bytes asked; the kernel doubles it), when its size at accept is known."""
        if self._accepted_rcvbuf:
            with suppress(OSError):  # a client that reset the connection first: nothing left to bound
                self._socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, size)

    def _arm(self, what: str, seconds: float) -> None:
        self._disarm()
        self._deadline = self.loop.call_later(seconds, self._expired, what, seconds)

    def _disarm(self) -> None:
        deadline = getattr(self, "_deadline", None)
        if deadline is not None:
            deadline.cancel()
            self._deadline = None

    def _expired(self, what: str, seconds: float) -> None:
        self._deadline = None
        if self.transport.is_closing():
            return
        if self.cycle is None or not self.cycle.response_started:
            self.transport.write(server_response(408, f"request {what} not received within {seconds:g} s",
                                                 self.server_state.default_headers))
        self.transport.close()

    def _refuse(self, status: int, detail: str) -> None:
        """Answer ``status`` (nothing of this request has reached the app) and close."""
        self._disarm()
        answering = self.cycle is not None and self.cycle.response_started and not self.cycle.response_complete
        if not answering:  # (a keep-alive connection's previous cycle is complete)
            self.transport.write(server_response(status, detail, self.server_state.default_headers))
        self.transport.close()
