"""Cold render time of the paper study's four clips at the default size.

Usage: .venv/bin/python bench/render.py [--width 640 --height 480 --fps 30 --repeat 1]

Each repeat renders into a fresh temporary media directory (nothing cached) and
prints the wall time, the frames rendered and frames per second, including the
one-off GL backend probe, scene compilation and MP4 + WebM encoding.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--fps", type=int, default=30)
    parser.add_argument("--repeat", type=int, default=1)
    args = parser.parse_args()

    from app.rendering import ensure_rendered
    from app.rendering.scene import ClipTiming
    from pipeline.study import load_study

    study = load_study()
    timing = ClipTiming.for_fps(args.fps)
    frames = sum(timing.n_frames(len(p.cells) - 1) for p in study.paths)
    # the stills are held frames; only the first frame and the actions' frames are rendered
    drawn = sum(1 + (len(p.cells) - 1) * timing.action_frames for p in study.paths)
    for r in range(args.repeat):
        with tempfile.TemporaryDirectory() as media:
            start = time.perf_counter()
            rendered = ensure_rendered(
                study, Path(media), progress=False, width=args.width, height=args.height, fps=args.fps
            )
            seconds = time.perf_counter() - start
            assert rendered.fresh
        print(
            f"cold render {r + 1}/{args.repeat}: {len(study.paths)} clips, {frames} frames "
            f"({drawn} drawn) at {args.width}x{args.height} {args.fps} fps in {seconds:.1f} s = "
            f"{frames / seconds:.1f} frames/s encoded, {drawn / seconds:.1f} drawn/s; "
            f"load average {os.getloadavg()[0]:.1f} "
            f"(MUJOCO_GL={os.environ.get('MUJOCO_GL')}, os.cpu_count()={os.cpu_count()})"
        )


if __name__ == "__main__":
    main()
