"""The teach mode's move atlas: every cell x action, cached by the study, resumable, seamless."""

from __future__ import annotations

import json

import imageio_ffmpeg
import numpy as np
import pytest

from app.rendering import atlas as atlas_module
from app.rendering.atlas import ensure_atlas, find_atlas, segment_frames, write_placeholder_atlas
from pipeline.actions import ACTIONS
from pipeline.study import load_study

WIDTH, HEIGHT, FPS = 96, 72, 10


@pytest.fixture(scope="module")
def tiny_study():
    """The paper's teach study on a 2x2 grid (the cubes on two of its cells): 36 moves."""
    study = load_study("pipeline/studies/paper-teach.toml")
    return study.model_copy(update={"id": "teach-2x2", "grid_size": 2, "start": (0, 0), "goal": (1, 0),
                                    "distractor": (1, 1), "paths": ()})


def decoded(path) -> np.ndarray:
    """``(frames, height, width, 3)`` uint8 of a video file, decoded by the bundled ffmpeg."""
    reader = imageio_ffmpeg.read_frames(str(path))
    width, height = next(reader)["size"]
    return np.stack([np.frombuffer(f, np.uint8).reshape(height, width, 3) for f in reader])


class Interrupted(Exception):
    pass


def test_an_interrupted_render_resumes_and_the_moves_join(tiny_study, tmp_path):
    seen = []

    def stop_after_two(cell):
        seen.append(cell)
        if len(seen) == 2:
            raise Interrupted

    with pytest.raises(Interrupted):
        ensure_atlas(tiny_study, tmp_path, width=WIDTH, height=HEIGHT, fps=FPS, progress=False, workers=1,
                     on_cell=stop_after_two)
    assert find_atlas(tiny_study, tmp_path) is None  # nothing is served before it is complete
    resumed = []
    atlas = ensure_atlas(tiny_study, tmp_path, width=WIDTH, height=HEIGHT, fps=FPS, progress=False, workers=1,
                         on_cell=resumed.append)
    assert atlas.fresh and sorted(resumed + seen) == [(0, 0), (0, 1), (1, 0), (1, 1)] and len(resumed) == 2
    assert find_atlas(tiny_study, tmp_path) == atlas
    again = ensure_atlas(tiny_study, tmp_path, width=WIDTH, height=HEIGHT, fps=FPS, progress=False)
    assert not again.fresh and again.directory == atlas.directory

    info = json.loads((atlas.directory / "render.json").read_text())
    assert info["seams"]["moves"] == 4 * len(ACTIONS)
    assert info["seams"]["mean_abs_difference_max"] < 2.0  # of 255: the next move starts where one ends
    frames = segment_frames(FPS)
    video = decoded(atlas.directory / "cell-0-0.webm")
    assert video.shape == (frames * len(ACTIONS), HEIGHT, WIDTH, 3)
    east = atlas.segment((0, 0), ACTIONS.index("E"))
    first, last = round(east["start"] * FPS), round(east["end"] * FPS) - 1
    assert np.abs(video[first].astype(int) - video[last]).mean() > 1.0  # the gripper moved
    stay = atlas.segment((0, 0), ACTIONS.index("stay"))
    still = video[round(stay["start"] * FPS):round(stay["end"] * FPS)].astype(int)
    assert np.abs(still - still[0]).mean() < 1.0
    assert not list(tmp_path.rglob("*.frames.npz")) and not list(tmp_path.rglob("*.partial"))


def test_the_atlas_is_cached_by_the_study_and_checked(tiny_study, tmp_path):
    other = tiny_study.model_copy(update={"id": "teach-2x2-b", "distractor": (0, 1)})
    assert atlas_module.atlas_key(tiny_study, 64, 48, 10) != atlas_module.atlas_key(other, 64, 48, 10)
    assert atlas_module.atlas_key(tiny_study, 64, 48, 10) != atlas_module.atlas_key(tiny_study, 64, 48, 30)
    placeholder = write_placeholder_atlas(tiny_study, tmp_path)
    assert find_atlas(tiny_study, tmp_path) == placeholder and find_atlas(other, tmp_path) is None
    broken = dict(placeholder.manifest, cells={k: v for k, v in placeholder.manifest["cells"].items() if k != "1,1"})
    (placeholder.directory / "manifest.json").write_text(json.dumps(broken))
    with pytest.raises(ValueError, match=r"lacks cell \(1, 1\)"):
        find_atlas(tiny_study, tmp_path)


def test_every_move_carries_the_live_inset(tiny_study, tmp_path):
    """The atlas's frames are the scene's: the overview inset in its corner, live (it changes during a
    move), and the rest of the frame as the clips' view without it."""
    from app.rendering import scene as sc
    from app.rendering.gl import configure_gl
    from pipeline.study import StudyInset

    atlas = ensure_atlas(tiny_study, tmp_path, width=WIDTH, height=HEIGHT, fps=FPS, progress=False, workers=1)
    east = atlas.segment((0, 0), ACTIONS.index("E"))
    first, last = round(east["start"] * FPS), round(east["end"] * FPS)
    moves = decoded(atlas.directory / "cell-0-0.webm")[first:last].astype(int)
    configure_gl()
    camera = tiny_study.camera.model_copy(update={"inset": StudyInset(enabled=False)})
    scene = sc.FetchGridScene(tiny_study.model_copy(update={"camera": camera}), WIDTH, HEIGHT)
    try:
        plain = np.stack([f for f, _ in scene.play([(0, 0), (1, 0)], sc.ClipTiming(FPS, 1, len(moves) - 1, 0),
                                                   touch=False)]).astype(int)
    finally:
        scene.close()
    from app.rendering.inset import inset_layout

    (u0, v0, u1, v1), _ = inset_layout(tiny_study.camera.inset, WIDTH, HEIGHT)
    assert (u0, v0) == (0, 0)
    box = np.zeros((HEIGHT, WIDTH), dtype=bool)
    box[v0:v1, u0:u1] = True
    far = np.ones((HEIGHT, WIDTH), dtype=bool)
    far[:v1 + 16, :u1 + 16] = False  # beyond the codec's blocks that touch the inset
    difference = np.abs(moves - plain).mean(axis=3)  # (frames, height, width)
    assert difference[:, box].mean() > 20, "the inset is drawn into every frame of the move"
    assert difference[:, far].mean() < 3.0, "and the rest is the view without it (up to VP9's losses)"
    assert np.abs(moves[0][box] - moves[-1][box]).mean() > 1.0, "the inset's arm moves with the move"
