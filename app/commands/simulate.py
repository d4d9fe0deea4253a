"""``clear-study simulate``: the paper's simulation sweep (Table I, Fig. 4)."""

from __future__ import annotations

import argparse

HELP = "Run the paper's simulation sweep (Section IV-A) and write Table I, Fig. 4 plots, curves and statistics."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", type=int, default=100, help="runs per placement × algorithm (default 100)")
    parser.add_argument("--episodes", type=int, default=750, help="episodes per run (default 750)")
    parser.add_argument("--grid", type=int, default=15, help="N of the N×N grid (default 15)")
    parser.add_argument(
        "--placements",
        default="all",
        help="distractor cells: 'all' (the paper's six) or x,y pairs separated by ';' or spaces, "
        "coordinates as integers or N-k, e.g. '0,0;N-1,0' (default all)",
    )
    parser.add_argument(
        "--algorithms",
        default="q,clear,ps-0.1,ps-0.25,ps-0.75,ps-0.9,ps-pstar",
        help="comma list of q, clear, ps-<C> (C in [0, 1]) and ps-pstar (default: the paper's seven)",
    )
    parser.add_argument("--seed", type=int, default=0, help="root seed; the same seed gives identical files (default 0)")
    parser.add_argument("--out", default="results/simulate", help="output directory (default results/simulate)")
    from pipeline.experiment import default_jobs

    parser.add_argument("--jobs", type=int, default=None,
                        help=f"parallel worker processes (default: with loky, the cores this process may use, {default_jobs()} "
                        "here; with a cluster, every worker of it); results do not depend on it")
    parser.add_argument(
        "--backend",
        default="loky",
        choices=("loky", "dask", "ray"),
        help="joblib backend: loky (local processes, default); dask (DASK_SCHEDULER_ADDRESS or the current "
        "client); ray (RAY_ADDRESS or 'auto')",
    )
    parser.add_argument(
        "--scheduler", default=None, metavar="ADDRESS",
        help="send the chunks to the Dask scheduler at ADDRESS (e.g. tcp://10.0.0.5:8786); implies --backend dask",
    )
    parser.add_argument(
        "--kernel",
        default="numba",
        choices=("numba", "numpy"),
        help="engine kernel: numba (compiled, default) or numpy (whole-batch numpy operations); same curves",
    )
    add_clear_options(parser)


def add_clear_options(parser: argparse.ArgumentParser, held: bool = False) -> None:
    """--feedback-rate, --end-at-goal, --off-grid and one --clear-<option> per CLEAR option.

    With ``held`` (``reproduce``) the interpretation options default to None: "varied by
    the reproduction's design"; a value given holds that option fixed in every reading.
    """
    from pipeline.clear import CLEAR_OPTIONS, CLEARConfig
    from pipeline.task import OFF_GRID

    if not held:
        from pipeline.teacher import TEACHERS

        parser.add_argument("--feedback-rate", type=float, default=0.8, help="probability of feedback per action (default 0.8)")
        parser.add_argument(
            "--teacher", default="paper", metavar="NAME[:key=value,...]",
            help=f"the simulated teacher: {', '.join(TEACHERS)} (default paper: the oracle of the distractor); "
            "parameters after a colon, e.g. mistake:error=0.3 or crowd:a=8,b=2 (see pipeline.teacher)",
        )
        parser.add_argument(
            "--end-at-goal", action="store_true", help="sensitivity option: end an episode at the true goal (paper: it does not)"
        )
    defaults = CLEARConfig()
    varied = " (default: varied by the reproduction's design; a value holds it fixed in every reading)"
    parser.add_argument(
        "--off-grid", default=None if held else OFF_GRID[0], choices=OFF_GRID,
        help=("what a move off the grid does: stay or slide along the wall" + varied) if held else
        f"what a move off the grid does: stay or slide along the wall (default {OFF_GRID[0]}; see pipeline.task.ReachTask)",
    )
    if not held:
        from pipeline.filters import FILTERS

        parser.add_argument("--filter", default=defaults.filter, choices=list(FILTERS),
                            help=f"CLEAR's feedback filter (default {defaults.filter}, the paper's rule; "
                            "see pipeline.filters)")
        parser.add_argument("--filter-param", action="append", default=[], metavar="NAME=VALUE",
                            help="a parameter of the filter, e.g. threshold=0.95 for clear-gated (repeatable)")
    for name, choices in CLEAR_OPTIONS.items():
        parser.add_argument(
            f"--clear-{name.replace('_', '-')}",
            dest=f"clear_{name}",
            default=None if held else getattr(defaults, name),
            choices=choices,
            help=f"CLEAR interpretation option {name}" + (varied if held else
                                                          f" (default {getattr(defaults, name)}; see pipeline.clear.CLEARConfig)"),
        )


