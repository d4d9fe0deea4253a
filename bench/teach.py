"""Teach-mode speed: the answer round trip at N concurrent teaching sessions, and memory per session.

One server process (`clear-study serve`, SQLite in a temp DATA_DIR, the paper's teach study with
placeholder clips and move atlas) on loopback. N simulated participants (app/crowd_client.py's
KeepAliveClient: one HTTP/1.1 connection each, as a browser tab) each start a session, create
their learner and answer every move of every taught episode (70 for the paper's teach study),
pausing ``--think`` seconds (exponential, mean) between an acknowledged answer and the next one.
A live participant needs about 3 s per move (0.8 s of video, then deciding); the default 1 s
offers three times that load.

Each answer is the whole path: the request, CLEAR's filter, the learner's update (and after the
last step of an episode, the episode's end, CLEAR's training and the unsupervised episodes that
follow), choosing the next action, the commit, the reply. Its latency is measured at the client
on loopback, so it includes the server's whole time plus the loopback hop: an upper bound of the
time at the server. Figures: over every answer ("all") and while all N sessions are active
("steady"); server CPU per answer (user + system of the server process / answers); the 1-minute
load average at the end (the machine is shared).

Memory: ``--memory`` builds N learners in this process, each fed the answers of a session up to
its midpoint, and reports tracemalloc's bytes per session (learner + the episodes list the server
keeps); and the server's RSS growth over the run divided by N.

    .venv/bin/python bench/teach.py                       # 200 sessions, think 1 s
    .venv/bin/python bench/teach.py --concurrency 50 --think 0.5
    .venv/bin/python bench/teach.py --curves              # the figures behind the defaults (docs/teach)
    .venv/bin/python bench/teach.py --in-process          # the app's own CPU per answer, without HTTP

``--in-process`` drives the ASGI app directly (no sockets, no uvicorn): 40 sessions answer every
move in turn; it prints the process's CPU per answer, and with ``--profile`` cProfile's top entries.
"""

from __future__ import annotations

import argparse
import asyncio
import random
import tempfile
import time
import tracemalloc
from pathlib import Path


import numpy as np

from app.rendering.atlas import write_placeholder_atlas
from app.study_media import write_placeholder_media
from pipeline.study import load_study
from app.crowd_client import KeepAliveClient, SessionRun, take_teach_session
from bench.live_crowd import print_answers, serve_crowd, server_line

TEACH_TOML = Path(__file__).resolve().parents[1] / "pipeline" / "studies" / "paper-teach.toml"


async def crowd(url: str, n: int, think: float, seed: int) -> tuple[list, list, list]:
    """``n`` participants at once, each on its own connection from session start to completion.

    Returns the answer latencies (s), the wall-clock times (s) they ended, and the time each
    session ended.
    """

    async def one(i: int) -> SessionRun:
        rng = random.Random(seed * 100_003 + i)
        async with KeepAliveClient(url) as client:
            run = await take_teach_session(
                client, f"BENCH{i}", session_id=f"S{i}", index=i,
                think_s=(lambda: rng.expovariate(1.0 / think)) if think > 0 else None,
                answer=lambda move: (rng.choice(("good", "bad", "none")), 1500))
        run.finished_at = time.time()
        if run.errors or not run.completed:
            raise RuntimeError(f"participant {i}: {run.errors[:1] or 'did not complete'}")
        return run

    runs = await asyncio.gather(*(one(i) for i in range(n)))
    latencies = [ms / 1000 for r in runs for ms in r.latencies_ms["answer"]]
    times = [t for r in runs for t in r.label_acks_at]
    return latencies, times, [r.finished_at for r in runs]


