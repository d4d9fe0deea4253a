"""Benchmark: the quality flags and Krippendorff's alpha of a study's crowd (pipeline/quality.py).

    .venv/bin/python bench/quality.py [--participants 100 1000 10000 100000] [--resamples 1000] [--seed 0]

For each crowd size a synthetic crowd of the paper's study is drawn in memory (every
participant labels all 15 shown actions with seeded random answers and response times),
and the two computations the dashboard and the export run are timed:

1. quality_flags: every flag of every participant (speeding, straightlining, catch,
   comprehension, time on task, leave-one-out majority agreement);
2. krippendorff_alpha: nominal alpha over the 12 analysed actions with a bootstrap CI of
   ``--resamples`` resamples of participants (the dashboard caches it until labels change).
"""

from __future__ import annotations

import argparse
import time

import numpy as np


from pipeline.quality import (
    ROLE_CODES, QualityTable, krippendorff_alpha, quality_flags, reliability_matrix,
)
from pipeline.study import load_study


def crowd_table(n: int, seed: int) -> QualityTable:
    """Every participant answers every shown action of the paper's study (seeded)."""
    study = load_study()
    shown = study.shown_actions()
    rng = np.random.default_rng(seed)
    n_actions = len(shown)
    return QualityTable(
        participant=np.repeat(np.arange(n), n_actions), action=np.tile(np.arange(n_actions), n),
        label=rng.choice([-1, 1], size=n * n_actions), response_ms=rng.lognormal(6.7, 0.6, n * n_actions),
        action_role=np.array([ROLE_CODES[a.role] for a in shown]),
        action_expected=np.array([1 if a.told_good else -1 for a in shown]),
        comprehension_attempts=rng.integers(1, 3, n), comprehension_passed=np.ones(n, dtype=bool),
        time_on_task_s=rng.uniform(90, 400, n))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--participants", type=int, nargs="+", default=[100, 1000, 10000, 100000])
    parser.add_argument("--resamples", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rules = load_study().checks.quality
    analysed = [i for i, a in enumerate(load_study().shown_actions()) if a.role == "main"]
    for n in args.participants:
        table = crowd_table(n, args.seed)
        t0 = time.perf_counter()
        report = quality_flags(table, rules)
        t1 = time.perf_counter()
        main_rows = np.isin(table.action, analysed)
        remap = {a: j for j, a in enumerate(analysed)}
        matrix = reliability_matrix(table.participant[main_rows], np.array([remap[a] for a in table.action[main_rows]]),
                                    table.label[main_rows], n, len(analysed))
        t2 = time.perf_counter()
        agreement = krippendorff_alpha(matrix, seed=args.seed, n_resamples=args.resamples)
        t3 = time.perf_counter()
        print(f"{n:>7} participants ({len(table.label):,} labels): flags {1000 * (t1 - t0):8.1f} ms "
              f"({int(report.excluded.sum())} excluded); alpha {agreement.alpha:+.4f} with {args.resamples} "
              f"resamples {t3 - t2:7.2f} s (matrix {1000 * (t2 - t1):.1f} ms)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
