"""``clear-study benchmark-filters``: the benchmark of feedback filters beyond the paper (FILTERS.md)."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = ("Benchmark every feedback filter beside Q-learning and PS-p* across teacher models and teacher "
        "accuracies, and write FILTERS.md, filters.json and figures.")

#: The committed top-level report, beside REPRODUCTION.md.
TOP_LEVEL_REPORT = Path(__file__).resolve().parents[2] / "FILTERS.md"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.experiment import default_jobs
    from pipeline.filter_bench.simulation import DEFAULT_ACCURACIES, DEFAULT_TEACHERS, SimulationConfig
    from pipeline.filters import FILTERS

    defaults = SimulationConfig()
    parser.add_argument("--out", default="results/filters", help="output directory (default results/filters)")
    parser.add_argument("--runs", type=int, default=defaults.runs,
                        help=f"runs per teacher × placement × learner (default {defaults.runs})")
    parser.add_argument("--episodes", type=int, default=defaults.episodes,
                        help=f"episodes per run (default {defaults.episodes})")
    parser.add_argument("--grid", type=int, default=defaults.grid, help=f"N of the N×N grid (default {defaults.grid})")
    parser.add_argument("--placements", default="all",
                        help="distractor cells: 'all' (the paper's six) or x,y pairs separated by ';', as for simulate")
    parser.add_argument("--teachers", default=";".join(DEFAULT_TEACHERS), metavar="NAME[:k=v,...];...",
                        help="the teacher models, separated by ';' ('' for none; default: "
                        f"{';'.join(DEFAULT_TEACHERS)}, each at its defaults)")
    parser.add_argument("--accuracies", default=",".join(f"{p:g}" for p in DEFAULT_ACCURACIES), metavar="P,P,...",
                        help="the accuracy grid: the mistake teacher at error 1 - P for each P ('' for none; "
                        f"default {','.join(f'{p:g}' for p in DEFAULT_ACCURACIES)})")
    parser.add_argument("--filters", default=",".join(FILTERS),
                        help=f"the filters, each at its defaults (default: all, {','.join(FILTERS)})")
    parser.add_argument("--seed", type=int, default=0, help="root seed; the same seed gives identical files (default 0)")
    parser.add_argument("--jobs", type=int, default=None,
                        help=f"parallel worker processes (default: the cores this process may use, {default_jobs()} "
                        "here); results do not depend on it")
    parser.add_argument("--backend", default="loky", choices=("loky", "dask", "ray"), help="joblib backend (as for simulate)")
    from pipeline.filter_bench.replay import BENCH_CROWD_RESAMPLES, CALIBRATION_SETUP
    from pipeline.filter_bench.teach import SEEDS

    source = parser.add_mutually_exclusive_group()
    source.add_argument("--labels", metavar="FILE", help="replay this label export (labels.csv or .jsonl) instead of "
                        "the paper-sized synthetic crowd")
    source.add_argument("--db", metavar="URL", help="replay the labels of this study database instead")
    parser.add_argument("--teach-db", metavar="URL", help="also feed this teach study's stored sessions to each "
                        "filter's learner (the teach report's counterfactual)")
    parser.add_argument("--replay-runs", type=int, default=100, help="classifiers pretrained per filter (default 100)")
    parser.add_argument("--replay-episodes", type=int, default=750, help="episodes of each pretraining (default 750)")
    parser.add_argument("--crowd-bootstrap", type=int, default=BENCH_CROWD_RESAMPLES, metavar="N",
                        help=f"refits of each crowd-kit baseline for its CI (default {BENCH_CROWD_RESAMPLES})")
    parser.add_argument("--teach-seeds", type=int, default=SEEDS, help=f"seeds of the teach counterfactual (default {SEEDS})")
    parser.add_argument("--calibration-runs", type=int, default=CALIBRATION_SETUP["runs"],
                        help=f"runs of the calibration's simulation (default {CALIBRATION_SETUP['runs']})")
    parser.add_argument("--top-level", action="store_true",
                        help="also write the committed top-level FILTERS.md (done anyway when --out is the repository root)")


def config_from(args: argparse.Namespace):
    """Validate the arguments (ValueError, one line) and build the SimulationConfig."""
    import re

    from pipeline.filter_bench.simulation import SimulationConfig
    from pipeline.placements import parse_placements

    if args.grid < 4:  # the paper's six placements must be distinct cells
        raise ValueError(f"--grid must be at least 4, got {args.grid}")
    accuracies = []
    for item in filter(None, (a.strip() for a in args.accuracies.split(","))):
        try:
            accuracies.append(float(item))
        except ValueError:
            raise ValueError(f"--accuracies: {item!r} is not a number") from None
    return SimulationConfig(grid=args.grid, runs=args.runs, episodes=args.episodes,
                            placements=parse_placements(args.placements, args.grid),
                            teachers=tuple(t for t in re.split(r"[;\s]+", args.teachers) if t),
                            accuracies=tuple(accuracies),
                            filters=tuple(f for f in (f.strip() for f in args.filters.split(",")) if f),
                            seed=args.seed)


def command_line(args: argparse.Namespace) -> str:
    """The command as recorded in the report: only what changes the results, defaults left out."""
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    defaults = parser.parse_args([])
    parts = ["clear-study benchmark-filters", f"--runs {args.runs}", f"--episodes {args.episodes}", f"--seed {args.seed}"]
    for name in ("grid", "placements", "teachers", "accuracies", "filters", "labels", "replay_runs", "replay_episodes",
                 "crowd_bootstrap", "teach_seeds", "calibration_runs"):
        if getattr(args, name) != getattr(defaults, name):
            value = str(getattr(args, name))
            parts.append(f"--{name.replace('_', '-')} "
                         f"{value if value and ' ' not in value and ';' not in value else repr(value)}")
    return " ".join(parts)


def run(args: argparse.Namespace) -> int:
    from pipeline.experiment import check_parallel
    from pipeline.filter_bench.report import build_report, render_markdown, write_report
    from pipeline.filter_bench.simulation import agent_episodes, run_arrays, run_simulation, simulation_section
    from pipeline.outputs import check_writable, package_versions, write_atomic

    from app.commands.simulate import progress_bar

    if args.jobs is None:
        from pipeline.experiment import default_jobs

        args.jobs = default_jobs() if args.backend == "loky" else 1
    check_parallel(args.jobs, args.backend)
    config = config_from(args)
    check_replay_arguments(args)
    out = Path(args.out)
    top_level = args.top_level or out.resolve() == TOP_LEVEL_REPORT.parent
    check_writable(out)  # before any compute
    if top_level:
        check_writable(TOP_LEVEL_REPORT.parent)

    on_total, progress, close = progress_bar("benchmark-filters")
    on_total(agent_episodes(config))
    try:
        results = run_simulation(config, jobs=args.jobs, backend=args.backend, progress=progress)
    finally:
        close()
    report = build_report(command_line(args), package_versions(), simulation_section(config, results), config.to_dict(),
                          **replay_and_teach(args, config.filters))
    written = write_report(report, out, run_arrays(config, results))
    if top_level and TOP_LEVEL_REPORT != (out / "FILTERS.md").resolve():
        write_atomic(TOP_LEVEL_REPORT, render_markdown(report, figure_dir=_relative(out, TOP_LEVEL_REPORT.parent)).encode())
        written.append(TOP_LEVEL_REPORT)
    print(f"wrote {', '.join(str(p) for p in written)}")
    for line in report["verdict"]:
        print(f"- {line}")
    return 0


def _relative(out: Path, root: Path) -> str | None:
    """``out`` as a path relative to ``root`` (for the top-level copy's figure links), None if outside it."""
    try:
        return out.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return None


def check_replay_arguments(args: argparse.Namespace) -> None:
    """ValueError (one line) on a bad budget of the replay and teach halves, before any compute."""
    for name, low in (("replay_runs", 1), ("replay_episodes", 2), ("crowd_bootstrap", 0), ("teach_seeds", 2),
                      ("calibration_runs", 1)):
        if getattr(args, name) < low:
            raise ValueError(f"--{name.replace('_', '-')} must be at least {low}, got {getattr(args, name)}")


def replay_and_teach(args: argparse.Namespace, filters: tuple[str, ...]) -> dict:
    """The replay, label dependence, reliability and teach sections (pipeline.filter_bench.replay, .teach)."""
    from pipeline.filter_bench.replay import CALIBRATION_SETUP, replay_part
    from pipeline.filter_bench.teach import session_counterfactual, teach_section
    from pipeline.pretrain import PretrainConfig
    from pipeline.study import default_study_path, load_study

    rows, inputs = None, None
    if args.labels is not None:
        from pipeline.replay.inputs import read_label_file

        rows, sha256 = read_label_file(args.labels)
        inputs = {"source": "file", "labels_file": str(args.labels), "labels_file_sha256": sha256}
    elif args.db is not None:
        import sqlalchemy as sa

        from app.commands.replay import rows_from_database

        rows = rows_from_database(args.db, include_debug=False)
        if not rows:
            raise ValueError("--db: the database has no labels yet")
        inputs = {"source": "database", "database": sa.make_url(args.db).render_as_string(hide_password=True)}
    study = load_study()
    sections, _ = replay_part(study, rows, inputs,
                              PretrainConfig(runs=args.replay_runs, episodes=args.replay_episodes, seed=args.seed,
                                             ps_C=()),
                              seed=args.seed, crowd_resamples=args.crowd_bootstrap, jobs=args.jobs,
                              filters=tuple(filters), calibration={**CALIBRATION_SETUP, "runs": args.calibration_runs})
    teach = teach_section(load_study(default_study_path().with_name("paper-teach.toml")), filters, args.teach_seeds,
                          args.seed)
    if args.teach_db is not None:
        from app.core.db import existing_database
        from app.services.teach import taught_sessions

        with existing_database(args.teach_db, "the teach sessions") as db:
            teach["sessions"] = session_counterfactual(taught_sessions(db, include_debug=False), seed=args.seed,
                                                       filters=filters)
    return {**sections, "teach": teach}