def memory_per_session(n: int) -> float:
    """tracemalloc bytes per learner (+ episodes list) fed half a session's answers."""
    from app.services.teach import _Live
    from pipeline.teach import plan_for

    study = load_study(TEACH_TOML)
    plan = plan_for(study.teach, study.grid_size, study.start, study.goal, study.distractor, study.steps_per_episode)
    from pipeline.teach import TeachLearner

    rng = np.random.default_rng(0)
    half = plan.taught * plan.task.n_steps // 2
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    kept = []
    import threading

    for i in range(n):
        learner = TeachLearner(plan, i)
        episodes = []
        for d in rng.choice([-1, 0, 1], size=half):
            outcome = learner.answer(int(d))
            episodes += [{"episode": e.episode, "taught": e.taught, "return": e.episode_return} for e in outcome.episodes]
        kept.append(_Live(learner, half, threading.Lock(), episodes))
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(s.size_diff for s in after.compare_to(before, "filename"))
    return grown / n


def in_process(sessions: int, profile: bool) -> None:
    """CPU per answer of the app itself: the ASGI app called directly, every middleware included."""
    import cProfile
    import json
    import pstats

    from fastapi.testclient import TestClient

    from app.core.config import load_settings
    from app.main import create_app

    with tempfile.TemporaryDirectory(prefix="bench-teach-") as tmp:
        tmp = Path(tmp)
        study = load_study(TEACH_TOML)
        media = write_placeholder_media(study, tmp / "media")
        atlas = write_placeholder_atlas(study, tmp / "media")
        settings = load_settings(DATA_DIR=tmp, MEDIA_DIR=tmp / "media", DATABASE_URL=f"sqlite:///{tmp / 'db.sqlite'}",
                                 ADMIN_TOKEN="bench-admin-token-0123456789", PSEUDONYM_SECRET="bench-pseudonym-secret",
                                 ENVIRONMENT="development", ONE_SESSION_PER_WORKER=None,
                                 SESSION_BURST_PER_CLIENT=100_000)
        app = create_app(settings, study=study, media=media, assets=atlas)
        with TestClient(app) as client:
            states = {}
            for i in range(sessions):
                token = client.post("/api/sessions", json={"platform": "synthetic", "consent": True,
                                                           "worker_id": f"W{i}", "session_id": f"S{i}"}).json()["token"]
                states[token] = client.post("/api/teach/session", headers={"X-Session-Token": token}).json()

            async def post(token: str, body: dict) -> tuple[int, dict]:
                raw, reply, given = json.dumps(body).encode(), {}, []
                scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
                         "scheme": "http", "path": "/api/teach/answer", "raw_path": b"/api/teach/answer",
                         "query_string": b"", "root_path": "", "client": ("127.0.0.1", 5000),
                         "server": ("testserver", 80),
                         "headers": [(b"host", b"testserver"), (b"content-type", b"application/json"),
                                     (b"x-session-token", token.encode()), (b"content-length", str(len(raw)).encode())]}

                async def receive():
                    if not given:
                        given.append(1)
                        return {"type": "http.request", "body": raw, "more_body": False}
                    await asyncio.Event().wait()  # the client never disconnects

                async def send(message):
                    if message["type"] == "http.response.start":
                        reply["status"] = message["status"]
                    else:
                        reply["body"] = reply.get("body", b"") + message.get("body", b"")

                await app(scope, receive, send)
                return reply["status"], json.loads(reply["body"])

            profiler = cProfile.Profile() if profile else None

            async def answer_all() -> tuple[int, float]:
                n, cpu0 = 0, time.process_time()
                if profiler:
                    profiler.enable()
                while any(not s["done"] for s in states.values()):
                    for token, state in states.items():
                        if state["done"]:
                            continue
                        move = state["current"]
                        status, states[token] = await post(token, {"episode": move["episode"], "step": move["step"],
                                                                   "answer": "good", "response_ms": 5})
                        if status != 200:
                            raise RuntimeError(f"answer got {status}: {states[token]}")
                        n += 1
                if profiler:
                    profiler.disable()
                return n, time.process_time() - cpu0

            n, cpu = client.portal.call(answer_all)
        app.state.engine.dispose()
    print(f"in-process: {sessions} sessions, {n} answers: {1000 * cpu / n:.3f} ms of CPU per answer"
          + (" (profiled: slower)" if profile else ""))
    from pipeline.teach import TeachLearner, plan_for

    plan = plan_for(study.teach, study.grid_size, study.start, study.goal, study.distractor, study.steps_per_episode)
    cpu0, answers, ends = time.process_time(), 0, 0.0
    for seed in range(sessions):
        learner = TeachLearner(plan, seed)
        while not learner.done_:
            t0 = time.process_time()
            outcome = learner.answer(1)
            answers += 1
            if outcome.episodes:
                ends += time.process_time() - t0
    cpu = time.process_time() - cpu0
    print(f"  the learner alone: {1000 * cpu / answers:.3f} ms of CPU per answer (construction included); "
          f"an episode-ending answer (with its unsupervised episodes) {1000 * ends / (sessions * plan.taught):.2f} ms")
    if profiler:
        pstats.Stats(profiler).sort_stats("tottime").print_stats(25)


