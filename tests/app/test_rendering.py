"""The renderer: files and manifest of the paper's study at a tiny size, the gripper's
positions, the cache, determinism and the GL backend's error message."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from app.rendering import RENDERER_VERSION, RenderError, ensure_rendered, media_directory
from app.rendering import cache as render_cache
from app.rendering import geometry
from app.rendering import scene as scene_module
from app.rendering.encode import ClipEncoder, ffmpeg_exe
from app.rendering.framing import FrameReader
from app.rendering.geometry import grid_corners
from app.rendering.gl import INSTALL_HINT, choose_backend, configure_gl
from pipeline.study import load_study

WIDTH, HEIGHT, FPS = 160, 120, 10


@pytest.fixture(scope="module")
def study():
    return load_study()


@pytest.fixture(scope="module")
def rendered(study, tmp_path_factory):
    return ensure_rendered(study, tmp_path_factory.mktemp("media"), progress=False, width=WIDTH, height=HEIGHT, fps=FPS)


def _probe(path: Path) -> str:
    """ffmpeg's description of a media file (stderr of ``ffmpeg -i``)."""
    return subprocess.run([ffmpeg_exe(), "-hide_banner", "-i", str(path)], capture_output=True, text=True).stderr


def test_manifest_describes_the_four_clips_of_three_steps_and_the_check_clips(rendered, study):
    m = rendered.manifest
    assert rendered.fresh
    assert json.loads((rendered.directory / "manifest.json").read_text()) == m
    assert (m["study_id"], m["study_digest"], m["renderer_version"]) == (study.id, study.digest(), RENDERER_VERSION)
    assert (m["width"], m["height"], m["fps"]) == (WIDTH, HEIGHT, FPS)
    assert [c["index"] for c in m["clips"]] == list(range(len(study.paths))) == list(range(7))
    assert [c["path"] for c in m["clips"]] == [p.name for p in study.paths]
    assert rendered.directory.name.startswith(f"{study.id}-")
    for clip, path in zip(m["clips"], study.paths):
        n = len(path.cells) - 1  # 3 for the paper's clips, 1 for the practice and catch clips
        assert [s["step"] for s in clip["steps"]] == list(range(n)) and n == (3 if path.role == "main" else 1)
        times = [0.0] + [t for s in clip["steps"] for t in (s["start"], s["end"])] + [clip["duration"]]
        assert times == sorted(times) and times[1] > 0 and times[-2] < times[-1]
        # 0.5 s still, 1 s per action, 0.5 s still, exact in frames at 10 fps
        assert clip["steps"][0] == {"step": 0, "start": 0.5, "end": 1.5}
        assert clip["steps"][-1]["end"] == 0.5 + n and clip["duration"] == 1.0 + n


def test_videos_are_h264_mp4_and_vp9_webm_with_posters(rendered):
    for clip in rendered.manifest["clips"]:
        seconds = clip["duration"]
        mp4, webm, poster = (rendered.directory / clip[k] for k in ("mp4", "webm", "poster"))
        head = mp4.read_bytes()[:64]
        assert head[4:8] == b"ftyp"
        assert head.find(b"moov") > 0, "faststart: the index comes before the media data"
        info = _probe(mp4)
        assert "Video: h264" in info and "avc1" in info and "yuv420p" in info and f"{WIDTH}x{HEIGHT}" in info
        assert f"Duration: 00:00:{seconds:05.2f}" in info
        assert webm.read_bytes()[:4] == bytes.fromhex("1A45DFA3")
        assert "Video: vp9" in _probe(webm)
        assert poster.read_bytes()[:2] == b"\xff\xd8"
        assert iio.imread(poster).shape == (HEIGHT, WIDTH, 3)


