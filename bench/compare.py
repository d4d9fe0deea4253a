"""Compare-mode speed and selection: the answer round trip at N concurrent comparers, and active
against random pair selection at equal numbers of answers.

Speed (default): one server process (`clear-study serve`, SQLite in a temp DATA_DIR, the example
compare study with placeholder clips and move atlas) on loopback. N synthetic comparers
(app/crowd_client.py's take_compare_session on a KeepAliveClient each: one connection, as a
browser tab) each start a session, pass the comprehension check and answer every pair,
waiting until both clips have played (the pair's watch_ms, 2.4 s here) as the page does. The
answer's latency is measured at the client on loopback (an upper bound of the server's time);
"steady" is while all N sessions are active. The server and the figures are bench/live_crowd.py's, as bench/teach.py's.

Selection (``--selection``): no server. For each synthetic comparer (pipeline.compare_crowd),
a crowd answers pairs chosen actively and at random (pipeline.compare_crowd.simulate_selection,
the server's loop without a server) up to each number of answers; the reward fitted to them is
scored by the share of the pool's pairs of different true return it orders as the true reward
does, and whether its best cell is the true goal's, averaged over ``--seeds`` seeds.

    .venv/bin/python -m bench.compare                     # 200 comparers
    .venv/bin/python -m bench.compare --concurrency 50
    .venv/bin/python -m bench.compare --selection         # active vs random
    .venv/bin/python -m bench.compare --seams             # how the clips' moves join (renders the atlas)

Seams (``--seams``): renders the example study's move atlas (MuJoCo, ``--size``, cached under
``--media``), decodes every cell's WebM with the bundled ffmpeg and, for every clip of the pool
and the catch pairs, measures each join as the page plays it: the mean absolute difference
(0-255) between a move's last decoded frame and the next move's first, beside the mean
difference between consecutive frames inside a move (what motion looks like). The atlas's own
``render.json`` measures the same joins on the frames before encoding (#14's measurement).
"""

from __future__ import annotations

import argparse
import asyncio
import random
import time
from pathlib import Path

import numpy as np

from app.crowd_client import KeepAliveClient, SessionRun, take_compare_session
from bench.live_crowd import percentiles, print_answers, serve_crowd, server_line
from pipeline.study import load_study

COMPARE_TOML = Path(__file__).resolve().parents[1] / "pipeline" / "studies" / "paper-compare.toml"


async def crowd(url: str, n: int, seed: int, arrival: float) -> tuple[list, list, list, list]:
    """``n`` comparers, each arriving at a seeded uniform time in [0, arrival) s (a crowd arrives over time,
    as app.crowd_client.run_crowd's arrival_s argues); (answer latencies s, their ack times, trial
    latencies s, session ends)."""

    async def one(i: int) -> SessionRun:
        rng = random.Random(seed * 100_003 + i)
        await asyncio.sleep(rng.uniform(0.0, arrival))
        async with KeepAliveClient(url, timeout_s=120.0) as client:
            run = await take_compare_session(client, f"BENCH{i}", index=i, comprehension=1,
                                             answer=lambda pair: (rng.choice(("left", "right", "equal")), 1500))
        run.finished_at = time.time()
        if run.errors or not run.completed:
            raise RuntimeError(f"comparer {i}: {run.errors[:1] or 'did not complete'}")
        return run

    runs = await asyncio.gather(*(one(i) for i in range(n)))
    latencies = [ms / 1000 for r in runs for ms in r.latencies_ms["answer"]]
    times = [t for r in runs for t in r.label_acks_at]
    trials = [ms / 1000 for r in runs for ms in r.latencies_ms["trial"]]
    return latencies, times, trials, [r.finished_at for r in runs]


def speed(concurrency: int, seed: int, arrival: float) -> None:
    run = serve_crowd(COMPARE_TOML, "bench-compare-", lambda url: crowd(url, concurrency, seed, arrival))
    latencies, times, trials, ends = run.outcome
    n = len(latencies)
    print(f"compare bench: {concurrency} comparers x {n // concurrency} pairs, arriving over {arrival} s, one server "
          "process, SQLite")
    print_answers(run, latencies, times, ends, concurrency, label="answer, ")
    print(f"  next pair (chosen and stored): {percentiles(trials)}")
    print(server_line(run, n, "pair (trial + answer)"))


