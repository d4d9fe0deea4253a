"""``clear-study render``: render a study's clips offscreen (MuJoCo) into the media directory."""

from __future__ import annotations

import argparse

HELP = "Render the study's videos offscreen with MuJoCo (MP4, WebM, posters); cached, so a second run is instant."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--study", default=None, help="study TOML file (default STUDY_FILE or the paper's study)")
    parser.add_argument("--out", default=None, help="media directory (default MEDIA_DIR, i.e. DATA_DIR/media)")
    parser.add_argument("--width", type=int, default=None, help="video width in pixels (default VIDEO_WIDTH, 640)")
    parser.add_argument("--height", type=int, default=None, help="video height in pixels (default VIDEO_HEIGHT, 480)")
    parser.add_argument("--fps", type=int, default=None, help="frames per second (default VIDEO_FPS, 30)")
    parser.add_argument("--force", action="store_true", help="render again even if the clips are cached")
    parser.add_argument(
        "--stills", nargs="?", const="", default=None, metavar="DIR",
        help="instead of the videos, write one annotated still per clip, the instructions' still and "
             "stills.md (each still beside the paper's Fig. 5 description) into DIR (default DATA_DIR/stills)",
    )


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from app.core.config import load_settings
    from app.modes import mode_of
    from app.rendering import ensure_rendered
    from pipeline.study import load_study

    settings = load_settings()
    study = load_study(args.study if args.study is not None else settings.STUDY_FILE)
    width = args.width if args.width is not None else settings.VIDEO_WIDTH
    height = args.height if args.height is not None else settings.VIDEO_HEIGHT
    if args.stills is not None:
        from app.rendering.cache import check_size
        from app.rendering.stills import write_stills

        check_size(width, height, 1)
        out = Path(args.stills) if args.stills else Path(settings.DATA_DIR) / "stills"
        written = write_stills(study, out, width=width, height=height)
        print(f"stills: {len(written)} files of {study.id} at {width}x{height} in {out} (open {out / 'stills.md'})")
        return 0
    out = Path(args.out) if args.out is not None else settings.media_dir
    rendered = ensure_rendered(
        study,
        out,
        progress=True,
        width=width,
        height=height,
        fps=args.fps if args.fps is not None else settings.VIDEO_FPS,
        force=args.force,
    )
    m = rendered.manifest
    state = "rendered" if rendered.fresh else "cached"
    print(
        f"{state}: {len(m['clips'])} clips of {m['study_id']} at {m['width']}x{m['height']} {m['fps']} fps "
        f"in {rendered.directory}"
    )
    step = mode_of(study).render  # what the study's mode renders besides the clips (the move atlas)
    if step is not None:
        assets = step.ensure(study, out, progress=True, width=m["width"], height=m["height"], fps=m["fps"],
                             force=args.force)
        state = "rendered" if assets.fresh else "cached"
        print(f"{state}: the {step.name} of {m['study_id']} ({step.summary(assets)}) in {assets.directory}")
    return 0