def test_gripper_ends_each_action_over_the_next_cell(rendered, study):
    info = json.loads((rendered.directory / "render.json").read_text())
    assert info["versions"]["mujoco"] and info["gl_backend"] in ("egl", "osmesa")
    assert info["inset_camera"]["azimuth_deg"] == study.camera.azimuth_deg + 30, "the inset's fitted camera"
    for clip, path in zip(info["clips"], study.paths):
        assert clip["cells"] == [list(c) for c in path.cells]
        for k, grip in enumerate(clip["gripper_at_step_end_m"]):
            target = geometry.cell_centre(path.cells[k + 1], study.grid_size)
            assert np.linalg.norm(np.array(grip[:2]) - target) < 0.003
        # hovering over the table, lowered onto the object at the end of the paper's paths
        zs = [g[2] for g in clip["gripper_at_step_end_m"]]
        top = geometry.TABLE_TOP_Z + geometry.object_side(study.grid_size)
        assert all(z > top for z in zs)
        if path.role == "main":
            assert zs[-1] < zs[0] - 0.01


FRAMING_SIZE = (320, 240)


@pytest.fixture(scope="module")
def framing(study):
    """Every frame of every clip at 5 fps, read while it is the scene's state:
    ``(reader, {path name: [(FrameReading, grip (3,) m), ...]})``."""
    configure_gl()
    timing = scene_module.ClipTiming(fps=5, start_frames=1, action_frames=3, end_frames=1)
    scene = scene_module.FetchGridScene(study, *FRAMING_SIZE)
    reader = FrameReader(scene)
    try:
        readings = {p.name: [(reader.read(f), g) for f, g in scene.play(p.cells, timing)] for p in study.paths}
        scene.reset(study.start)  # nothing in front of the cubes
        centroid_error = _projection_error(scene, study)
    finally:
        scene.close()
    return reader, readings, timing, centroid_error


def _projection_error(scene, study) -> float:
    """Largest distance (px) between a cube's projected centre and the centroid of its pixels."""
    seg = scene.segmentation()
    worst = 0.0
    for which in ("goal", "distractor"):
        gid = scene.model.geom(f"object_{which}").id
        v, u = np.nonzero((seg[..., 0] == gid) & (seg[..., 1] == 5))  # 5: mjOBJ_GEOM
        side = geometry.object_side(study.grid_size)
        x, y = geometry.cell_centre(study.objects_cell(which), study.grid_size)
        centre = [x, y, geometry.TABLE_TOP_Z + geometry.GRID_THICKNESS_M + side / 2]
        worst = max(worst, float(np.linalg.norm(scene.project(np.array(centre))[0] - [u.mean() + 0.5, v.mean() + 0.5])))
    return worst


def test_projection_matches_the_rendered_pixels(framing):
    assert framing[3] < 2.0


def test_grid_covers_45_percent_of_the_frame_and_stays_inside_it(framing, study):
    reader, readings, _, _ = framing
    width, height = FRAMING_SIZE
    corners = reader.grid_outline_px
    assert np.all((corners >= 0) & (corners <= [width, height])), corners
    for frames in readings.values():
        assert all(r.grid_fraction >= 0.45 for r, _ in frames)


def test_both_cubes_and_the_grippers_cell_are_visible_in_every_frame(framing, study):
    _, readings, _, _ = framing
    frame_px = FRAMING_SIZE[0] * FRAMING_SIZE[1]
    for name, frames in readings.items():
        for k, (r, _grip) in enumerate(frames):
            assert min(r.object_pixels.values()) >= 0.005 * frame_px, (name, k, r.object_pixels)
            assert r.gripper_cell_visible, (name, k, r.gripper_cell)


def test_one_move_shifts_the_gripper_by_8_percent_of_the_width(framing, study):
    reader, readings, timing, _ = framing
    scene_width = FRAMING_SIZE[0]
    for path in study.paths:
        frames = readings[path.name]
        # the start still, then the last frame of each action
        ends = [frames[0]] + [frames[timing.start_frames + (k + 1) * timing.action_frames - 1]
                              for k in range(len(path.cells) - 1)]
        assert [r.gripper_cell for r, _ in ends] == list(path.cells)
        px = np.array([r.gripper_px for r, _ in ends])
        shifts = np.linalg.norm(np.diff(px, axis=0), axis=1) / scene_width
        assert shifts.min() >= 0.08, (path.name, shifts)


