"""``clear-study simulate-crowd``: synthetic participants taking part through the study's HTTP API.

They make the same requests as the study page (contract B): GET /api/study, POST
/api/sessions with platform "synthetic", PUT /api/labels/{clip}/{step} for every
action in the clip order the server gave, POST /api/complete. Their labels come
from the noise model of :mod:`pipeline.crowd`. Each synthetic participant is a new
anonymous session (no worker ID), so running the command again adds new
participants. ``response_ms`` is reported, not waited for.

``--mode teach`` (a teach-mode study): each participant POSTs /api/sessions, POST
/api/teach/session, then answers every move the server's learner shows with POST
/api/teach/answer until every taught episode is done, and POST /api/teach/complete.
Its answers follow the same noise model (:mod:`pipeline.teach_crowd`).
"""

from __future__ import annotations

import argparse

HELP = "Send synthetic participants (platform synthetic, documented noise model) through a running study server."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--participants", type=int, default=10, help="synthetic participants (default 10)")
    parser.add_argument(
        "--accuracy", type=float, default=0.575, help="expected fraction of labels agreeing with the true goal (default 0.575)"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the crowd's labels and response times (default 0)")
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="base URL of the study server (default http://127.0.0.1:8000)")
    parser.add_argument("--concurrency", type=int, default=4, help="participants taking part at the same time (default 4)")
    parser.add_argument("--study", metavar="FILE", help="study TOML the server runs (default STUDY_FILE, else the paper's)")
    parser.add_argument("--timeout", type=float, default=30.0, help="seconds per request (default 30)")
    parser.add_argument("--mode", choices=("label", "teach"), default="label",
                        help="label the study's clips (default) or teach a teach-mode study's learners live")


def _check_study(info: dict, study) -> None:
    """The server must run the study whose ground truth the crowd uses."""
    if info.get("id") != study.id:
        raise ValueError(
            f"simulate-crowd: the server runs study {info.get('id')!r}, not {study.id!r} (pass --study with its file)"
        )
    if study.mode == "teach":
        return
    server_steps = {int(c["index"]): len(c.get("steps", [])) for c in info.get("clips", [])}
    ours = {clip: len(path.cells) - 1 for clip, path in enumerate(study.paths)}
    if server_steps != ours:
        raise ValueError(f"simulate-crowd: the server's clips {server_steps} differ from study {study.id!r}'s {ours}")


def _crowd(args: argparse.Namespace, study, **kwargs) -> list:
    """Check that the server runs ``study``, then run the crowd (app.crowd_client.run_crowd with
    ``kwargs``); the first participant's failure is raised as one line."""
    import asyncio

    import httpx

    from app.crowd_client import get_study, run_crowd

    url = args.url.rstrip("/")

    async def crowd() -> list:
        async with httpx.AsyncClient(base_url=url, timeout=args.timeout) as client:
            _check_study(await get_study(client), study)
        return await run_crowd(url, args.participants, concurrency=args.concurrency, seed=args.seed,
                               timeout_s=args.timeout, worker_prefix=None, stop_on_error=True, **kwargs)

    try:
        runs = asyncio.run(crowd())
    except ValueError as e:
        raise ValueError(str(e) if str(e).startswith("simulate-crowd:") else f"simulate-crowd: {e}") from None
    for run in sorted(runs, key=lambda r: r.index):
        if run.errors:
            raise ValueError(f"simulate-crowd: {run.errors[0]}")
    return runs


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from app.core.config import load_settings
    from pipeline.crowd import draw_crowd
    from pipeline.study import load_study

    if args.concurrency < 1:
        raise ValueError(f"--concurrency must be at least 1, got {args.concurrency}")
    study = load_study(args.study if args.study is not None else load_settings().STUDY_FILE)
    if (study.mode == "teach") != (args.mode == "teach"):
        raise ValueError(f"simulate-crowd: study {study.id!r} is in the {study.mode} mode; pass --mode {study.mode}")
    if args.mode == "teach":
        return _run_teach(args, study)
    crowd = draw_crowd(study, args.participants, args.accuracy, args.seed)
    index = {(la.clip, la.step): j for j, la in enumerate(study.labelled_actions())}
    # practice and catch moves: the simulated crowd is attentive (it answers them as told)
    checks = {(la.clip, la.step): la.expected_label for la in study.shown_actions() if la.role != "main"}
    comprehension = study.checks.comprehension

    def answers(i: int):
        def answer(clip: int, step: int) -> tuple[str, int]:
            if (clip, step) in checks:
                return checks[(clip, step)], int(np.median(crowd.response_ms[i]))
            j = index[(clip, step)]
            return ("good" if crowd.good[i, j] else "bad"), int(crowd.response_ms[i, j])
        return answer

    runs = _crowd(args, study, answers=answers,
                  comprehension=comprehension.correct if comprehension is not None else None)
    sent = np.zeros(crowd.good.shape, dtype=bool)
    for r in runs:
        for key in r.acknowledged.keys() & index.keys():
            sent[r.index, index[key]] = True

    agree = crowd.good == crowd.oracle_good[None, :]
    m = crowd.model
    print(
        f"simulate-crowd: {args.participants} participants completed, {int(sent.sum())} labels sent to {args.url}; "
        f"realised accuracy {agree[sent].mean():.4f} against the true-goal oracle (target {args.accuracy}; model: "
        f"told-goal fraction {m.told_fraction:.3f}, flip probability {m.flip_probability:.3f})"
    )
    return 0


def _run_teach(args: argparse.Namespace, study) -> int:
    """The teach mode's crowd: every participant teaches its own learner to the end."""
    from pipeline.crowd import crowd_model
    from pipeline.teach import plan_for
    from pipeline.teach_crowd import TeachingParticipant
    from pipeline.teacher import true_feedback

    if args.participants < 1:
        raise ValueError(f"--participants must be at least 1, got {args.participants}")
    model = crowd_model(study, args.accuracy)
    task = plan_for(study.teach, study.grid_size, study.start, study.goal, study.distractor,
                    study.steps_per_episode).task
    truth = true_feedback(task)
    crowd = [TeachingParticipant(model, task, study.objects_cell(study.told_goal), args.seed, i)
             for i in range(args.participants)]
    answered = [0] * args.participants
    agreeing = [0] * args.participants

    def teach_answers(i: int):
        def answer(move: dict) -> tuple[str, int]:
            text, ms = crowd[i].answer(move["state"], move["action"])
            answered[i] += 1
            agreeing[i] += (text == "good") == (truth[task.state_index(tuple(move["state"])), move["action"]] == 1)
            return text, ms
        return answer

    _crowd(args, study, teach_answers=teach_answers)
    total = sum(answered)
    print(
        f"simulate-crowd: {args.participants} participants taught their learners to the end, {total} answers sent "
        f"to {args.url}; realised accuracy {sum(agreeing) / total:.4f} against the true-goal oracle (target "
        f"{args.accuracy}; model: told-goal fraction {model.told_fraction:.3f}, flip probability "
        f"{model.flip_probability:.3f})"
    )
    return 0