def filter_params_from(items: list[str]) -> dict[str, float]:
    """The ``--filter-param NAME=VALUE`` items as ``{name: value}``; ValueError (one line) on a malformed one."""
    params = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            params[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise ValueError(f"--filter-param: expected NAME=NUMBER, got {item!r}")
    return params


def clear_config_from(args: argparse.Namespace):
    """The CLEARConfig chosen by the --clear-* options."""
    from pipeline.clear import CLEAR_OPTIONS, CLEARConfig
    from pipeline.filters import check_config

    options = {name: getattr(args, f"clear_{name}") for name in CLEAR_OPTIONS}
    if getattr(args, "filter", None) is not None:
        options.update(filter=args.filter, filter_params=filter_params_from(args.filter_param))
    config = CLEARConfig(**options)
    check_config(config)
    return config


def sweep_config_from(args: argparse.Namespace):
    """Validate the arguments (ValueError with one line) and build the SweepConfig."""
    from pipeline.experiment import SweepConfig, check_parallel, parse_algorithms
    from pipeline.placements import parse_placements

    if getattr(args, "scheduler", None) is not None:
        if args.backend not in ("loky", "dask"):  # loky is the default: --scheduler alone chooses dask
            raise ValueError(f"--scheduler is the address of a Dask scheduler; it cannot go with --backend {args.backend}")
        args.backend = "dask"
    if args.jobs is None:  # a cluster backend takes --jobs 1 as "every worker of the cluster"
        from pipeline.experiment import default_jobs

        args.jobs = default_jobs() if args.backend == "loky" else 1
    check_parallel(args.jobs, args.backend)
    if args.grid < 2:  # placements are parsed against the grid before SweepConfig checks the rest
        raise ValueError(f"--grid must be at least 2, got {args.grid}")
    clear = clear_config_from(args)
    algorithms = parse_algorithms(args.algorithms, clear)
    placements = parse_placements(args.placements, args.grid)
    return SweepConfig(
        grid=args.grid,
        runs=args.runs,
        episodes=args.episodes,
        placements=placements,
        algorithms=tuple(a.name for a in algorithms),
        seed=args.seed,
        feedback_rate=args.feedback_rate,
        end_at_goal=args.end_at_goal,
        off_grid=args.off_grid,
        clear=clear,
        kernel=args.kernel,
        teacher=args.teacher,
    )


def progress_bar(description: str):
    """A tqdm bar on stderr counting agent-episodes; returns (on_total, progress, close)."""
    import sys

    from tqdm import tqdm

    bar = tqdm(total=0, desc=description, unit="ep", unit_scale=True, file=sys.stderr, mininterval=0.5)

    def on_total(n: int) -> None:
        bar.total = n
        bar.refresh()

    return on_total, bar.update, bar.close


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from pipeline.experiment import PlacementOutputs, SweepResult, placement_outputs, run_sweep, write_outputs
    from pipeline.outputs import check_writable
    from pipeline.tables import table1_markdown, table1_rows

    config = sweep_config_from(args)
    out = Path(args.out)
    check_writable(out)  # before any compute
    prepared: dict[tuple[int, int], PlacementOutputs] = {}

    def summarise_placement(part: SweepResult) -> None:
        # Each placement's statistics and figure while the workers compute the others: ~0.7 s
        # each here, which would otherwise follow the sweep.
        (placement,) = part.config.placements
        prepared[placement] = placement_outputs(part, placement)

    on_total, progress, close = progress_bar("simulate")
    try:
        result = run_sweep(config, jobs=args.jobs, backend=args.backend, progress=progress, on_total=on_total,
                           scheduler=args.scheduler, on_placement=summarise_placement)
    finally:
        close()
    summary = write_outputs(result, out, prepared=prepared)
    sys.stdout.write(table1_markdown(table1_rows(summary["results"], config.grid)))
    print(f"wrote {out}/summary.json, table1.md, table1.csv, curves.npz and {len(config.placements)} fig4 PNGs")
    return 0