def test_the_robot_shows_but_hides_only_cells_behind_the_gripper(framing, study):
    _, readings, _, _ = framing
    starts = {p.name: p.cells[0] for p in study.paths}
    for name, frames in readings.items():
        if starts[name] == study.start:  # the check clips start nearer the cubes, the wrist over a cell
            # at most the fingertips over the far row touch the grid's far edge
            assert frames[0][0].grid_hidden_fraction <= 0.002, "at the start the whole grid is in view"
        for r, _ in frames:
            assert 0.05 <= r.robot_fraction <= 0.25, (name, r.robot_fraction)
            # the wrist above the gripper covers cells on the robot's side of it, never more
            assert r.grid_hidden_fraction <= 0.12, (name, r.grid_hidden_fraction)


#: Pixels (at FRAMING_SIZE, 0.4 % of the frame) from which a part of the arm counts as in view.
ARM_PART_PIXELS = 300


def test_the_arm_reaches_in_recognisably_in_every_frame(framing):
    """The wrist and the gripper show in every frame and the forearm above them in at least
    a third of the frames; the robot takes 10-20 % of the frame. (The upper arm and elbow are
    0.55-0.7 m above the table: no view keeping the grid at 45 % of the frame shows them,
    so the inset shows them, see the inset tests below.)"""
    _, readings, _, _ = framing
    frames = [r for clip in readings.values() for r, _ in clip]
    for r in frames:
        assert min(r.arm_pixels["wrist"], r.arm_pixels["gripper"]) >= ARM_PART_PIXELS, r.arm_pixels
        assert 0.10 <= r.robot_fraction <= 0.20, r.robot_fraction
    forearm = np.mean([r.arm_pixels["forearm"] >= ARM_PART_PIXELS for r in frames])
    assert forearm >= 1 / 3, forearm


def test_the_inset_sits_top_left_and_covers_no_cell_cube_or_marker_in_any_frame(framing, study):
    """The inset's box is 26 % of the width in the top-left corner, and in every frame of every clip
    the grid's outline, both cubes and the markers lie wholly outside it (so do the gripper's cell's
    centre, see the test of the cells above, and the rules measured outside it)."""
    reader, readings, _, _ = framing
    width, height = FRAMING_SIZE
    u0, v0, u1, v1 = reader.scene.inset.box
    assert (u0, v0) == (0, 0) and abs((u1 - u0) / width - 0.26) < 0.01
    assert abs((v1 - v0) / height - (u1 - u0) / width) < 0.03, "the frame's aspect ratio inside its border"
    for name, frames in readings.items():
        for k, (r, _) in enumerate(frames):
            assert r.under_inset == {"grid": 0, "goal": 0, "distractor": 0, "markers": 0}, (name, k, r.under_inset)


#: Pixels (of the inset at FRAMING_SIZE, 79×59: 0.4 % of it) from which a part of the robot counts as in the inset.
INSET_PART_PIXELS = 20


def test_the_inset_shows_the_whole_robot_reaching_in_every_frame(framing, study):
    """Segmentation of the inset's camera: the upper arm, elbow and forearm, wrist, gripper and the
    torso and base show in every frame, and the gripper in the inset moves with the clip's."""
    reader, readings, _, _ = framing
    inset = reader.scene.inset
    for name, frames in readings.items():
        for k, (r, _) in enumerate(frames):
            assert min(r.inset_parts.values()) >= INSET_PART_PIXELS, (name, k, r.inset_parts)
            u, v = r.inset_gripper_px
            assert 0 <= u < inset.width and 0 <= v < inset.height
        moved = np.linalg.norm(np.subtract(frames[-1][0].inset_gripper_px, frames[0][0].inset_gripper_px))
        assert moved >= 0.02 * inset.width, (name, moved)


