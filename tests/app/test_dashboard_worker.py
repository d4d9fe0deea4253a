"""The dashboard's worker process (app.services.crowd_quality.FiguresWorker): it ends with the server,
however the server ends, and a worker that dies never breaks the dashboard."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.services.crowd_quality import FiguresWorker
from tests.app.test_dashboard_figures import careful
from tests.app.utils.participants import ADMIN_TOKEN, label_all, label_each, mturk_ids, start_participant

REPO = Path(__file__).resolve().parents[2]
#: a server in miniature: it starts the worker, says both pids, and waits to be killed
SERVER = """
import os, sys, time
from app.services.crowd_quality import FiguresWorker
worker = FiguresWorker()
assert worker.start()
print(os.getpid(), worker.pid, flush=True)
time.sleep(600)
"""


def alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie, dead but not yet reaped, counts as gone)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")


def wait_until_gone(pid: int, timeout_s: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not alive(pid):
            return True
        time.sleep(0.1)
    return False


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM])
def test_the_worker_exits_when_its_server_is_killed(sig):
    server = subprocess.Popen([sys.executable, "-c", SERVER], cwd=REPO, stdout=subprocess.PIPE, text=True)
    worker_pid = None
    try:
        server_pid, worker_pid = map(int, server.stdout.readline().split())
        assert server_pid == server.pid and alive(worker_pid) and worker_pid != server.pid
        os.kill(server.pid, sig)
        server.wait(timeout=20)
        assert wait_until_gone(worker_pid), "the worker outlived its server"
    finally:
        server.kill()
        server.wait()
        if worker_pid is not None and alive(worker_pid):
            os.kill(worker_pid, signal.SIGKILL)


def test_the_app_stops_its_worker_when_it_stops(app):
    with TestClient(app):
        assert app.state.dashboard.worker.start()
        worker_pid = app.state.dashboard.worker.pid
        assert alive(worker_pid)
    assert wait_until_gone(worker_pid)


def test_the_worker_runs_at_the_lowest_priority():
    worker = FiguresWorker()
    try:
        assert worker.call(os.nice, 0) == 19
    finally:
        worker.close()


def test_a_worker_that_dies_is_replaced():
    worker = FiguresWorker()
    try:
        first = worker.call(os.getpid)
        os.kill(first, signal.SIGKILL)
        assert wait_until_gone(first)
        second = worker.call(os.getpid)
        assert second is not None and second != first
        # dying in the computation: retried once in a fresh worker, then None (the caller computes it itself)
        assert worker.call(os._exit, 3) is None
        assert worker.call(os.getpid) not in (None, first, second)
    finally:
        worker.close()
    assert worker.call(os.getpid) is None  # closed: no new worker


def test_a_computation_in_flight_when_the_worker_closes_gives_none_and_raises_nothing():
    """close() (the server stopping) abandons what the worker was computing: the waiting thread
    gets None, as for any worker that cannot be had, not a CancelledError."""
    import threading

    worker = FiguresWorker()
    assert worker.start() and not worker.closed
    outcome = []
    waiting = threading.Thread(target=lambda: outcome.append(worker.call(time.sleep, 30)))
    waiting.start()
    time.sleep(0.5)  # the sleep is in the worker now
    worker.close()
    waiting.join(timeout=30)
    assert not waiting.is_alive() and outcome == [None] and worker.closed


def refresh_flags(app, db) -> dict:
    """The large-crowd path, due now: start a recomputation, wait for it, return the next overview."""
    dashboard = app.state.dashboard
    dashboard.figures(db, include_debug=False, abandon_minutes=30)
    job = dashboard._report_jobs[False]
    job.join(timeout=120)
    assert not job.is_alive()
    return dashboard.figures(db, include_debug=False, abandon_minutes=30)["overview"]


def test_the_dashboard_keeps_its_figures_when_the_worker_dies_or_is_gone(client, app, monkeypatch):
    monkeypatch.setattr("app.services.dashboard.EXACT_QUALITY_ROWS", 0)
    monkeypatch.setattr("app.services.dashboard.QUALITY_REFRESH_S", 0.0)
    dashboard = app.state.dashboard
    label_each(client, start_participant(client, **mturk_ids("WK1", "A1")), careful)
    with app.state.sessionmaker() as db:
        dashboard.figures(db, include_debug=False, abandon_minutes=30)
        assert dashboard.worker.start()
        os.kill(dashboard.worker.pid, signal.SIGKILL)  # the worker crashed (killed, out of memory)
        label_all(client, start_participant(client, **mturk_ids("WK2", "A2")), "good")  # straightlines: excluded
        overview = refresh_flags(app, db)
        assert overview["excluded"] == 1 and overview["n_matching"] == 2
        assert alive(dashboard.worker.pid)  # a fresh worker computed them
        dashboard.worker.close()  # no worker at all: computed in the thread
        label_all(client, start_participant(client, **mturk_ids("WK3", "A3")), "good")
        overview = refresh_flags(app, db)
    assert overview["excluded"] == 2 and overview["n_matching"] == 3 and overview["flags_current"]


def test_the_gil_switches_quickly_only_while_a_dashboard_computes():
    from app.services.dashboard import GIL_SWITCH_S, QuickGilSwitches

    default = sys.getswitchinterval()
    switches = QuickGilSwitches(GIL_SWITCH_S)
    with switches:
        assert sys.getswitchinterval() == pytest.approx(GIL_SWITCH_S)
        with switches:  # a second admin's request at the same time
            assert sys.getswitchinterval() == pytest.approx(GIL_SWITCH_S)
        assert sys.getswitchinterval() == pytest.approx(GIL_SWITCH_S)  # the first still computes
    assert sys.getswitchinterval() == default


def test_the_page_says_how_old_a_large_crowds_flags_are(client, app, monkeypatch):
    monkeypatch.setattr("app.services.dashboard.EXACT_QUALITY_ROWS", 0)
    monkeypatch.setattr("app.services.dashboard.QUALITY_REFRESH_S", 3600.0)
    label_each(client, start_participant(client, **mturk_ids("FA1", "A1")), careful)
    headers = {"Authorization": f"Bearer {ADMIN_TOKEN}"}
    app.state.dashboard._reports.clear()  # computed now, from the labels as they are
    assert "Flags computed" not in client.get("/admin?refresh=0", headers=headers).text
    label_all(client, start_participant(client, **mturk_ids("FA2", "A2")), "good")
    html = " ".join(client.get("/admin?refresh=0", headers=headers).text.split())
    assert "Flags computed" in html and "at most every 1 h 0 min" in html and "0 participants excluded" in html
