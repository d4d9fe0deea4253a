"""Benchmark: the filter benchmark's replay and teach halves at their defaults, timed part by part.

    .venv/bin/python bench/filter_replay.py [--jobs 2] [--crowd-bootstrap 20] [--seeds 30]

Pretrains 100 classifiers under each filter (100 runs x 750 episodes, seed 0) and replays the
paper-sized synthetic crowd through them under the three ground truths, beside the five crowd
baselines, with the label dependence and the reliability diagrams
(:func:`pipeline.filter_bench.replay.replay_part`); then the teach counterfactual of every filter
on paper-teach.toml (:func:`pipeline.filter_bench.teach.teach_section`). Prints the wall time of
each and a few of the figures.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from pipeline.filter_bench.replay import BENCH_CROWD_RESAMPLES, replay_part
from pipeline.filter_bench.teach import SEEDS, teach_png, teach_section
from pipeline.study import default_study_path, load_study


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=2, help="worker processes for the crowd-kit refits (default 2)")
    parser.add_argument("--crowd-bootstrap", type=int, default=BENCH_CROWD_RESAMPLES)
    parser.add_argument("--seeds", type=int, default=SEEDS, help=f"teach counterfactual seeds (default {SEEDS})")
    args = parser.parse_args()
    started = time.perf_counter()
    sections, _ = replay_part(load_study(), jobs=args.jobs, crowd_resamples=args.crowd_bootstrap)
    replay_s = time.perf_counter() - started
    started = time.perf_counter()
    teach = teach_section(load_study(Path(default_study_path()).with_name("paper-teach.toml")), seeds=args.seeds)
    teach_png(teach)
    teach_s = time.perf_counter() - started
    print(f"replay part (pretrain x {len(sections['replay']['filters'])} filters, 3 ground truths, "
          f"{args.crowd_bootstrap} crowd-kit refits, label dependence, reliability): {replay_s:.1f} s wall")
    print(f"teach part ({len(teach['filters'])} filters x 2 teachers x {args.seeds} seeds): {teach_s:.1f} s wall")
    for name, f in sections["replay"]["ground_truths"]["manhattan"]["filters"].items():
        dependence = sections["label_dependence"]["replay"][name]["share"]
        moved = teach["filters"][name]["inverted_rounds"]["told_accuracy_difference"]["mean"]
        print(f"  {name}: manhattan accuracy after {f['accuracy_after']:.3f}, discarded {f['discard_rate']:.3f}; "
              f"label dependence {dependence:.3f}; teach told-right newcomer - honest {moved:+.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