def test_the_inset_is_drawn_live_into_every_frame_and_the_guide(study):
    """Each frame's inset is the overview of that frame's physics state, bordered; the guide has it
    too, with the cubes ringed and named around it."""
    from app.rendering.inset import BORDER_INNER, BORDER_OUTER
    from app.rendering.stills import INK, OUTLINE, guide_still

    configure_gl()
    width, height = FRAMING_SIZE
    timing = scene_module.ClipTiming(fps=5, start_frames=1, action_frames=3, end_frames=1)
    scene = scene_module.FetchGridScene(study, width, height)
    try:
        inset = scene.inset
        u0, v0, u1, v1 = inset.box
        b = inset.border
        frames = [f for f, _ in scene.play(study.paths[0].cells, timing)]
        overview_at_end = inset.render()
        plain_at_end = scene.render_view()
        assert scene.view == study.camera, "the clips' camera is kept"
        guide = guide_still(scene)
        plain, overview_at_start = scene.render_view(), inset.render()
        n = study.grid_size
        cell_px = max(np.linalg.norm(scene.project(np.array([[*geometry.cell_centre(c, n), 0.4]]))[0]
                                     - scene.project(np.array([[*geometry.cell_centre((0, 0), n), 0.4]]))[0])
                      for c in ((1, 0), (0, 1)))
        cubes = {w: scene.project(np.array([[*geometry.cell_centre(study.objects_cell(w), n),
                                              geometry.TABLE_TOP_Z + geometry.GRID_THICKNESS_M
                                              + geometry.object_side(n) / 2]]))[0] for w in ("goal", "distractor")}
    finally:
        scene.close()
    last = frames[-1]
    assert np.array_equal(last[v0 + 2 * b:v1 - 2 * b, u0 + 2 * b:u1 - 2 * b], overview_at_end)
    assert np.all(last[v0, u0:u1] == BORDER_OUTER) and np.all(last[v0 + b, u0 + b:u1 - b] == BORDER_INNER)
    # outside its box the frame is the clip's view untouched
    outside = np.ones((height, width), dtype=bool)
    outside[v0:v1, u0:u1] = False
    assert np.array_equal(last[outside], plain_at_end[outside])
    assert not np.array_equal(last[v0:v1, u0:u1], plain_at_end[v0:v1, u0:u1])
    assert not np.array_equal(frames[0][v0:v1, u0:u1], last[v0:v1, u0:u1]), "the inset moves with the arm"
    assert np.array_equal(guide[v0 + 2 * b:v1 - 2 * b, u0 + 2 * b:u1 - 2 * b], overview_at_start)
    assert not np.array_equal(guide[v0:v1, u0:u1], plain[v0:v1, u0:u1]), "the guide has the inset"
    assert np.array_equal(guide[-height // 8:, :u1], plain[-height // 8:, :u1]), "nothing drawn on the grid's near rows"
    # each cube is ringed: the ring at 0.75 of a cell around its centre is white or black all round
    for which, (u, v) in cubes.items():
        for angle in np.linspace(0, 2 * np.pi, 12, endpoint=False):
            x, y = u + 0.75 * cell_px * np.cos(angle), v + 0.75 * cell_px * np.sin(angle)
            patch = guide[int(y) - 1:int(y) + 2, int(x) - 1:int(x) + 2].reshape(-1, 3)
            assert any(tuple(p) in (INK, OUTLINE) for p in patch), (which, angle)


def test_the_inset_is_a_study_setting(study):
    from pipeline.study import StudyInset

    configure_gl()
    off = study.model_copy(update={"camera": study.camera.model_copy(update={"inset": StudyInset(enabled=False)})})
    right = study.model_copy(update={"camera": study.camera.model_copy(
        update={"inset": StudyInset(corner="top-right", width_fraction=0.2)})})
    assert len({study.digest(), off.digest(), right.digest()}) == 3
    for variant in (off, right):
        scene = scene_module.FetchGridScene(variant, 64, 48)
        try:
            scene.reset(study.start)
            frame, plain = scene.render(), scene.render_view()
            if variant is off:
                assert scene.inset is None and np.array_equal(frame, plain)
                assert FrameReader(scene).read(frame).under_inset is None
            else:
                assert scene.inset.box == (64 - 13, 0, 64, 11)  # 13 px wide, 9×7 inside a 1 px border
                assert not np.array_equal(frame[:11, -13:], plain[:11, -13:])
                assert np.array_equal(frame[11:], plain[11:]) and np.array_equal(frame[:, :-13], plain[:, :-13])
        finally:
            scene.close()


@pytest.mark.parametrize("corner, fraction, covered", [("bottom-left", 0.26, "the grid"),
                                                       ("top-left", 0.4, "the grid"),
                                                       ("bottom-right", 0.4, "the grid and the goal cube")])
def test_an_inset_that_would_cover_the_grid_or_a_cube_is_refused_in_one_line(study, corner, fraction, covered):
    """The study's inset setting is checked against the clips' camera before anything renders:
    a corner or size whose box meets the grid's face or a cube's box is a RenderError naming
    what it would cover and the settings that fix it; the paper's setting covers nothing."""
    from app.rendering.errors import RenderError
    from app.rendering.inset import covered_by_inset
    from pipeline.study import StudyInset

    configure_gl()
    bad = study.model_copy(update={"camera": study.camera.model_copy(
        update={"inset": StudyInset(corner=corner, width_fraction=fraction)})})
    with pytest.raises(RenderError) as refused:
        scene_module.FetchGridScene(bad, 64, 48)
    message = str(refused.value)
    assert "\n" not in message and f"would cover {covered} with this camera" in message
    assert "[camera.inset]" in message
    scene = scene_module.FetchGridScene(study, 64, 48)
    try:
        assert covered_by_inset(scene, study.camera.inset) == []
    finally:
        scene.close()


def test_the_arm_is_lit_from_the_camera_so_it_reads_as_a_light_arm(framing):
    """The faces of the forearm, wrist and gripper turned toward the camera are lit by the headlight:
    their mean grey is at least 110 of 255 in every frame (96 on average with the light from above)."""
    _, readings, _, _ = framing
    greys = [r.arm_grey for frames in readings.values() for r, _ in frames]
    assert min(greys) >= 110, min(greys)


def test_red_and_blue_differ_in_grey_in_every_frame(framing):
    _, readings, _, _ = framing
    for frames in readings.values():
        for r, _ in frames:
            assert abs(r.object_grey["goal"] - r.object_grey["distractor"]) >= 30, r.object_grey


def test_markers_show_the_start_cell_and_the_cell_under_the_gripper(study):
    configure_gl()
    scene = scene_module.FetchGridScene(study, *FRAMING_SIZE)
    try:
        scene.reset(study.start)
        seg = scene.segmentation()
        n, cell = study.grid_size, geometry.grid_cell_size(study.grid_size)
        z = geometry.TABLE_TOP_Z + geometry.GRID_THICKNESS_M

        def shows(xy):
            u, v = scene.project(np.array([*xy, z]))[0]
            return tuple(seg[int(v), int(u)])

        marker = (-1, 0)  # decoration drawn by the renderer: mjOBJ_UNKNOWN
        centre = geometry.cell_centre(study.start, n)
        edge = centre + [cell * (0.5 - scene_module.START_OUTLINE_FRACTION / 2), 0.0]
        assert shows(centre) == marker, "the gripper's shadow lies on its cell"
        assert shows(edge) == marker, "the start cell's outline"
        other = geometry.cell_centre((5, 5), n)
        assert shows(other) == (scene.model.geom("study_grid").id, 5)
        # the Fetch's blue covers are grey: no geom but the blue cube is blue
        blue = np.array(study.objects["distractor"].rgba[:3])
        robot_rgb = scene.model.geom_rgba[:, :3]
        assert not np.any(np.all(np.abs(robot_rgb - scene_module.FETCH_BLUE_RGB) < 0.01, axis=1))
        assert np.sum(np.all(np.abs(robot_rgb - blue) < 1e-6, axis=1)) == 1
    finally:
        scene.close()


def test_camera_is_a_study_setting(study, tmp_path):
    from pipeline.study import StudyCamera, StudyInset, default_study_path

    assert study.camera == StudyCamera()
    upward = tmp_path / "upward.toml"
    upward.write_text(default_study_path().read_text().replace("elevation_deg = -56.0", "elevation_deg = 10.0"))
    with pytest.raises(ValueError, match=r"camera\.elevation_deg: Input should be less than or equal to 0"):
        load_study(upward)
    # from above the grid fills the frame up to its top corners, so the default inset would cover it
    moved = study.model_copy(update={"camera": StudyCamera(elevation_deg=-80.0, inset=StudyInset(enabled=False))})
    assert moved.digest() != study.digest()
    configure_gl()
    scenes = [scene_module.FetchGridScene(s, 64, 48) for s in (study, moved)]
    try:
        corner = grid_corners(study.grid_size)[:1]
        assert not np.allclose(scenes[0].project(corner), scenes[1].project(corner))
    finally:
        for s in scenes:
            s.close()


def test_cell_mapping_axes():
    c = geometry.cell_centre
    assert np.allclose(c((0, 0), 6), [1.15, 0.90]) and np.allclose(c((5, 5), 6), [1.45, 0.60])
    assert np.allclose(c((1, 0), 6) - c((0, 0), 6), [0.06, 0.0])  # grid +x = world +x
    assert np.allclose(c((0, 1), 6) - c((0, 0), 6), [0.0, -0.06])  # grid +y = world -y


def test_second_call_is_a_cache_hit_and_renders_nothing(rendered, study, monkeypatch):
    before = (rendered.directory / "manifest.json").stat().st_mtime_ns

    def no_rendering(*args, **kwargs):
        raise AssertionError("rendered again")

    monkeypatch.setattr(render_cache, "_render_into", no_rendering)
    again = ensure_rendered(study, rendered.directory.parent, progress=False, width=WIDTH, height=HEIGHT, fps=FPS)
    assert not again.fresh
    assert again.directory == rendered.directory and again.manifest == rendered.manifest
    assert (rendered.directory / "manifest.json").stat().st_mtime_ns == before
    assert [p.name for p in rendered.directory.parent.iterdir()] == [rendered.directory.name]


def test_cli_reports_the_cached_clips(rendered):
    done = subprocess.run(
        [sys.executable, "-m", "app.cli", "render", "--out", str(rendered.directory.parent),
         "--width", str(WIDTH), "--height", str(HEIGHT), "--fps", str(FPS)],
        capture_output=True, text=True, env={k: v for k, v in os.environ.items() if k != "STUDY_FILE"},
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("cached: 7 clips of clear-paper-6x6") and str(rendered.directory) in done.stdout


def test_changed_study_or_size_gets_another_directory(study, tmp_path):
    base = media_directory(study, tmp_path, WIDTH, HEIGHT, FPS)
    objects = dict(study.objects)
    objects["distractor"] = objects["distractor"].model_copy(update={"rgba": (0.1, 0.8, 0.1, 1.0)})
    greener = study.model_copy(update={"objects": objects})
    assert greener.digest() != study.digest()
    assert media_directory(greener, tmp_path, WIDTH, HEIGHT, FPS) != base
    assert media_directory(study, tmp_path, WIDTH, HEIGHT, FPS + 1) != base
    assert media_directory(study, tmp_path, WIDTH, HEIGHT, FPS) == base


def test_frames_are_deterministic(study):
    configure_gl()
    timing = scene_module.ClipTiming(fps=5, start_frames=1, action_frames=3, end_frames=1)
    cells = study.paths[1].cells[:2]
    runs = []
    for _ in range(2):
        scene = scene_module.FetchGridScene(study, 64, 48)
        try:
            runs.append([(f.copy(), g) for f, g in scene.play(cells, timing)])
        finally:
            scene.close()
    assert len(runs[0]) == timing.n_frames(1) == 5
    for (f1, g1), (f2, g2) in zip(*runs):
        assert f1.shape == (48, 64, 3) and f1.dtype == np.uint8
        assert np.array_equal(f1, f2) and np.array_equal(g1, g2)
    assert not np.array_equal(runs[0][0][0], runs[0][-1][0]), "the arm moved"


def test_encoding_is_byte_identical(tmp_path):
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, size=(6, 32, 48, 3), dtype=np.uint8)
    for run in ("a", "b"):
        with ClipEncoder(tmp_path / f"{run}.mp4", tmp_path / f"{run}.webm", 48, 32, 10) as enc:
            for f in frames:
                enc.add(f)
    assert (tmp_path / "a.mp4").read_bytes() == (tmp_path / "b.mp4").read_bytes()
    assert (tmp_path / "a.webm").read_bytes() == (tmp_path / "b.webm").read_bytes()


def test_backend_falls_back_from_egl_to_osmesa():
    tried = []

    def probe(name):
        tried.append(name)
        return None if name == "osmesa" else "no EGL display"

    assert choose_backend({}, probe) == "osmesa" and tried == ["egl", "osmesa"]
    assert choose_backend({"MUJOCO_GL": "EGL"}, lambda name: None) == "egl"


def test_no_backend_names_what_to_install():
    with pytest.raises(RenderError) as e:
        choose_backend({}, lambda name: f"{name} missing")
    message = str(e.value)
    assert message.startswith(INSTALL_HINT) and "\n" not in message
    assert "egl: egl missing" in message and "osmesa: osmesa missing" in message


def test_cli_with_a_broken_backend_prints_one_line(tmp_path):
    env = dict(os.environ, MUJOCO_GL="no-such-backend")
    done = subprocess.run(
        [sys.executable, "-m", "app.cli", "render", "--out", str(tmp_path), "--width", "32", "--height", "32"],
        capture_output=True, text=True, env=env,
    )
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "apt-get install libegl1 libgl1-mesa-dri" in lines[0] and "libosmesa6" in lines[0]
    assert "MUJOCO_GL=no-such-backend" in lines[0]
    assert list(tmp_path.iterdir()) == []


def test_cli_with_an_inset_over_the_grid_prints_one_line_and_renders_nothing(tmp_path):
    from pipeline.study import default_study_path

    study_file = tmp_path / "inset-below.toml"
    study_file.write_text(default_study_path().read_text().replace('corner = "top-left"', 'corner = "bottom-left"'))
    out = tmp_path / "media"
    done = subprocess.run(
        [sys.executable, "-m", "app.cli", "render", "--study", str(study_file), "--out", str(out),
         "--width", "64", "--height", "48"],
        capture_output=True, text=True, env=dict(os.environ, MUJOCO_GL="egl"),
    )
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "inset (bottom-left, 26% of the width) would cover the grid" in lines[0], lines
    assert "Traceback" not in done.stderr and not any(out.rglob("*.mp4"))


def test_bad_size_is_a_render_error(study, tmp_path):
    with pytest.raises(RenderError, match="even"):
        ensure_rendered(study, tmp_path, progress=False, width=161, height=120, fps=FPS)
    with pytest.raises(RenderError, match="fps"):
        ensure_rendered(study, tmp_path, progress=False, width=WIDTH, height=HEIGHT, fps=0)


def test_force_renders_again_byte_identically(study, tmp_path):
    two_steps = study.model_copy(update={"paths": study.paths[:1]})
    first = ensure_rendered(two_steps, tmp_path, progress=False, width=32, height=24, fps=4)
    cached = ensure_rendered(two_steps, tmp_path, progress=False, width=32, height=24, fps=4)
    files = {p.name: p.read_bytes() for p in first.directory.iterdir()}
    forced = ensure_rendered(two_steps, tmp_path, progress=False, width=32, height=24, fps=4, force=True)
    assert (first.fresh, cached.fresh, forced.fresh) == (True, False, True)
    assert forced.directory == first.directory and forced.manifest == first.manifest
    assert len(forced.manifest["clips"]) == 1
    assert {p.name: p.read_bytes() for p in forced.directory.iterdir()} == files, "byte-identical output"
    assert sorted(p.name for p in tmp_path.iterdir()) == [first.directory.name], "no temporary left behind"


def test_a_concurrent_renderers_finished_directory_wins(tmp_path):
    done = tmp_path / "study-abc"
    done.mkdir()
    (done / "manifest.json").write_text('{"clips": []}')
    late = tmp_path / ".study-abc.tmp"
    late.mkdir()
    (late / "manifest.json").write_text('{"clips": [1]}')
    render_cache._install(late, done, replace=False)
    assert json.loads((done / "manifest.json").read_text()) == {"clips": []}


def test_render_error_is_a_value_error():
    assert issubclass(RenderError, ValueError)


def test_mujoco_imported_too_early_is_explained():
    code = (
        "import mujoco\n"
        "from app.rendering.gl import configure_gl\n"
        "from app.rendering import RenderError\n"
        "try:\n    configure_gl()\nexcept RenderError as e:\n    print(e)\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY")}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stderr
    assert "set MUJOCO_GL=egl before anything imports mujoco" in done.stdout


def test_guide_still_is_in_the_manifest(rendered):
    guide = rendered.directory / rendered.manifest["guide"]
    assert guide.read_bytes()[:2] == b"\xff\xd8" and iio.imread(guide).shape == (HEIGHT, WIDTH, 3)


def test_example_moves_and_fig5_descriptions_follow_the_paper(study):
    from app.rendering.stills import example_moves, fig5_description

    good, bad = example_moves(study)  # the blue cube (2, 3) is told; start (0, 2)
    assert (good, bad) == ((0, 3), (0, 1))
    assert [fig5_description(study, i) for i in range(4)] == [
        "Path to the true goal (red cube): (0,2), (0,1), (1,1), (2,1)",
        "Path to the true goal (red cube): (0,2), (1,2), (2,2), (2,1)",
        "Path to the distractor (blue cube): (0,2), (0,3), (1,3), (2,3)",
        "Path to the distractor (blue cube): (0,2), (1,2), (2,2), (2,3)",
    ]


def test_cli_stills_writes_one_still_per_clip_beside_fig5(tmp_path, study):
    outputs = []
    for run in ("a", "b"):
        done = subprocess.run(
            [sys.executable, "-m", "app.cli", "render", "--stills", str(tmp_path / run), "--width", "160", "--height", "120"],
            capture_output=True, text=True, env={k: v for k, v in os.environ.items() if k != "STUDY_FILE"},
        )
        assert done.returncode == 0, done.stderr
        # a still per clip (the paper's four, the practice and the two catch clips), the guide, .md, .json
        assert done.stdout.startswith(f"stills: {len(study.paths) + 3} files of clear-paper-6x6 at 160x120")
        outputs.append({p.name: p.read_bytes() for p in (tmp_path / run).iterdir() if p.suffix == ".png"})
    assert outputs[0] == outputs[1], "same study and size, identical stills"
    names = sorted(outputs[0])
    assert names == sorted([f"clip{i}-{p.name}.png" for i, p in enumerate(study.paths)] + ["guide.png"])
    assert names[:4] == ["clip0-goal-left.png", "clip1-goal-ahead.png", "clip2-distractor-right.png",
                         "clip3-distractor-ahead.png"]
    page = (tmp_path / "a" / "stills.md").read_text()
    for index, path in enumerate(study.paths):
        assert f"![clip {index}](clip{index}-{path.name}.png)" in page
    assert "Path to the distractor (blue cube): (0,2), (0,3), (1,3), (2,3)" in page
    info = json.loads((tmp_path / "a" / "stills.json").read_text())
    assert info["camera"] == study.camera.model_dump(mode="json") and info["versions"]["pillow"]
    assert iio.imread(tmp_path / "a" / "guide.png").shape == (120, 160, 3)


def test_cli_stills_with_a_bad_size_prints_one_line(tmp_path):
    done = subprocess.run([sys.executable, "-m", "app.cli", "render", "--stills", str(tmp_path), "--width", "161"],
                          capture_output=True, text=True)
    assert done.returncode == 2 and len(done.stderr.strip().splitlines()) == 1 and "even" in done.stderr
    assert list(tmp_path.iterdir()) == []
