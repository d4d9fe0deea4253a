"""Speed and memory of the simulation sweep (issue 2, item 9). Prints figures; asserts nothing.

    .venv/bin/python bench/simulate.py              # all three measurements, each in a fresh process
    .venv/bin/python bench/simulate.py --part sweep --jobs 2
    .venv/bin/python bench/simulate.py --part ratio
    .venv/bin/python bench/simulate.py --part big
    .venv/bin/python bench/simulate.py --part passes
    .venv/bin/python bench/simulate.py --part filters

- sweep: the full default sweep (6 placements × 7 algorithms × 100 runs × 750
  episodes, 15×15) through pipeline.experiment.run_sweep: wall time,
  agent-steps/s, peak RSS of this process and of its (reaped) worker processes.
- ratio: per run-episode time of the plain reference (pipeline.reference, one
  run per call, sklearn MultinomialNB) against the batched engine with each
  kernel on the same configuration (the paper's seven learners, distractor
  (0,0), 15×15, 750 episodes). The reference runs 1 run per learner and the
  engine 100 runs per learner in one call. Each timing is the best of
  --repeats, taken in turn so that all three see the same machine. The
  kernel's compile or cache load happens before the timing and is printed on
  its own line.
- passes: the compiled kernel's time per agent-step for 100 runs of the same
  configuration (300 episodes) with passes of 5, 10, 20, 50 and 100 runs
  (pipeline.engine.PASS_TABLE_BYTES set to match), best of --repeats.
- filters: the compiled kernel's time per agent-step of one CLEAR learner, 100 runs × 300
  episodes on 15×15 (distractor (0,0)), for each filter of pipeline.filters.FILTERS at its
  defaults, best of --repeats, the filters in turn, in CPU time (the kernel is one thread). Also runs against a ``pipeline`` from
  before the filters (``PYTHONPATH=DIR``, ``DIR`` a ``git archive`` of an older commit): it
  then times the paper's CLEAR alone, the figure to hold the default path to. Last, the
  paper's seven learners in one batch (the default sweep's engine call).
- big: peak RSS of a 50×50 sweep of 100 runs (all six placements × seven
  learners, few episodes: memory is set by the state tables, not the length).
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import time


def _peak_rss_mb() -> tuple[float, float]:
    """Peak RSS in MB of this process and of its largest reaped child (Linux: ru_maxrss in KB)."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return own, children


def _sweep(grid: int, runs: int, episodes: int, jobs: int, label: str) -> None:
    from pipeline.experiment import PAPER_ALGORITHMS, SweepConfig, run_sweep
    from pipeline.placements import paper_placements

    config = SweepConfig(grid=grid, runs=runs, episodes=episodes, placements=paper_placements(grid))
    start = time.perf_counter()
    run_sweep(config, jobs=jobs)
    wall = time.perf_counter() - start  # run_sweep has reaped its workers, so RUSAGE_CHILDREN includes them
    steps = len(config.placements) * len(PAPER_ALGORITHMS) * runs * episodes * 2 * grid
    own, children = _peak_rss_mb()
    print(f"{label}: {len(config.placements)} placements x {len(PAPER_ALGORITHMS)} algorithms x {runs} runs x "
          f"{episodes} episodes on {grid}x{grid}, --jobs {jobs}")
    print(f"  wall time        {wall:.1f} s")
    print(f"  agent-steps/s    {steps / wall:,.0f}  ({steps:,} agent-steps)")
    print(f"  peak RSS         {max(own, children):,.0f} MB (main {own:,.0f} MB, largest worker {children:,.0f} MB)")


def _ratio(reference_episodes: int, batched_runs: int, repeats: int) -> None:
    from pipeline.engine import AgentSpec, run_batch
    from pipeline.reference import run_reference
    from pipeline.task import ReachTask
    from pipeline.teacher import static_p_star

    task = ReachTask(grid=15, distractor=(0, 0))
    agents = [AgentSpec("q"), AgentSpec("clear")] + [AgentSpec("ps", C=c) for c in (0.1, 0.25, 0.75, 0.9, static_p_star(task))]
    start = time.perf_counter()
    run_batch(task, agents, runs=1, episodes=1, seed=0)  # compiles the kernel, or loads it from numba's cache
    first_call = time.perf_counter() - start
    best = {name: float("inf") for name in ("reference", "numba", "numpy")}  # seconds per run-episode
    for _ in range(repeats):  # best of `repeats` for each, interleaved so that both see the same machine
        start = time.perf_counter()
        for agent in agents:
            run_reference(task, agent, episodes=reference_episodes, seed=0, run=0)
        best["reference"] = min(best["reference"], (time.perf_counter() - start) / (len(agents) * reference_episodes))
        for kernel in ("numba", "numpy"):
            start = time.perf_counter()
            run_batch(task, agents, runs=batched_runs, episodes=reference_episodes, seed=0, kernel=kernel)
            best[kernel] = min(best[kernel], (time.perf_counter() - start) / (len(agents) * batched_runs * reference_episodes))
    steps = 2 * task.grid
    print(f"ratio: the paper's 7 learners, 15x15, distractor (0,0), {reference_episodes} episodes, best of {repeats}; "
          f"reference 1 run per learner, batched {batched_runs} runs per learner in one call")
    print(f"  first call       {first_call:.2f} s (numba compiling the kernel, or loading it from its cache)")
    print(f"  reference        {best['reference'] * 1e3:.3f} ms per run-episode")
    for kernel in ("numba", "numpy"):
        per_step = best[kernel] / steps * 1e6
        print(f"  batched {kernel:<6}   {best[kernel] * 1e3:.4f} ms per run-episode ({per_step:.3f} us per agent-step), "
              f"speed-up {best['reference'] / best[kernel]:,.0f}x per run")


