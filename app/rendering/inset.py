"""The live overview inset: the whole robot at its table, in a corner of every frame.

The clips' camera keeps the grid at 45 % of the frame, so it cannot show the upper
arm and elbow (0.55-0.7 m above the table); from above, the wrist reads as a grey
block coming in from the top edge. The inset is a second camera on the same
simulation frame (:func:`overview_camera`: the clips' side turned 30° and lower, so
the arm is seen from its side with its elbow bent over the table) rendered at the
inset's display size by its own small offscreen renderer, and pasted with a thin
black-and-white border into the corner the study sets (:class:`pipeline.study.StudyInset`).

Its camera is fitted once, to the arm at rest over the study's start cell, and then
fixed, so the inset never jumps between frames, clips or the teach atlas's moves.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from app.rendering import geometry
from app.rendering.errors import RenderError
from app.rendering.geometry import grid_corners
from pipeline.study import StudyCamera, StudyInset

if TYPE_CHECKING:  # the scene owns its inset and passes itself in: no import at run time
    from app.rendering.scene import FetchGridScene

#: The robot's bodies (``robot0:`` prefix omitted) the overview keeps in its frame: the
#: whole arm and the head, so that the robot reads as a Fetch reaching over the table.
OVERVIEW_BODIES = ("shoulder_pan_link", "shoulder_lift_link", "elbow_flex_link", "wrist_roll_link",
                   "gripper_link", "head_tilt_link")
#: The overview looks from the clips' side, turned 30° so the arm is seen from its side
#: (its elbow bent over the table) while the cubes keep their left-right order, and
#: lower, so the robot stands against its torso and head rather than the floor.
OVERVIEW_AZIMUTH_TURN_DEG = 30.0
OVERVIEW_ELEVATION_DEG = -35.0
OVERVIEW_FOVY_DEG = 20.0
#: Share of the frame kept free around the overview's bodies, and the head's height
#: above its tilt link's origin (metres) so the head is not cut.
OVERVIEW_MARGIN = 0.06
HEAD_TOP_ABOVE_TILT_M = 0.12
#: The border's colours, outside in: black, then white, each ``border`` pixels wide.
BORDER_OUTER = (0, 0, 0)
BORDER_INNER = (255, 255, 255)


def overview_camera(scene: FetchGridScene) -> StudyCamera:
    """A view of the whole robot and the grid for ``scene``'s current pose, turned a little from the study's camera.

    The lookat and distance are fitted so that the grid's corners and
    :data:`OVERVIEW_BODIES` project inside a frame of ``scene``'s aspect ratio with
    :data:`OVERVIEW_MARGIN` to spare. ``scene``'s own view is left as it was.
    """
    m, d = scene.model, scene.data
    bodies = [d.xpos[m.body(f"robot0:{name}").id] for name in OVERVIEW_BODIES]
    bodies[-1] = bodies[-1] + [0.0, 0.0, HEAD_TOP_ABOVE_TILT_M]
    points = np.vstack([grid_corners(scene.study.grid_size), *bodies])
    lookat = (points.min(axis=0) + points.max(axis=0)) / 2
    camera = scene.study.camera.model_copy(update={
        "azimuth_deg": scene.study.camera.azimuth_deg + OVERVIEW_AZIMUTH_TURN_DEG,
        "elevation_deg": OVERVIEW_ELEVATION_DEG, "fovy_deg": OVERVIEW_FOVY_DEG,
    })
    size = np.array([scene.width, scene.height], dtype=float)
    original = scene.view
    try:
        distance = camera.distance_m
        for _ in range(3):  # centre the points' projection, then fit the distance to it
            centre = tuple(float(c) for c in lookat)
            distance = _fit_distance(scene, camera.model_copy(update={"lookat": centre}), points, size)
            camera = camera.model_copy(update={"lookat": centre, "distance_m": distance})
            scene.set_camera(camera)
            px = scene.project(points)
            du, dv = (px.min(axis=0) + px.max(axis=0)) / 2 - size / 2
            metres_per_px = 2 * distance * np.tan(np.radians(camera.fovy_deg) / 2) / scene.height
            right, up, _ = scene.view_axes
            lookat = lookat + (du * right - dv * up) * metres_per_px
    finally:
        scene.set_camera(original)
    return camera


def _fit_distance(scene: FetchGridScene, camera: StudyCamera, points: np.ndarray, size: np.ndarray) -> float:
    """The smallest distance (m, to 1 mm) at which ``points`` (n, 3) project inside the margin."""
    near, far = 0.3, 10.0
    while far - near > 0.001:
        mid = (near + far) / 2
        scene.set_camera(camera.model_copy(update={"distance_m": mid}))
        px = scene.project(points)
        inside = np.all((px >= OVERVIEW_MARGIN * size) & (px <= (1 - OVERVIEW_MARGIN) * size))
        near, far = (near, mid) if inside else (mid, far)
    return far


def inset_layout(settings: StudyInset, width: int, height: int) -> tuple[tuple[int, int, int, int], int]:
    """Where the inset goes in a ``width × height`` frame: ``((u0, v0, u1, v1), border)`` in pixels.

    The box (border included, ``u1``/``v1`` exclusive) is ``settings.width_fraction`` of
    the frame's width and has the frame's aspect ratio inside its border.
    """
    border = max(1, height // 240)
    outer_w = round(settings.width_fraction * width)
    inner_w = outer_w - 4 * border
    outer_h = round(inner_w * height / width) + 4 * border
    u0 = 0 if settings.corner.endswith("left") else width - outer_w
    v0 = 0 if settings.corner.startswith("top") else height - outer_h
    return (u0, v0, u0 + outer_w, v0 + outer_h), border


#: The width the inset's placement is checked at (its height keeps the frame's aspect ratio):
#: the setting is the study's, not one render size's, so a 64×48 test render whose rounded
#: border makes the box a few per cent larger is judged as the study's videos are.
CHECK_WIDTH = 640


def covered_by_inset(scene: FetchGridScene, settings: StudyInset) -> list[str]:
    """What of the grid and the two cubes the inset would cover in the clips' view: [] if nothing.

    Judged on the projection of the grid's top face (the start cell's outline and the
    gripper's shadow lie on it) and of each cube's whole box, at :data:`CHECK_WIDTH`.
    """
    from PIL import Image, ImageDraw

    width, height = CHECK_WIDTH, round(CHECK_WIDTH * scene.height / scene.width)
    project = dataclasses.replace(scene._projection, width=width, height=height)
    (u0, v0, u1, v1), _ = inset_layout(settings, width, height)
    study, n = scene.study, scene.study.grid_size
    mask = Image.new("1", (width, height))
    ImageDraw.Draw(mask).polygon([tuple(p) for p in project(grid_corners(n))], fill=1)
    covered = ["the grid"] if np.asarray(mask)[v0:v1, u0:u1].any() else []
    side = geometry.object_side(n)
    for name, cell in (("the goal cube", study.goal), ("the distractor cube", study.distractor)):
        cx, cy = geometry.cell_centre(cell, n)[:2]
        corners = np.array([[cx + dx, cy + dy, z] for dx in (-side / 2, side / 2) for dy in (-side / 2, side / 2)
                            for z in (geometry.TABLE_TOP_Z, geometry.TABLE_TOP_Z + geometry.GRID_THICKNESS_M + side)])
        uv = project(corners)
        if uv[:, 0].max() >= u0 and uv[:, 0].min() < u1 and uv[:, 1].max() >= v0 and uv[:, 1].min() < v1:
            covered.append(name)
    return covered


class Inset:
    """The overview camera of one scene and its renderer at the inset's display size.

    Creating one resets ``scene`` to the study's start (the pose the camera is fitted to).
    """

    def __init__(self, scene: FetchGridScene, settings: StudyInset):
        import mujoco

        self._mujoco = mujoco
        self.scene = scene
        covered = covered_by_inset(scene, settings)
        if covered:
            raise RenderError(f"the robot's inset ({settings.corner}, {settings.width_fraction:.0%} of the width) "
                              f"would cover {' and '.join(covered)} with this camera: choose another "
                              "[camera.inset] corner, a smaller width_fraction, or enabled = false")
        self.box, self.border = inset_layout(settings, scene.width, scene.height)
        u0, v0, u1, v1 = self.box
        self.width, self.height = u1 - u0 - 4 * self.border, v1 - v0 - 4 * self.border
        scene.reset(scene.study.start)
        self.view = overview_camera(scene)
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.lookat[:] = self.view.lookat
        self.camera.distance = self.view.distance_m
        self.camera.azimuth = self.view.azimuth_deg
        self.camera.elevation = self.view.elevation_deg
        self.renderer = mujoco.Renderer(scene.model, self.height, self.width)
        self._update_scene()
        self.project = geometry.Projection.of(self.renderer, self.width, self.height)
        self._frame = np.empty((v1 - v0, u1 - u0, 3), dtype=np.uint8)
        self._frame[:] = BORDER_OUTER
        self._frame[self.border:-self.border, self.border:-self.border] = BORDER_INNER

    def close(self) -> None:
        self.renderer.close()

    def _update_scene(self) -> None:
        # The field of view is the model's, shared with the clips' camera: set it for this update only.
        vis = self.scene.model.vis.global_
        main_fovy, vis.fovy = vis.fovy, self.view.fovy_deg
        try:
            self.renderer.update_scene(self.scene.data, camera=self.camera)
        finally:
            vis.fovy = main_fovy

    def render(self) -> np.ndarray:
        """The overview of the scene's current state, uint8 RGB of shape (height, width, 3)."""
        self._update_scene()
        return self.renderer.render()

    def segmentation(self) -> np.ndarray:
        """What each pixel of the overview shows, int32 (height, width, 2) as
        :meth:`app.rendering.scene.FetchGridScene.segmentation`."""
        return geometry.render_segmentation(self.renderer, self._update_scene)

    def paste(self, frame: np.ndarray) -> np.ndarray:
        """Draw the bordered overview of the current state into ``frame`` (in place); returns ``frame``."""
        b = 2 * self.border
        self._frame[b:-b, b:-b] = self.render()
        u0, v0, u1, v1 = self.box
        frame[v0:v1, u0:u1] = self._frame
        return frame
