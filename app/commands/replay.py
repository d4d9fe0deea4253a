"""``clear-study replay``: pass collected labels through the pretrained CLEAR classifiers (Section V-B)."""

from __future__ import annotations

import argparse
from pathlib import Path

from app.services.replay import default_replay_dir, replay_to_directory, summary_line
from pipeline.baselines import CROWD_RESAMPLES, default_jobs
from pipeline.study import GROUND_TRUTHS

HELP = "Replay collected labels through pretrained CLEAR classifiers: keep/invert/discard and accuracy before/after."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--classifiers", required=True, metavar="DIR", help="output directory of clear-study pretrain")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--db", metavar="URL", help="SQLAlchemy URL of the study database (read with the server's export)")
    source.add_argument("--labels", metavar="FILE", help="the server's label export: labels.csv or labels.jsonl")
    parser.add_argument(
        "--out", metavar="DIR", help="output directory (default DATA_DIR/replay/<UTC time>, shown on the admin dashboard)"
    )
    parser.add_argument("--include-debug", action="store_true", help="keep debug participants (excluded by default)")
    parser.add_argument(
        "--include-incomplete", action="store_true", help="keep sessions with fewer labels than the study has actions"
    )
    parser.add_argument("--exclude-synthetic", action="store_true", help="drop synthetic participants (kept and flagged by default)")
    parser.add_argument("--include-flagged", action="store_true",
                        help="keep participants whose quality flags the study excludes on (excluded by default)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the bootstrap over classifiers (default 0)")
    parser.add_argument("--bootstrap", type=int, default=2000, metavar="N", help="bootstrap resamples (default 2000)")
    parser.add_argument(
        "--ground-truth", choices=GROUND_TRUTHS, default="manhattan",
        help="what makes a label correct (default manhattan; see docs/science/ground-truth.md)",
    )
    parser.add_argument(
        "--crowd-bootstrap", type=int, default=CROWD_RESAMPLES, metavar="N",
        help=f"participant-bootstrap resamples of the Dawid-Skene and MACE baselines, each a refit "
        f"(default {CROWD_RESAMPLES}; 0: no interval)",
    )
    parser.add_argument("--study-id", metavar="ID",
                        help="with --db: only this study's labels (its TOML's id), when several share the database")
    from pipeline.filters import DEFAULT_FILTER, FILTERS

    parser.add_argument("--filter", default=None, choices=list(FILTERS),
                        help="the feedback filter the labels pass through, at the classifiers' trust C (default: "
                        f"the one the classifiers were pretrained under, {DEFAULT_FILTER} for the paper's; "
                        "see pipeline.filters)")
    parser.add_argument("--filter-param", action="append", default=[], metavar="NAME=VALUE",
                        help="a parameter of the filter, e.g. threshold=0.95 for clear-gated (repeatable)")
    parser.add_argument(
        "--jobs", type=int, default=None, metavar="N",
        help="worker processes for the crowd-kit refits (default: the cores this process may use, "
        f"{default_jobs()} here); results do not depend on it",
    )


def rows_from_database(url: str, include_debug: bool, abandon_minutes: int = 30,
                       study_id: str | None = None) -> list[dict]:
    """The label export rows of the database at ``url`` (of study ``study_id`` only, unless None),
    read with the server's own export function."""
    from app.core.db import existing_database
    from app.services.export import export_label_rows

    with existing_database(url, "the study's labels") as db:
        return export_label_rows(db, include_debug=include_debug, abandon_minutes=abandon_minutes,
                                 study_id=study_id)


def run(args: argparse.Namespace) -> int:
    from app.commands.simulate import filter_params_from
    from pipeline.filters import make_filter
    from pipeline.replay.inputs import read_label_file

    filter_params = filter_params_from(args.filter_param)
    if args.filter is not None:
        make_filter(args.filter, filter_params)  # a bad parameter is refused before anything is read

    if args.db is not None:
        rows = rows_from_database(args.db, args.include_debug, study_id=args.study_id)
        import sqlalchemy as sa

        inputs = {"source": "database", "database": sa.make_url(args.db).render_as_string(hide_password=True)}
        if not rows:
            raise ValueError("--db: the database has no labels yet")
    else:
        rows, file_sha256 = read_label_file(args.labels)
        inputs = {"source": "file", "labels_file": str(args.labels), "labels_file_sha256": file_sha256}
    if args.out is None:
        from app.core.config import load_settings

        out = default_replay_dir(load_settings().DATA_DIR)
    else:
        out = Path(args.out)
    jobs = default_jobs() if args.jobs is None else args.jobs
    try:
        report = replay_to_directory(
            rows,
            inputs,
            args.classifiers,
            out,
            include_debug=args.include_debug,
            include_incomplete=args.include_incomplete,
            exclude_synthetic=args.exclude_synthetic,
            include_flagged=args.include_flagged,
            seed=args.seed,
            n_resamples=args.bootstrap,
            ground_truth=args.ground_truth,
            crowd_resamples=args.crowd_bootstrap,
            jobs=jobs,
            filter_name=args.filter,
            filter_params=filter_params,
        )
    finally:
        if jobs > 1:  # the crowd-kit refits ran in loky workers: none outlives the command
            from pipeline.experiment import release_workers

            release_workers()
    print(summary_line(report) + f" -> {out}")
    return 0
