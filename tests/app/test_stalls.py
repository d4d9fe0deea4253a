"""What keeps the label tail short: start-up objects frozen out of the GC, and the opt-in stall trace.

Each check runs in a child process: freezing is once per process, and the trace is
switched on by an environment variable read at import.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

from bench.server import slow_bursts

ROOT = Path(__file__).resolve().parents[2]

#: builds an app on a SQLite file in argv[1] (placeholder videos), for the child processes below
APP_OF_ARGV = """
import gc, json, sys, weakref
from pathlib import Path
from fastapi.testclient import TestClient
from app.core.config import load_settings
from app.main import create_app
from app.study_media import write_placeholder_media
from pipeline.study import load_study
from tests.app.utils.participants import ADMIN_TOKEN, every_action, start_participant

root = Path(sys.argv[1])
write_placeholder_media(load_study(), root / "media")

def settings(name):
    return load_settings(DATA_DIR=root, MEDIA_DIR=root / "media", DATABASE_URL=f"sqlite:///{root / name}",
                         ADMIN_TOKEN=ADMIN_TOKEN, PSEUDONYM_SECRET="s", ENVIRONMENT="development",
                         ONE_SESSION_PER_WORKER=None)
"""


def run_child(tmp_path: Path, body: str, env: dict[str, str] | None = None) -> dict:
    """Run APP_OF_ARGV + ``body`` in a child Python; returns the JSON it prints last."""
    script = APP_OF_ARGV + textwrap.dedent(body)
    done = subprocess.run([sys.executable, "-c", script, str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                          timeout=300, env={**_environment(), **(env or {})})
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def _environment() -> dict[str, str]:
    import os

    return {k: v for k, v in os.environ.items() if k != "CLEAR_STUDY_STALL_TRACE"}


def test_serving_freezes_the_start_up_objects_once_and_keeps_no_start_up_garbage(tmp_path):
    seen = run_child(tmp_path, """
        app = create_app(settings("one.sqlite"))
        before = gc.get_freeze_count()
        class Cycle: pass
        garbage = Cycle(); garbage.me = garbage; dead = weakref.ref(garbage); del garbage
        with TestClient(app):
            frozen = gc.get_freeze_count()
            tracked = {id(o) for o in gc.get_objects()}
            router_tracked = id(app.router) in tracked
            second = create_app(settings("two.sqlite"))
            with TestClient(second):
                again = gc.get_freeze_count()
                second_tracked = id(second.router) in {id(o) for o in gc.get_objects()}
        print(json.dumps({"before": before, "frozen": frozen, "left": len(tracked), "router_tracked": router_tracked,
                          "garbage_kept": dead() is not None, "again": again, "second_tracked": second_tracked}))
    """)
    assert seen["before"] == 0  # building the app freezes nothing: serving does
    assert seen["frozen"] > 10 * seen["left"]  # a full collection now walks a small fraction of the objects
    assert not seen["router_tracked"]  # the app itself is among the frozen
    assert not seen["garbage_kept"]  # start-up's cyclic garbage was collected, not frozen for good
    # once per process: the second app is not frozen (frozen objects that die since only leave the count)
    assert seen["again"] <= seen["frozen"] and seen["second_tracked"]


def test_the_stall_trace_records_collections_checkpoints_and_label_groups(tmp_path):
    trace = tmp_path / "stalls.jsonl"
    run_child(tmp_path, """
        import time
        import app.core.db
        app.core.db.CHECKPOINT_INTERVAL_S = 0.02
        application = create_app(settings("trace.sqlite"))
        with TestClient(application) as client:
            for i in range(3):
                s = start_participant(client, "synthetic", worker_id=f"T{i}")
                for clip, step in every_action():
                    r = client.put(f"/api/labels/{clip}/{step}", json={"label": "good", "response_ms": 500},
                                   headers=s["headers"])
                    assert r.status_code == 200, r.text
            time.sleep(0.2)
            gc.collect()
        application.state.engine.dispose()
        print(json.dumps({}))
    """, env={"CLEAR_STUDY_STALL_TRACE": str(trace)})
    events = [json.loads(line) for line in trace.read_text().splitlines()]
    kinds = {e["kind"] for e in events}
    assert {"gc", "checkpoint_passive", "session_sql"} <= kinds, kinds
    assert all(isinstance(e["at"], float) and e["ms"] >= 0 for e in events)
    passive = [e for e in events if e["kind"] == "checkpoint_passive"]
    assert all(set(e) >= {"busy", "log", "done"} for e in passive)
    assert any(e["generation"] == 2 for e in events if e["kind"] == "gc")  # the gc.collect() above


def test_the_stall_trace_is_off_by_default(tmp_path):
    seen = run_child(tmp_path, """
        from app.core.stalls import stall_trace
        print(json.dumps({"on": stall_trace is not None}))
    """)
    assert seen == {"on": False}


def test_slow_labels_whose_requests_overlap_are_one_burst():
    slow = [(0.0, 0.06), (0.05, 0.12), (0.11, 0.2), (1.0, 1.07), (2.0, 2.05)]
    assert slow_bursts(slow) == [(0.0, 0.2, 3), (1.0, 1.07, 1), (2.0, 2.05, 1)]
    assert slow_bursts([]) == []
