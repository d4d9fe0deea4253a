"""An opt-in timeline of what can stall the server, for finding the label latency tail.

Set ``CLEAR_STUDY_STALL_TRACE`` to a file path and the server appends one JSON line per
event: Python's garbage collections, WAL checkpoints, the label writer's group commits,
and event-loop lags (the loop answered a 2 ms sleep late). ``bench/server.py --trace``
sets it and lines each slow label up with the events around it. Unset (the default),
nothing is measured and nothing is written.

Each line: ``{"kind": str, "at": wall-clock start (time.time(), s), "ms": duration (ms), ...}``.
"""

from __future__ import annotations

import asyncio
import gc
import json
import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext

STALL_TRACE_ENV = "CLEAR_STUDY_STALL_TRACE"
#: the loop-lag probe sleeps this long and reports when it wakes more than LOOP_LAG_MS late
LOOP_PROBE_S = 0.002
LOOP_LAG_MS = 5.0


class StallTrace:
    """JSON lines appended to ``path``, from any thread (one write per line, under a lock)."""

    def __init__(self, path: str) -> None:
        self._file = open(path, "a", buffering=1, encoding="utf-8")
        self._lock = threading.Lock()
        self._gc_started: tuple[float, int] | None = None
        gc.callbacks.append(self._on_gc)

    def event(self, kind: str, at: float, ms: float, **details) -> None:
        """Record one event that started at wall-clock ``at`` (s) and lasted ``ms`` milliseconds."""
        line = json.dumps({"kind": kind, "at": at, "ms": round(ms, 3), **details})
        with self._lock:
            self._file.write(line + "\n")

    @contextmanager
    def span(self, kind: str, **details) -> Iterator[dict]:
        """Time the block as one event; the block may add details to the yielded dict."""
        at, started = time.time(), time.perf_counter_ns()
        try:
            yield details
        finally:
            self.event(kind, at, (time.perf_counter_ns() - started) / 1e6, **details)

    def _on_gc(self, phase: str, info: dict) -> None:
        # the GC runs on whichever thread allocated; start and stop come from that same thread
        if phase == "start":
            self._gc_started = (time.time(), time.perf_counter_ns())
        elif self._gc_started is not None:
            at, started = self._gc_started
            self._gc_started = None
            self.event("gc", at, (time.perf_counter_ns() - started) / 1e6, generation=info["generation"],
                       collected=info["collected"], thread=threading.current_thread().name)

    async def watch_loop(self) -> None:
        """Report each time this event loop wakes from a LOOP_PROBE_S sleep more than LOOP_LAG_MS late."""
        while True:
            at, started = time.time(), time.perf_counter()
            await asyncio.sleep(LOOP_PROBE_S)
            late_ms = (time.perf_counter() - started - LOOP_PROBE_S) * 1000.0
            if late_ms > LOOP_LAG_MS:
                self.event("loop_lag", at, late_ms)


def traced(kind: str, **details):
    """``stall_trace.span(kind, **details)`` when tracing, else a no-op context yielding ``details``."""
    return stall_trace.span(kind, **details) if stall_trace is not None else nullcontext(details)


def _from_environment() -> StallTrace | None:
    path = os.environ.get(STALL_TRACE_ENV)
    return StallTrace(path) if path else None


#: the process's trace, or None when CLEAR_STUDY_STALL_TRACE is unset
stall_trace = _from_environment()
