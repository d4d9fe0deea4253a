"""`clear-study prolific approve|reject --study-id ID [--dry-run]`: decide a Prolific study's
submissions from the sessions on this server (token from PROLIFIC_API_TOKEN)."""

from __future__ import annotations

import argparse
import os

HELP = "approve or reject a Prolific study's submissions by their sessions' outcomes"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("action", choices=("approve", "reject"),
                        help="approve: sessions that completed with the checks passed; "
                             "reject: sessions that failed the checks (with the study's message and category)")
    parser.add_argument("--study-id", required=True, help="the Prolific study ID (Prolific's %%STUDY_ID%%)")
    parser.add_argument("--dry-run", action="store_true", help="list the decisions and send nothing")
    parser.add_argument("--api-base", default=None,
                        help="Prolific API base URL (default https://api.prolific.com/api/v1/; tests use a local server)")


def run(args: argparse.Namespace) -> int:
    from app.core.config import load_settings
    from app.core.db import make_engine, session_factory
    from app.services.export import export_participant_rows
    from app.services.prolific import API_BASE, TOKEN_ENV, Ledger, ProlificClient, decide
    from pipeline.study import load_study

    settings = load_settings()
    study = load_study(settings.STUDY_FILE)
    engine = make_engine(settings.database_url)
    try:
        with session_factory(engine)() as db:
            rows = export_participant_rows(db, raw_ids=True)
    except Exception as e:  # a missing or unmigrated database is the user's to fix
        raise ValueError(f"cannot read the sessions from {settings.database_url.split('@')[-1]}: "
                         f"{type(e).__name__}; run `clear-study serve` once to create the database") from None
    finally:
        engine.dispose()
    outcomes = {row["raw_prolific_pid"]: row["outcome"] for row in rows
                if row["platform"] == "prolific" and row["raw_prolific_pid"]
                and row["raw_prolific_study_id"] in ("", args.study_id)}
    ledger = Ledger(settings.DATA_DIR / "prolific" / f"{args.study_id}.jsonl")
    client = ProlificClient(os.environ.get(TOKEN_ENV, ""), args.api_base or API_BASE)
    try:
        decisions = decide(args.action, client.submissions(args.study_id), outcomes, ledger.done())
        acting = [d for d in decisions if d.action != "skip"]
        for d in decisions:
            verb = "skip" if d.action == "skip" else ("would " + d.action if args.dry_run else d.action)
            print(f"{verb} {d.submission_id} (participant {d.participant_id}): {d.reason}")
            if d.action == "skip" or args.dry_run:
                continue
            if d.action == "approve":
                client.approve(d.submission_id)
            else:
                client.reject(d.submission_id, study.platforms.prolific.reject_message,
                              study.platforms.prolific.reject_category)
            ledger.record(d)
    finally:
        client.close()
    done = "would be" if args.dry_run else "were"
    past = {"approve": "approved", "reject": "rejected"}[args.action]
    print(f"{len(acting)} submission(s) {done} {past}, {len(decisions) - len(acting)} skipped "
          f"(study {args.study_id}, {len(outcomes)} Prolific session(s) on this server)")
    return 0
