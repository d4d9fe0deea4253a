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

``--teacher NAME[:key=value,...]`` (label and teach modes): each participant answers as that
teacher model of :mod:`pipeline.teacher` does instead ("not sure" / "none" where it is silent);
``--accuracy`` then does not apply.
"""

from __future__ import annotations

import argparse
from typing import get_args

from pipeline.study import DEFAULT_MODE, ModeName, load_study

#: The noise model's target accuracy: the paper's 57.5 % (pipeline.crowd).
DEFAULT_ACCURACY = 0.575

HELP = "Send synthetic participants (platform synthetic, documented noise model) through a running study server."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.teacher import TEACHERS

    parser.add_argument("--participants", type=int, default=10, help="synthetic participants (default 10)")
    parser.add_argument(
        "--accuracy", type=float, default=None,
        help=f"expected fraction of labels agreeing with the true goal (default {DEFAULT_ACCURACY})"
    )
    parser.add_argument("--teacher", metavar="NAME[:k=v,...]", default=None,
                        help="label and teach modes: participants answer as this teacher model "
                             f"({', '.join(TEACHERS)}; e.g. mistake:error=0.3) instead of the noise model at --accuracy")
    parser.add_argument("--seed", type=int, default=0, help="seed of the crowd's labels and response times (default 0)")
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="base URL of the study server (default http://127.0.0.1:8000)")
    parser.add_argument("--concurrency", type=int, default=4, help="participants taking part at the same time (default 4)")
    parser.add_argument("--study", metavar="FILE", help="study TOML the server runs (default STUDY_FILE, else the paper's)")
    parser.add_argument("--timeout", type=float, default=30.0, help="seconds per request (default 30)")
    modes = get_args(ModeName)
    parser.add_argument("--mode", choices=modes, default=DEFAULT_MODE,
                        help=f"the study's mode ({', '.join(modes)}; default {DEFAULT_MODE}): the crowd does what "
                             "that mode's participants do, and a study in another mode is refused")


def run(args: argparse.Namespace) -> int:
    from app.core.config import load_settings
    from app.modes import mode_of
    from app.modes.crowd import CrowdOptions
    from pipeline.teacher import make_teacher

    if args.concurrency < 1:
        raise ValueError(f"--concurrency must be at least 1, got {args.concurrency}")
    if args.teacher is not None:
        if args.accuracy is not None:
            raise ValueError("simulate-crowd: pass --teacher or --accuracy, not both (a teacher model has its own accuracy)")
        make_teacher(args.teacher)  # a bad name or parameter fails here, before any request
    study = load_study(args.study if args.study is not None else load_settings().STUDY_FILE)
    if args.mode != study.mode:
        raise ValueError(f"simulate-crowd: study {study.id!r} is in the {study.mode} mode; pass --mode {study.mode}")
    options = CrowdOptions(url=args.url, participants=args.participants, seed=args.seed, concurrency=args.concurrency,
                           accuracy=DEFAULT_ACCURACY if args.accuracy is None else args.accuracy,
                           timeout=args.timeout, teacher=args.teacher)
    print(mode_of(study).crowd(options, study))  # the study mode's own crowd (app.modes)
    return 0
