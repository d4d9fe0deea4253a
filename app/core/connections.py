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
  closed at once, before it can take a descriptor's worth of work from anyone else.

The limits are read from the settings (the environment) when the first connection of a
process arrives, so ``serve --workers N`` workers read the same values.
"""

from __future__ import annotations

import asyncio
from collections import Counter

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

REQUEST_TIMEOUT_RESPONSE = (
    b"HTTP/1.1 408 Request Timeout\r\ncontent-type: application/json\r\ncontent-length: %d\r\n"
    b"connection: close\r\n\r\n%s"
)


def _timeout_body(what: str, seconds: float) -> bytes:
    return b'{"detail":"request %s not received within %g s"}' % (what.encode(), seconds)


class ConnectionLimits:
    """The per-process limits and the open connections counted against them."""

    def __init__(self, header_timeout_s: float, body_timeout_s: float, max_connections: int,
                 max_per_client: int) -> None:
        self.header_timeout_s = header_timeout_s
        self.body_timeout_s = body_timeout_s
        self.max_connections = max_connections
        self.max_per_client = max_per_client
        self.open = 0
        self.by_client: Counter[str] = Counter()

    @classmethod
    def from_settings(cls) -> ConnectionLimits:
        from app.core.config import get_settings

        s = get_settings()
        return cls(s.HEADER_TIMEOUT_S, s.BODY_TIMEOUT_S, s.MAX_CONNECTIONS, s.MAX_CONNECTIONS_PER_CLIENT)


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
        self._counted_as = self.client[0] if self.client else ""
        limits.open += 1
        limits.by_client[self._counted_as] += 1
        if limits.open > limits.max_connections or limits.by_client[self._counted_as] > limits.max_per_client:
            transport.abort()  # refused before any work: the client sees a reset and may retry
            return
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

    def on_message_begin(self) -> None:
        super().on_message_begin()
        if self._deadline is None:  # a keep-alive connection's next request: the clock starts now
            self._arm("headers", self._limits.header_timeout_s)

    def on_headers_complete(self) -> None:
        self._disarm()
        super().on_headers_complete()
        self._arm("body", self._limits.body_timeout_s)

    def on_message_complete(self) -> None:
        self._disarm()
        super().on_message_complete()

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
            body = _timeout_body(what, seconds)
            self.transport.write(REQUEST_TIMEOUT_RESPONSE % (len(body), body))
        self.transport.close()
