"""Benchmark: replay 10,000 synthetic participants (120,000 labels) through 100 CLEAR classifiers.

    .venv/bin/python bench/replay.py [--classifiers DIR] [--participants 10000] [--seed 0] [--crowd-bootstrap 0]
        [--paper-crowd-bootstrap 100] [--jobs N]

Without --classifiers it first pretrains 100 classifiers at the paper's budget
(100 runs × 750 episodes, seed 0; a few seconds) into a temp directory. The crowd
is drawn in memory from the noise model of pipeline.crowd (accuracy 0.575) and
turned into export rows, so the timed path is the one ``clear-study replay`` runs:

1. select_labels: validate 120,000 export rows and apply the exclusion rules;
2. decisions: predict_proba + CLEAR's filter for every (classifier × label) instance;
3. report: counts, rates, accuracies and bootstrap CIs overall, per action, per cell
   and per participant (10,000 groups), the baselines (crowd-kit Dawid-Skene and MACE
   fitted once each; ``--crowd-bootstrap`` resamples of them, default 0 here) and the
   corrections.

Then, separately, a replay at the paper's size: 10 participants with the CLI's default
participant bootstrap (:data:`pipeline.baselines.CROWD_RESAMPLES` refits of each
crowd-kit method), the part of a ``clear-study replay`` that grows with it. It runs
twice: with ``jobs=1`` (every refit in this process, so its CPU time is all of it) and
with ``--jobs`` worker processes (default: the cores, as the CLI), whose CPU time is
the parent's only (the workers' shows in ``/usr/bin/time``'s total). Both must give
the same report.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np


from pipeline.baselines import CROWD_KIT_FAILURES, CROWD_RESAMPLES, crowd_kit_answers, default_jobs, vote_table
from pipeline.crowd import crowd_export_rows, draw_crowd
from pipeline.pretrain import PretrainConfig, load_classifiers, pretrain, write_pretrained
from pipeline.replay.decisions import replay_decisions
from pipeline.replay.inputs import select_labels
from pipeline.replay.report import replay_report
from pipeline.study import load_study


class Lap(tuple):
    """(wall seconds, process CPU seconds)."""

    def __new__(cls, wall: float, cpu: float):
        return super().__new__(cls, (wall, cpu))

    wall = property(lambda self: self[0])
    cpu = property(lambda self: self[1])

    def __str__(self) -> str:
        return f"{self.wall:.2f} s ({self.cpu:.2f} s CPU)"


class Clock:
    def __init__(self) -> None:
        self.wall, self.cpu = time.perf_counter(), time.process_time()

    def lap(self) -> Lap:
        return Lap(time.perf_counter() - self.wall, time.process_time() - self.cpu)


def crowd_rows(study, participants: int, seed: int) -> list[dict]:
    """Label-export rows (contract B) of a synthetic crowd, one per participant × labelled action."""
    return crowd_export_rows(study, draw_crowd(study, participants, 0.575, seed))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--classifiers", help="a clear-study pretrain directory (default: pretrain 100 x 750 now)")
    parser.add_argument("--participants", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--crowd-bootstrap", type=int, default=0, help="crowd-kit resamples in the big report (default 0)")
    parser.add_argument("--paper-crowd-bootstrap", type=int, default=CROWD_RESAMPLES,
                        help=f"crowd-kit resamples in the paper-sized report (default {CROWD_RESAMPLES}, the CLI's)")
    parser.add_argument("--jobs", type=int, default=default_jobs(),
                        help=f"worker processes for the paper-sized report's refits (default {default_jobs()}, the CLI's)")
    args = parser.parse_args()
    study = load_study()

    with tempfile.TemporaryDirectory() as tmp:
        directory = args.classifiers
        if directory is None:
            started = time.perf_counter()
            write_pretrained(pretrain(study, PretrainConfig(runs=100, episodes=750, seed=args.seed, ps_C=())), study, tmp)
            print(f"pretrained 100 classifiers (100 runs x 750 episodes, seed {args.seed}) in {time.perf_counter() - started:.1f} s")
            directory = tmp
        loaded = load_classifiers(directory)
        R = loaded.classifiers.class_count_.shape[0]
        rows = crowd_rows(study, args.participants, args.seed)
        n = len(rows)

        clock = Clock()
        labels = select_labels(rows, study)
        t_select = clock.lap()

        actions = study.labelled_actions()
        states = np.array([a.state for a in actions])[labels.action_index]
        action_ids = np.array([a.action for a in actions])[labels.action_index]
        clock = Clock()
        codes, _ = replay_decisions(loaded.classifiers, states, action_ids, labels.delta, loaded.grid, loaded.features)
        t_decide = clock.lap()
        assert codes.shape == (R, n)

        clock = Clock()
        report = replay_report(loaded.classifiers, labels, study, loaded.grid, loaded.features, seed=0,
                               crowd_resamples=args.crowd_bootstrap)
        t_report = clock.lap()

        # the crowd-kit part of that report, fitted again alone to attribute its time
        votes = vote_table(labels.participant, labels.action_index, labels.delta, len(labels.participants), len(actions))
        tasks = [f"{a.clip}.{a.step}" for a in actions]
        crowd_laps = {}
        for method in ("dawid_skene", "mace"):
            clock = Clock()
            try:
                crowd_kit_answers(method, votes, tasks, labels.participants, seed=0)
                outcome = "fitted"
            except CROWD_KIT_FAILURES as e:
                outcome = f"failed: {type(e).__name__}: {e}"
            crowd_laps[method] = (clock.lap(), outcome)

        small = select_labels(crowd_rows(study, 10, args.seed), study)
        clock = Clock()
        paper_size = replay_report(loaded.classifiers, small, study, loaded.grid, loaded.features, seed=0,
                                   crowd_resamples=args.paper_crowd_bootstrap)
        t_small = clock.lap()
        clock = Clock()
        parallel = replay_report(loaded.classifiers, small, study, loaded.grid, loaded.features, seed=0,
                                 crowd_resamples=args.paper_crowd_bootstrap, jobs=args.jobs)
        t_parallel = clock.lap()
        assert parallel == paper_size, "the paper-sized report depends on --jobs"

    instances = n * R
    print(f"{args.participants} participants, {n} labels x {R} classifiers = {instances:,} instances")
    print("times: wall s (process CPU s; the machine may be shared)")
    print(f"select_labels (validate {n} export rows): {t_select}")
    print(f"decisions (predict_proba + clear_filter, all instances): {t_decide} = {instances / t_decide.wall:,.0f} labels x classifiers / s")
    print(f"full report (counts + bootstrap CIs + baselines with {args.crowd_bootstrap} crowd-kit resamples, "
          f"{args.participants} participants): {t_report}")
    total = Lap(t_select.wall + t_decide.wall + t_report.wall, t_select.cpu + t_decide.cpu + t_report.cpu)
    print(f"total replay: {total} = {instances / total.wall:,.0f} labels x classifiers / s")
    print(f"accuracy before {report['accuracy_before']:.4f}, after {report['accuracy_after']:.4f}, discarded {report['rates']['discard']:.4f}")
    for method, (lap, outcome) in crowd_laps.items():
        print(f"  of which crowd-kit {method} once on {n} labels: {lap} ({outcome})")
    print(f"paper-sized replay (10 participants, 120 labels, {args.paper_crowd_bootstrap} crowd-kit resamples each of "
          f"Dawid-Skene and MACE), jobs 1: {t_small}")
    print(f"  the same with jobs {args.jobs}: {t_parallel} (CPU of this process only; same report)")
    print("baselines at that size: " + ", ".join(
        f"{name} {100 * b['accuracy']:.1f}%" if b["accuracy"] is not None else f"{name} n/a"
        for name, b in paper_size["baselines"].items()))
    print("baselines at 10,000 participants: " + ", ".join(
        f"{name} {100 * b['accuracy']:.1f}%" if b["accuracy"] is not None else f"{name} n/a ({b.get('error')})"
        for name, b in report["baselines"].items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