def selection(seeds: int, sizes: tuple[int, ...]) -> None:
    from pipeline.compare import plan_for
    from pipeline.compare_crowd import COMPARERS, reward_scores, simulate_selection

    study = load_study(COMPARE_TOML)
    assert study.compare is not None  # a compare-mode study has its settings
    plans = {name: plan_for(study.model_copy(update={"compare": study.compare.model_copy(update={"selection": name})}))
             for name in ("active", "random")}
    print(f"selection bench: reward fitted to n main answers of 20 synthetic comparers, mean over {seeds} seeds; "
          "pair accuracy = share of the pool's pairs ordered as the true reward orders them; goal best = share of "
          "seeds whose learned best cell is the goal")
    print("| comparer | n | active: pair accuracy | random: pair accuracy | active: goal best | random: goal best |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, cls in COMPARERS.items():
        for n in sizes:
            scores = {}
            for how, plan in plans.items():
                runs = [reward_scores(plan, simulate_selection(plan, cls, n, seed)) for seed in range(seeds)]
                scores[how] = (np.mean([r["pair_accuracy"] for r in runs]), np.mean([r["goal_best"] for r in runs]))
            print(f"| {name} | {n} | {scores['active'][0]:.3f} | {scores['random'][0]:.3f} | "
                  f"{scores['active'][1]:.2f} | {scores['random'][1]:.2f} |")


def seams(media: Path, width: int, height: int, fps: int) -> None:
    import json

    import imageio_ffmpeg

    from app.rendering.atlas import ensure_atlas
    from pipeline.compare import plan_for

    study = load_study(COMPARE_TOML)
    atlas = ensure_atlas(study, media, width=width, height=height, fps=fps, progress=False)
    plan = plan_for(study)
    videos: dict[tuple[int, int], np.ndarray] = {}

    def frames(cell) -> np.ndarray:
        cell = (int(cell[0]), int(cell[1]))
        if cell not in videos:
            reader = imageio_ffmpeg.read_frames(str(atlas.directory / atlas.segment(cell, 0)["webm"]))
            w, h = next(reader)["size"]
            videos[cell] = np.stack([np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in reader]).astype(np.int16)
        return videos[cell]

    clips = [*plan.fixed, *plan.learner_clips([]), *(c for pair in plan.catch for c in pair)]
    joins, inside = [], []
    for clip in clips:
        cells = clip.cells(plan.task)
        for i, (a, here) in enumerate(zip(clip.actions, cells)):
            segment = atlas.segment(here, a)
            first, last = round(segment["start"] * fps), round(segment["end"] * fps) - 1
            video = frames(here)
            inside.extend(float(np.abs(video[k + 1] - video[k]).mean()) for k in range(first, last))
            if i + 1 < len(clip.actions):
                following = atlas.segment(cells[i + 1], clip.actions[i + 1])
                start = frames(cells[i + 1])[round(following["start"] * fps)]
                joins.append(float(np.abs(video[last] - start).mean()))
    recorded = json.loads((atlas.directory / "render.json").read_text())["seams"]
    print(f"seams: {len(clips)} clips, {len(joins)} joins between moves, atlas {width}x{height} at {fps} fps")
    print(f"  a join, decoded (0-255): max {max(joins):.3f}, mean {np.mean(joins):.3f}")
    print(f"  consecutive frames inside a move: mean {np.mean(inside):.3f}, max {max(inside):.3f}")
    print(f"  the atlas's render.json (every move, before encoding): max {recorded['mean_abs_difference_max']}, "
          f"mean {recorded['mean_abs_difference_mean']} over {recorded['moves']} moves")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--concurrency", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--arrival", type=float, default=10.0, help="comparers arrive over this many s (default 10)")
    parser.add_argument("--selection", action="store_true", help="only active against random selection (no server)")
    parser.add_argument("--seeds", type=int, default=10, help="with --selection: seeds per cell (default 10)")
    parser.add_argument("--sizes", default="20,40,80", help="with --selection: numbers of answers (default 20,40,80)")
    parser.add_argument("--seams", action="store_true", help="only how the clips' moves join (renders the atlas)")
    parser.add_argument("--media", default="data/media", help="with --seams: the media directory (default data/media)")
    parser.add_argument("--size", default="320x240", help="with --seams: the atlas's WxH (default 320x240)")
    args = parser.parse_args()
    wall0 = time.perf_counter()
    if args.seams:
        width, height = (int(v) for v in args.size.split("x"))
        seams(Path(args.media), width, height, 10)
    elif args.selection:
        selection(args.seeds, tuple(int(v) for v in args.sizes.split(",")))
    else:
        speed(args.concurrency, args.seed, args.arrival)
    print(f"  whole command: {time.perf_counter() - wall0:.1f} s wall")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
