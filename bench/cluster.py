"""The sweep on a Dask or Ray cluster of 1 against 2 worker processes (issue 23, item 7). Prints figures; asserts nothing.

    .venv/bin/python bench/cluster.py                      # the full default sweep on Dask, 1 then 2 workers
    .venv/bin/python bench/cluster.py --runs 20 --episodes 300
    .venv/bin/python bench/cluster.py --backend ray --runs 20 --episodes 300

Each measurement starts its own cluster (pipeline.cluster.dask_cluster: a `dask scheduler`
and N `dask worker` processes of one thread each; pipeline.cluster.ray_cluster: a `ray start
--head` with no CPUs and N worker nodes of one CPU each, so one Ray worker process each) on
this machine and times pipeline.experiment.run_sweep on it, from the first chunk sent to
the last result received (the cluster's start-up is timed apart). Workers import the
engine and load the compiled kernel on their first chunk, so that is inside the sweep's
time, as it is for a cluster started by hand.
"""

from __future__ import annotations

import argparse
import time


def main(argv: list[str] | None = None) -> int:
    import os

    from pipeline.cluster import dask_cluster, ray_cluster
    from pipeline.experiment import SweepConfig, run_sweep
    from pipeline.placements import paper_placements

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--episodes", type=int, default=750)
    parser.add_argument("--workers", default="1,2", help="comma list of worker-process counts (default 1,2)")
    parser.add_argument("--backend", choices=("dask", "ray"), default="dask", help="the cluster (default dask)")
    args = parser.parse_args(argv)
    config = SweepConfig(runs=args.runs, episodes=args.episodes, placements=paper_placements(15))
    steps = len(config.placements) * len(config.algorithms) * args.runs * args.episodes * 2 * config.grid
    print(f"{args.backend} sweep: {len(config.placements)} placements x {len(config.algorithms)} algorithms x {args.runs} runs x "
          f"{args.episodes} episodes on 15x15 ({steps:,} agent-steps)")
    for workers in (int(w) for w in args.workers.split(",")):
        start = time.perf_counter()
        with (dask_cluster if args.backend == "dask" else ray_cluster)(workers=workers) as address:
            started = time.perf_counter() - start
            start = time.perf_counter()
            if args.backend == "dask":
                run_sweep(config, backend="dask", scheduler=address)
            else:
                os.environ["RAY_ADDRESS"] = address
                run_sweep(config, backend="ray")
            wall = time.perf_counter() - start
        print(f"  {workers} worker process{'es' if workers > 1 else ''}: sweep {wall:.1f} s wall "
              f"({steps / wall / 1e6:.2f} M agent-steps/s); cluster start {started:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
