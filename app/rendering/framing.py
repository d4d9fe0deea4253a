"""How readable a frame is, measured on the frame itself (issue #13's framing rules).

Everything here works from a :class:`~app.rendering.scene.FetchGridScene` in its
current state: its rendered RGB frame, its segmentation (which geom each pixel
shows) and its projection of world points to pixels. The figures are fractions of
the frame, so they do not depend on the video's size.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.rendering import geometry
from app.rendering.geometry import grid_corners
from app.rendering.scene import FetchGridScene

#: ITU-R BT.601 luma weights: the grey a black-and-white screen or print shows.
LUMA_WEIGHTS = (0.299, 0.587, 0.114)
#: The parts of the Fetch arm a viewer names, from the shoulder to the fingers, and the
#: bodies (``robot0:`` prefix omitted) that make up each.
ARM_PARTS = {
    "upper arm": ("shoulder_lift_link", "upperarm_roll_link"),
    "elbow": ("elbow_flex_link",),
    "forearm": ("forearm_roll_link",),
    "wrist": ("wrist_flex_link", "wrist_roll_link"),
    "gripper": ("gripper_link", "r_gripper_finger_link", "l_gripper_finger_link"),
}
#: The parts the overview inset must show in every frame: the arm as in :data:`ARM_PARTS`
#: (the elbow and forearm together, small at an inset's size) and the torso and base it stands on.
INSET_PARTS = {
    "upper arm": ARM_PARTS["upper arm"],
    "elbow/forearm": ARM_PARTS["elbow"] + ARM_PARTS["forearm"],
    "wrist": ARM_PARTS["wrist"],
    "gripper": ARM_PARTS["gripper"],
    "torso/base": ("torso_lift_link", "torso_fixed_link", "base_link"),
}


@dataclass(frozen=True)
class FrameReading:
    """What one frame shows. Fractions are of the whole frame unless named otherwise.

    * ``grid_fraction``: area of the grid's projected outline / frame area;
    * ``grid_hidden_fraction``: share of that outline's pixels showing the robot;
    * ``robot_fraction``: pixels showing the robot / all pixels;
    * ``arm_pixels``: pixels showing each part of :data:`ARM_PARTS`, by name;
    * ``object_pixels``: pixels showing each cube, by role ("goal", "distractor");
    * ``object_grey``: mean luma (0-255) of each cube's pixels;
    * ``arm_grey``: mean luma (0-255) of the forearm's, wrist's and gripper's pixels
      (NaN if none show);
    * ``gripper_cell``: the cell nearest below the gripper; ``gripper_cell_visible``:
      its centre's pixel shows the grid, a marker or a cube, not the robot;
    * ``gripper_px``: the gripper's projected position ``(u, v)`` in pixels.

    With an overview inset (:mod:`app.rendering.inset`) every pixel count above is of the
    frame outside the inset, and ``gripper_cell_visible`` needs the cell's centre outside it;
    then also:

    * ``under_inset``: pixels the inset covers of the grid's outline ("grid"), of each cube
      and of the markers ("markers": the start cell's outline and the gripper's shadow);
    * ``inset_parts``: pixels showing each part of :data:`INSET_PARTS` in the inset, by name;
    * ``inset_gripper_px``: the gripper's projected position ``(u, v)`` in the inset, pixels
      from the inset picture's top-left corner.
    """

    grid_fraction: float
    grid_hidden_fraction: float
    robot_fraction: float
    arm_pixels: dict[str, int]
    object_pixels: dict[str, int]
    object_grey: dict[str, float]
    arm_grey: float
    gripper_cell: tuple[int, int]
    gripper_cell_visible: bool
    gripper_px: tuple[float, float]
    under_inset: dict[str, int] | None = None
    inset_parts: dict[str, int] | None = None
    inset_gripper_px: tuple[float, float] | None = None


def polygon_area(points: np.ndarray) -> float:
    """Area of a simple polygon with vertices ``points`` (n, 2) in order (shoelace formula)."""
    x, y = points[:, 0], points[:, 1]
    return abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))) / 2


def inside_convex(points: np.ndarray, width: int, height: int) -> np.ndarray:
    """Mask (height, width) of the pixel centres inside the convex polygon ``points`` (n, 2)."""
    v, u = np.mgrid[0:height, 0:width] + 0.5
    sides = np.stack([(x1 - x0) * (v - y0) - (y1 - y0) * (u - x0)
                      for (x0, y0), (x1, y1) in zip(points, np.roll(points, -1, axis=0))])
    return np.all(sides >= 0, axis=0) | np.all(sides <= 0, axis=0)


def nearest_cell(xy: np.ndarray, grid_size: int) -> tuple[int, int]:
    """The cell whose centre is nearest to the world point ``xy`` (2,) m, clipped to the grid."""
    s = geometry.grid_cell_size(grid_size)
    half = (grid_size - 1) / 2
    gx = round((xy[0] - geometry.GRID_CENTRE_XY[0]) / s + half)
    gy = round(-(xy[1] - geometry.GRID_CENTRE_XY[1]) / s + half)
    return (min(max(gx, 0), grid_size - 1), min(max(gy, 0), grid_size - 1))


class FrameReader:
    """Reads frames of one scene; ``read(frame)`` measures the scene's current state."""

    def __init__(self, scene: FetchGridScene):
        import mujoco

        self.scene = scene
        model = scene.model
        self._geom = int(mujoco.mjtObj.mjOBJ_GEOM)
        self._marker = int(mujoco.mjtObj.mjOBJ_UNKNOWN)
        self._objects = {which: model.geom(f"object_{which}").id for which in ("goal", "distractor")}
        self._grid = model.geom("study_grid").id
        # a cell is in view when its centre's pixel shows the grid or a cube standing on it
        self._visible_cell = (self._grid, *self._objects.values())
        robot_bodies = [b for b in range(model.nbody) if model.body(b).name.startswith("robot0:")]
        self._robot = np.flatnonzero(np.isin(model.geom_bodyid, robot_bodies))
        self._arm, self._inset_parts = ({
            part: np.flatnonzero(np.isin(model.geom_bodyid, [model.body(f"robot0:{b}").id for b in bodies]))
            for part, bodies in parts.items()
        } for parts in (ARM_PARTS, INSET_PARTS))
        n = scene.study.grid_size
        corners = scene.project(grid_corners(n))
        self.grid_outline_px = corners
        self._grid_mask = inside_convex(corners, scene.width, scene.height)
        self._grid_fraction = polygon_area(corners) / (scene.width * scene.height)
        self._inset_mask = np.zeros((scene.height, scene.width), dtype=bool)
        if scene.inset is not None:
            u0, v0, u1, v1 = scene.inset.box
            self._inset_mask[v0:v1, u0:u1] = True

    def read(self, frame: np.ndarray) -> FrameReading:
        """Measure ``frame`` (h, w, 3) uint8, the scene's render of its current state."""
        scene = self.scene
        seg = scene.segmentation()
        ids, types = seg[..., 0], seg[..., 1]
        geoms = np.where(types == self._geom, ids, -1)
        covered, outside = self._inset_mask, ~self._inset_mask
        robot = np.isin(geoms, self._robot) & outside
        arm_pixels = {part: int((np.isin(geoms, arm) & outside).sum()) for part, arm in self._arm.items()}
        grey = frame.astype(float) @ np.array(LUMA_WEIGHTS)
        object_pixels, object_grey, under_inset = {}, {}, {"grid": int((self._grid_mask & covered).sum())}
        for which, gid in self._objects.items():
            mask = (types == self._geom) & (ids == gid)
            object_pixels[which] = int((mask & outside).sum())
            object_grey[which] = float(grey[mask & outside].mean()) if (mask & outside).any() else float("nan")
            under_inset[which] = int((mask & covered).sum())
        under_inset["markers"] = int(((types == self._marker) & covered).sum())
        near_arm = np.isin(geoms, np.concatenate([self._arm[p] for p in ("forearm", "wrist", "gripper")])) & outside
        arm_grey = float(grey[near_arm].mean()) if near_arm.any() else float("nan")
        grip = scene.grip_position()
        n = scene.study.grid_size
        cell = nearest_cell(grip[:2], n)
        centre = np.array([*geometry.cell_centre(cell, n), geometry.TABLE_TOP_Z + geometry.GRID_THICKNESS_M])
        u, v = scene.project(centre)[0]
        iu, iv = int(u), int(v)
        on_frame = 0 <= iu < scene.width and 0 <= iv < scene.height
        shows = (int(ids[iv, iu]), int(types[iv, iu])) if on_frame and not covered[iv, iu] else (-1, -1)
        cell_visible = shows[1] == self._marker or shows in {(g, self._geom) for g in self._visible_cell}
        gu, gv = scene.project(grip)[0]
        inset_parts = inset_gripper_px = None
        if scene.inset is not None:
            inset_seg = scene.inset.segmentation()
            inset_geoms = np.where(inset_seg[..., 1] == self._geom, inset_seg[..., 0], -1)
            inset_parts = {part: int(np.isin(inset_geoms, g).sum()) for part, g in self._inset_parts.items()}
            inset_u, inset_v = scene.inset.project(grip)[0]
            inset_gripper_px = (float(inset_u), float(inset_v))
        return FrameReading(
            grid_fraction=self._grid_fraction,
            grid_hidden_fraction=float(robot[self._grid_mask].mean()),
            robot_fraction=float(robot.mean()),
            arm_pixels=arm_pixels,
            object_pixels=object_pixels,
            object_grey=object_grey,
            arm_grey=arm_grey,
            gripper_cell=cell,
            gripper_cell_visible=bool(cell_visible),
            gripper_px=(float(gu), float(gv)),
            under_inset=under_inset if scene.inset is not None else None,
            inset_parts=inset_parts,
            inset_gripper_px=inset_gripper_px,
        )