def _passes(repeats: int, episodes: int = 300) -> None:
    import pipeline.engine as engine
    from pipeline.engine import AgentSpec, run_batch
    from pipeline.task import ReachTask
    from pipeline.teacher import static_p_star

    task = ReachTask(grid=15, distractor=(0, 0))
    agents = [AgentSpec("q"), AgentSpec("clear")] + [AgentSpec("ps", C=c) for c in (0.1, 0.25, 0.75, 0.9, static_p_star(task))]
    run_batch(task, agents, runs=1, episodes=1, seed=0)  # compile or load the kernel first
    sizes = (5, 10, 20, 50, 100)
    best = {size: float("inf") for size in sizes}
    default = engine.PASS_TABLE_BYTES
    try:
        for _ in range(repeats):  # sizes in turn, so that each sees the same machine
            for size in sizes:
                engine.PASS_TABLE_BYTES = size * engine.table_bytes_per_run(task, len(agents))
                start = time.perf_counter()
                run_batch(task, agents, runs=100, episodes=episodes, seed=0)
                best[size] = min(best[size], (time.perf_counter() - start) / (len(agents) * 100 * episodes * 2 * task.grid))
    finally:
        engine.PASS_TABLE_BYTES = default
    print(f"passes: the paper's 7 learners, 15x15, 100 runs x {episodes} episodes in one call, best of {repeats}; "
          f"the default PASS_TABLE_BYTES gives {engine.runs_per_pass(task, len(agents))} runs a pass")
    for size in sizes:
        print(f"  {size:>3} runs a pass  {best[size] * 1e6:.3f} us per agent-step")


def _filters(repeats: int, runs: int = 100, episodes: int = 300) -> None:
    import dataclasses

    from pipeline.clear import CLEARConfig
    from pipeline.engine import AgentSpec, run_batch
    from pipeline.task import ReachTask

    try:
        from pipeline.filters import FILTERS
        names = list(FILTERS)
    except ImportError:  # a pipeline from before the filters: its one rule is the paper's
        names = ["clear"]
    task = ReachTask(grid=15, distractor=(0, 0))
    specs = {name: AgentSpec("clear", clear=CLEARConfig(filter=name) if "filter" in {f.name for f in dataclasses.fields(
        CLEARConfig)} else CLEARConfig()) for name in names}
    from pipeline.teacher import static_p_star

    # the default sweep's batch: the paper's seven learners, CLEAR with its default filter
    paper = [AgentSpec("q"), AgentSpec("clear")] + [AgentSpec("ps", C=c) for c in (0.1, 0.25, 0.75, 0.9, static_p_star(task))]
    batches = {**{name: [spec] for name, spec in specs.items()}, "paper's 7": paper}
    run_batch(task, [specs[names[0]]], runs=1, episodes=1, seed=0)  # compile or load the kernel first
    best = {name: float("inf") for name in batches}
    for _ in range(repeats):  # the filters in turn, so that each sees the same machine
        for name, agents in batches.items():
            start = time.process_time()  # CPU time: one thread, and steadier than wall on a shared machine
            run_batch(task, agents, runs=runs, episodes=episodes, seed=0)
            best[name] = min(best[name], (time.process_time() - start) / (len(agents) * runs * episodes * 2 * task.grid))
    print(f"filters: one CLEAR learner, 15x15, {runs} runs x {episodes} episodes in one call, compiled kernel, "
          f"best of {repeats}, CPU time")
    for name in batches:
        print(f"  {name:<12} {best[name] * 1e9:.0f} ns CPU per agent-step ({best[name] / best[names[0]]:.2f}x {names[0]})")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=("all", "sweep", "ratio", "big", "passes", "filters"), default="all")
    parser.add_argument("--jobs", type=int, default=2, help="worker processes for the sweeps (default 2)")
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--episodes", type=int, default=750, help="episodes of the full sweep (default 750)")
    parser.add_argument("--big-episodes", type=int, default=10, help="episodes of the 50x50 sweep (default 10)")
    parser.add_argument("--ratio-episodes", type=int, default=750, help="episodes of the speed-ratio runs (default 750)")
    parser.add_argument("--repeats", type=int, default=3, help="the ratio's timings are the best of this many (default 3)")
    args = parser.parse_args(argv)
    if args.part == "all":
        # a fresh process per measurement, so each peak RSS is its own
        for part in ("sweep", "ratio", "big"):
            forwarded = [f"--jobs={args.jobs}", f"--runs={args.runs}", f"--episodes={args.episodes}",
                         f"--big-episodes={args.big_episodes}", f"--ratio-episodes={args.ratio_episodes}",
                         f"--repeats={args.repeats}"]
            subprocess.run([sys.executable, __file__, f"--part={part}", *forwarded], check=True)
        return 0
    if args.part == "sweep":
        _sweep(15, args.runs, args.episodes, args.jobs, "full sweep")
    elif args.part == "ratio":
        _ratio(args.ratio_episodes, args.runs, args.repeats)
    elif args.part == "filters":
        _filters(args.repeats)
    elif args.part == "passes":
        _passes(args.repeats)
    else:
        _sweep(50, args.runs, args.big_episodes, args.jobs, "50x50 sweep")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
