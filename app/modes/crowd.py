"""What ``clear-study simulate-crowd`` gives a mode's synthetic-crowd driver, and the run they share.

A mode's driver (``StudyMode.crowd``) draws its crowd from :mod:`pipeline.crowd`'s noise
model, sends it through a running server with :func:`send_crowd` (the participants are
:mod:`app.crowd_client`'s) and returns the one-line summary the command prints.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pipeline.study import StudyDefinition


@dataclass(frozen=True)
class CrowdOptions:
    """simulate-crowd's options, as the driver needs them."""

    #: base URL of the study server
    url: str
    participants: int
    #: expected fraction of answers agreeing with the true goal
    accuracy: float
    #: seed of the crowd's answers and response times
    seed: int
    #: participants taking part at the same time
    concurrency: int
    #: seconds per request
    timeout: float
    #: a teacher model of pipeline.teacher (``NAME[:key=value,...]``) the participants answer as,
    #: instead of the noise model at ``accuracy``
    teacher: str | None = None


def send_crowd(options: CrowdOptions, study: StudyDefinition, *, check: Callable[[dict], None] | None = None,
               **participants: Any) -> list:
    """Check that the server runs ``study`` (and ``check(GET /api/study)`` for the mode's own
    conditions), then run the crowd: app.crowd_client.run_crowd with ``participants`` (its
    ``answers``, ``teach_answers`` or ``comprehension``). Returns its SessionRuns; the first
    failure is a ValueError of one line."""
    import asyncio

    import httpx

    from app.crowd_client import get_study, run_crowd

    url = options.url.rstrip("/")

    async def crowd() -> list:
        async with httpx.AsyncClient(base_url=url, timeout=options.timeout) as client:
            info = await get_study(client)
        if info.get("id") != study.id:
            raise ValueError(f"the server runs study {info.get('id')!r}, not {study.id!r} (pass --study with its file)")
        if check is not None:
            check(info)
        return await run_crowd(url, options.participants, concurrency=options.concurrency, seed=options.seed,
                               timeout_s=options.timeout, worker_prefix=None, stop_on_error=True, **participants)

    try:
        runs = asyncio.run(crowd())
    except ValueError as e:
        raise ValueError(str(e) if str(e).startswith("simulate-crowd:") else f"simulate-crowd: {e}") from None
    for run in sorted(runs, key=lambda r: r.index):
        if run.errors:
            raise ValueError(f"simulate-crowd: {run.errors[0]}")
    return runs