def default_curves(sessions: int = 40, accuracy: float = 0.7) -> None:
    """Mean return per taught episode of the paper's teach task for a few schedules, each learner
    taught by a teacher whose answers agree with the true-goal oracle with probability ``accuracy``."""
    from pipeline.engine import AgentSpec
    from pipeline.teach import TeachLearner, TeachPlan, plan_for
    from pipeline.teacher import true_feedback

    study = load_study(TEACH_TOML)
    task = plan_for(study.teach, study.grid_size, study.start, study.goal, study.distractor,
                    study.steps_per_episode).task
    truth = true_feedback(task)
    for taught, between in ((10, 0), (10, 3), (10, 5)):
        for agent in (AgentSpec("q"), AgentSpec("ps", C=0.8), AgentSpec("clear")):
            curves = []
            for seed in range(sessions):
                rng = np.random.default_rng(seed)
                learner = TeachLearner(TeachPlan(task, agent, taught, between), seed)
                while not learner.done_:
                    right = int(truth[learner.state_, learner.action_])
                    learner.answer(right if rng.random() < accuracy else -right)
                returns = np.array(learner.returns_)
                curves.append(returns[[e - 1 for e in range(1, returns.size + 1) if learner.plan.is_taught(e)]])
            print(f"taught {taught}, {between} between, {agent.kind:5s}: mean return per taught episode "
                  + " ".join(f"{v:.1f}" for v in np.mean(curves, axis=0)))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--concurrency", type=int, default=200)
    parser.add_argument("--think", type=float, default=1.0, help="mean pause (s) between answers (default 1)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-memory", action="store_true", help="skip the in-process memory measurement")
    parser.add_argument("--curves", action="store_true", help="only print the learning curves behind the defaults")
    parser.add_argument("--in-process", action="store_true", help="only the app's CPU per answer, without HTTP")
    parser.add_argument("--profile", action="store_true", help="with --in-process: cProfile's top entries")
    args = parser.parse_args()
    wall0 = time.perf_counter()
    if args.in_process:
        in_process(40, args.profile)
        print(f"  whole command: {time.perf_counter() - wall0:.1f} s wall")
        return 0
    if args.curves:
        default_curves()
        print(f"  whole command: {time.perf_counter() - wall0:.1f} s wall")
        return 0
    run = serve_crowd(TEACH_TOML, "bench-teach-", lambda url: crowd(url, args.concurrency, args.think, args.seed))
    latencies, times, ends = run.outcome
    n = len(latencies)
    print(f"teach bench: {args.concurrency} sessions x {n // args.concurrency} answers, think {args.think} s, "
          f"one server process, SQLite")
    print_answers(run, latencies, times, ends, args.concurrency)
    print(server_line(run, n, "answer", per_session=args.concurrency))
    if not args.no_memory:
        per = memory_per_session(args.concurrency)
        print(f"  memory per learner in memory (tracemalloc, mid-session): {per / 1024:.1f} KiB")
    print(f"  whole command: {time.perf_counter() - wall0:.1f} s wall")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
