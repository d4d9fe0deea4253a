"""``clear-study reproduce``: the reproduction report (REPRODUCTION.md) under every reading of the paper."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = "Run the paper's sweep under every reading of its silent points and write REPRODUCTION.md."

#: The committed report at the top of the repository.
TOP_LEVEL_REPORT = Path(__file__).resolve().parents[2] / "REPRODUCTION.md"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", type=int, default=100, help="runs per placement × algorithm × reading (default 100)")
    parser.add_argument("--episodes", type=int, default=750, help="episodes per run (default 750)")
    parser.add_argument("--grid", type=int, default=15, help="N of the N×N grid (default 15)")
    parser.add_argument("--seed", type=int, default=0, help="root seed (default 0)")
    parser.add_argument("--out", default="results/reproduce", help="output directory (default results/reproduce)")
    parser.add_argument("--jobs", type=int, default=1, help="parallel worker processes (default 1); results do not depend on it")
    parser.add_argument("--backend", default="loky", choices=("loky", "dask", "ray"), help="joblib backend (as for simulate)")
    from app.commands.simulate import add_clear_options

    add_clear_options(parser, held=True)
    parser.add_argument(
        "--top-level",
        action="store_true",
        help="also write the committed top-level REPRODUCTION.md (done anyway when --out is the repository root)",
    )


def command_line(args: argparse.Namespace) -> str:
    """The command as recorded in the report: only what changes the results."""
    parts = ["clear-study reproduce", f"--runs {args.runs}", f"--episodes {args.episodes}", f"--seed {args.seed}"]
    if args.grid != 15:
        parts.append(f"--grid {args.grid}")
    parts += [f"--{'' if name == 'off_grid' else 'clear-'}{name.replace('_', '-')} {value}"
              for name, value in held_options(args)]
    return " ".join(parts)


def held_options(args: argparse.Namespace) -> tuple[tuple[str, str], ...]:
    """The options given on the command line, held fixed in every reading: (name, value) pairs."""
    from pipeline.clear import CLEAR_OPTIONS

    held = [(name, getattr(args, f"clear_{name}")) for name in CLEAR_OPTIONS] + [("off_grid", args.off_grid)]
    return tuple((name, value) for name, value in held if value is not None)


def run(args: argparse.Namespace) -> int:
    from pipeline.experiment import check_parallel, write_outputs
    from pipeline.outputs import check_writable, json_bytes, package_versions, write_atomic
    from pipeline.reproduce import ReproduceConfig, agent_episodes, render_markdown, run_reproduction

    from app.commands.simulate import progress_bar

    check_parallel(args.jobs, args.backend)
    config = ReproduceConfig(runs=args.runs, episodes=args.episodes, grid=args.grid, seed=args.seed,
                             held=held_options(args))
    out = Path(args.out)
    top_level = args.top_level or out.resolve() == TOP_LEVEL_REPORT.parent
    check_writable(out)
    if top_level:
        check_writable(TOP_LEVEL_REPORT.parent)

    versions = package_versions()
    on_total, progress, close = progress_bar("reproduce")
    on_total(agent_episodes(config))
    try:
        evidence = run_reproduction(
            config,
            jobs=args.jobs,
            backend=args.backend,
            progress=progress,
            on_default_sweep=lambda result: write_outputs(result, out / "default-reading", versions),
        )
    finally:
        close()
    command = command_line(args)
    report = render_markdown(evidence, versions, command)
    write_atomic(out / "reproduction.json", json_bytes({"command": command, "versions": versions, **evidence}))
    write_atomic(out / "REPRODUCTION.md", report.encode())
    written = [out / "REPRODUCTION.md"]
    if top_level and TOP_LEVEL_REPORT != (out / "REPRODUCTION.md").resolve():
        write_atomic(TOP_LEVEL_REPORT, report.encode())
        written.append(TOP_LEVEL_REPORT)
    print(f"wrote {', '.join(str(p) for p in written)}, {out / 'reproduction.json'} and {out / 'default-reading'}/")
    return 0
