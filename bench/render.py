"""Cold render time of the paper study's four clips at the default size, and how readable they are.

Usage: .venv/bin/python bench/render.py [--width 640 --height 480 --fps 30 --repeat 1] [--framing | --search]

Each repeat renders into a fresh temporary media directory (nothing cached) and
prints the wall time, the frames rendered and frames per second, including the
one-off GL backend probe, scene compilation and MP4 + WebM encoding.

``--framing`` instead reads every frame of every clip (at ``--fps``) with
app.rendering.framing and prints the worst case of each figure of issue #13: the
grid's share of the frame, the share of the grid the robot hides, the smallest cube,
whether the gripper's cell was always in view, the smallest per-move shift of the
gripper (share of the frame's width), the smallest grey-level gap of the cubes, how
much of the arm shows and how light its forearm, wrist and gripper are, all outside the overview inset; then the most the inset covers of
the grid, the cubes and the markers, the smallest part of the robot in the inset (share
of the inset's pixels) and the smallest shift of the gripper in the inset over a clip.

``--search`` explores cameras (at 320x240 by default): for each heading, elevation,
lens and lookat (the grid's centre, or moved toward the robot), the distance at which
the grid covers 45.5 % of the frame, then every frame of every clip at 5 fps read as
in ``--framing``. It prints, per camera, whether issue #13's rules hold (grid in the
frame, both cubes >= 0.5 % of the frame, gripper's cell in view, shift >= 8 %, robot
hiding <= 12 % of the grid) and the share of frames in which each part of the arm
shows with >= 0.4 % of the frame's pixels. This is how the default camera was chosen.
The search measures the clips' camera alone: its scene has no inset.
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
    parser.add_argument("--framing", action="store_true", help="measure the framing instead of timing a render")
    parser.add_argument("--search", action="store_true", help="explore cameras at 320x240 (see above)")
    args = parser.parse_args()
    if args.framing:
        return framing(args.width, args.height, args.fps)
    if args.search:
        return search()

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


def framing(width: int, height: int, fps: int) -> None:
    import numpy as np

    from app.rendering import scene as sc
    from app.rendering.framing import FrameReader
    from app.rendering.gl import configure_gl
    from pipeline.study import load_study

    configure_gl()
    study = load_study()
    timing = sc.ClipTiming.for_fps(fps)
    start = time.perf_counter()
    scene = sc.FetchGridScene(study, width, height)
    reader = FrameReader(scene)
    hidden, robot, cube, grey, shift, frames, cell_always = 0.0, [], [], [], [], 0, True
    arm = {part: [] for part in ("forearm", "wrist", "gripper")}
    covered, inset_part, inset_shift, arm_grey = 0, 1.0, [], []
    inset_px = scene.inset.width * scene.inset.height
    try:
        for path in study.paths:
            ends = []
            for i, (frame, _) in enumerate(scene.play(path.cells, timing)):
                r = reader.read(frame)
                if i == 0:
                    inset_first = r.inset_gripper_px
                covered = max(covered, *r.under_inset.values())
                inset_part = min(inset_part, min(r.inset_parts.values()) / inset_px)
                frames += 1
                hidden = max(hidden, r.grid_hidden_fraction)
                robot.append(r.robot_fraction)
                cube.append(min(r.object_pixels.values()) / (width * height))
                grey.append(abs(r.object_grey["goal"] - r.object_grey["distractor"]))
                arm_grey.append(r.arm_grey)
                cell_always &= r.gripper_cell_visible
                for part, shares in arm.items():
                    shares.append(r.arm_pixels[part] / (width * height))
                if i == 0 or (i - timing.start_frames + 1) % timing.action_frames == 0 and i >= timing.start_frames:
                    ends.append(r.gripper_px)
            inset_shift.append(np.linalg.norm(np.subtract(r.inset_gripper_px, inset_first)) / scene.inset.width)
            ends = np.array(ends[: len(path.cells)])
            shift.extend(np.linalg.norm(np.diff(ends, axis=0), axis=1) / width)
    finally:
        scene.close()
    print(
        f"framing of {study.id} at {width}x{height}, {frames} frames at {fps} fps "
        f"in {time.perf_counter() - start:.1f} s: grid {r.grid_fraction:.1%} of the frame; robot hides at most "
        f"{hidden:.1%} of the grid; robot {min(robot):.1%}-{max(robot):.1%} of the frame; smallest cube "
        f"{min(cube):.2%}; gripper's cell always in view: {cell_always}; smallest move shift {min(shift):.1%} "
        f"of the width; smallest red/blue grey gap {min(grey):.0f}/255; smallest wrist {min(arm['wrist']):.2%} "
        f"and gripper {min(arm['gripper']):.2%} of the frame; forearm on >= 0.4 % of the frame in "
        f"{np.mean(np.array(arm['forearm']) >= 0.004):.0%} of the frames; forearm, wrist and gripper "
        f"{np.mean(arm_grey):.0f}/255 grey on average (>= {min(arm_grey):.0f} in every frame); the inset ({scene.inset.width}x"
        f"{scene.inset.height} in {scene.inset.box}) covers at most {covered} px of the grid, cubes and markers, "
        f"shows each part of the robot on >= {inset_part:.1%} of its pixels, and its gripper moves >= "
        f"{min(inset_shift):.1%} of its width over a clip"
    )


#: The cameras --search tries: headings (180 faces the robot from beyond the table, 0 looks
#: over its shoulder, 90/270 from its sides), elevations, vertical lenses, and how far the
#: lookat moves from the grid's centre toward the robot (m).
SEARCH_AZIMUTHS = (0.0, 90.0, 135.0, 165.0, 180.0, 195.0, 225.0, 270.0)
SEARCH_ELEVATIONS = (-45.0, -52.0, -56.0, -59.0, -66.0, -80.0)
SEARCH_FOVY = (10.0, 30.0)
SEARCH_SHIFTS = (0.0, 0.065)
SEARCH_GRID_FRACTION = 0.455


def search(width: int = 320, height: int = 240) -> None:
    import itertools

    import mujoco
    import numpy as np

    from app.rendering import geometry
    from app.rendering import scene as sc
    from app.rendering.framing import ARM_PARTS, FrameReader, polygon_area
    from app.rendering.geometry import grid_corners
    from app.rendering.gl import configure_gl
    from pipeline.study import StudyCamera, StudyInset, load_study

    configure_gl()
    study = load_study()
    study = study.model_copy(update={"camera": study.camera.model_copy(update={"inset": StudyInset(enabled=False)})})
    start = time.perf_counter()
    scene = sc.FetchGridScene(study, width, height)
    timing = sc.ClipTiming(fps=5, start_frames=1, action_frames=3, end_frames=1)
    # the arm's state in every frame of every clip, replayed under each camera
    states, ends = [], []
    for path in study.paths:
        for _ in scene.play(path.cells, timing):
            states.append((scene.data.qpos.copy(), scene.data.qvel.copy(), scene.data.mocap_pos.copy()))
        ends.append(np.array([[*geometry.cell_centre(c, study.grid_size), scene.hover_z] for c in path.cells]))
    corners = grid_corners(study.grid_size)

    def grid_share(camera: StudyCamera) -> tuple[float, bool]:
        scene.set_camera(camera)
        px = scene.project(corners)
        return polygon_area(px) / (width * height), bool(np.all((px >= 0) & (px <= [width, height])))

    tried = feasible = 0
    print(f"camera search over {len(states)} frames of {study.id} at {width}x{height}")
    try:
        for az, el, fovy, shift in itertools.product(SEARCH_AZIMUTHS, SEARCH_ELEVATIONS, SEARCH_FOVY, SEARCH_SHIFTS):
            tried += 1
            lookat = (geometry.GRID_CENTRE_XY[0] - shift, geometry.GRID_CENTRE_XY[1], geometry.TABLE_TOP_Z)
            camera = StudyCamera(lookat=lookat, azimuth_deg=az, elevation_deg=el, fovy_deg=fovy)
            near, far = 0.2, 8.0  # the grid's share falls as the camera moves away
            while far - near > 0.002:
                mid = (near + far) / 2
                larger = grid_share(camera.model_copy(update={"distance_m": mid}))[0] > SEARCH_GRID_FRACTION
                near, far = (mid, far) if larger else (near, mid)
            camera = camera.model_copy(update={"distance_m": round(near, 3)})
            share, inside = grid_share(camera)
            label = f"az {az:5.1f} el {el:5.1f} fovy {fovy:4.1f} lookat -{shift:.3f} d {camera.distance_m:.2f}"
            if not inside:
                print(f"{label}: the grid cannot cover {SEARCH_GRID_FRACTION:.1%} inside the frame")
                continue
            reader = FrameReader(scene)
            shown = {part: 0 for part in ARM_PARTS}
            cube, hidden, cell = 1.0, 0.0, True
            for qpos, qvel, mocap in states:
                scene.data.qpos[:], scene.data.qvel[:], scene.data.mocap_pos[:] = qpos, qvel, mocap
                mujoco.mj_forward(scene.model, scene.data)
                r = reader.read(scene.render())
                for part, n in r.arm_pixels.items():
                    shown[part] += n >= 0.004 * width * height
                cube = min(cube, min(r.object_pixels.values()) / (width * height))
                hidden, cell = max(hidden, r.grid_hidden_fraction), cell and r.gripper_cell_visible
            shift_px = min(float(np.linalg.norm(np.diff(scene.project(e), axis=0), axis=1).min()) for e in ends)
            ok = cube >= 0.005 and cell and shift_px / width >= 0.08 and hidden <= 0.12
            feasible += ok
            print(f"{label}: rules {'hold' if ok else 'fail'} (grid {share:.1%}, cube {cube:.2%}, cell {cell}, "
                  f"shift {shift_px / width:.1%}, hides {hidden:.1%}); arm parts shown in "
                  + ", ".join(f"{part} {k / len(states):.0%}" for part, k in shown.items()), flush=True)
    finally:
        scene.close()
    print(f"{feasible} of {tried} cameras meet the rules; {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
