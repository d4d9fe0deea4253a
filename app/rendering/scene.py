"""The Fetch robot over a study's grid: the MuJoCo scene, the clip timing and the motion.

The scene is gymnasium-robotics' FetchReach model (``assets/fetch/reach.xml``)
edited with :class:`mujoco.MjSpec` before compiling: a faint checker texture marks
the grid on the tabletop, the two objects sit on their cells, and the light is
softened so the grid is not washed out. After compiling, FetchReach's ``target0``
marker and the mocap body's green cross-hair are hidden, and the arm's bright-blue
covers are painted grey so that the only blue thing in view is the blue cube. The
camera is the study's setting (:class:`pipeline.study.StudyCamera`); by default it
looks down at the grid from beyond the table, facing the robot.

Two markers are drawn into every frame (as decoration, outside the physics): a dark
outline around the start cell and a soft round shadow on the table straight below
the gripper, so the cell the gripper is over can be read at a glance.

Where the grid and its cells lie on the table: :mod:`app.rendering.geometry`.

The gripper is moved by its mocap body (``robot0:mocap``, welded to the gripper)
along a minimum-jerk path from one cell centre to the next while physics runs, so
the arm follows; it hovers :data:`HOVER_CLEARANCE_M` above the objects and lowers to
touch an object at the last cell of a path if one is there.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.rendering.errors import RenderError
from app.rendering.geometry import (GRID_CENTRE_XY, GRID_SIDE_M, GRID_THICKNESS_M, TABLE_TOP_Z, Projection, cell_centre,
                                     grid_cell_size, object_side, render_segmentation)
from app.rendering.inset import Inset
from pipeline.study import Cell, StudyCamera, StudyDefinition

#: Fingertips are this far below the ``robot0:grip`` site (finger half-length 0.0385 m − 0.02 m).
FINGERTIP_BELOW_GRIP_M = 0.0185
#: Gap between the fingertips and the objects' tops while moving between cells: low, so
#: that from above the gripper is seen close to the cell it is over.
HOVER_CLEARANCE_M = 0.015
#: Gap between the fingertips and the object's top when touching it.
TOUCH_CLEARANCE_M = 0.002
#: Checkerboard colours: the table's own 0.93 grey and a slightly darker grey.
GRID_LIGHT_RGB = (0.93, 0.93, 0.93)
GRID_DARK_RGB = (0.85, 0.85, 0.85)
#: Fetch's blue covers (shared.xml's ``robot0:blue`` class) and the grey they are painted.
FETCH_BLUE_RGB = (0.086, 0.506, 0.767)
ARM_GREY_RGB = (0.55, 0.55, 0.57)
#: The start cell's outline: width as a fraction of a cell, and colour.
START_OUTLINE_FRACTION = 0.08
START_OUTLINE_RGBA = (0.12, 0.12, 0.12, 1.0)
#: The shadow under the gripper: radius as a fraction of a cell, and colour.
SHADOW_RADIUS_FRACTION = 0.36
SHADOW_RGBA = (0.0, 0.0, 0.0, 0.45)
#: Diffuse light from the camera (the headlight) and from the scene's overhead light: with
#: 0.3 and 0.6 the forearm, wrist and gripper were 96 of 255 grey on average and a third of
#: their pixels darker than 80; with these (and ARM_GREY_RGB 0.55, was 0.36) 130 and 16 %.
HEADLIGHT_DIFFUSE = 0.6
OVERHEAD_DIFFUSE = 0.3
#: Multisample anti-aliasing of the offscreen buffer (0 = off; see build_spec).
OFFSCREEN_SAMPLES = 0
#: The gripper's orientation (fingers pointing down), as FetchEnv sets it.
GRIPPER_QUAT = (1.0, 0.0, 1.0, 0.0)
#: Fetch's base joints at rest, as FetchReach sets them.
INITIAL_QPOS = {"robot0:slide0": 0.4049, "robot0:slide1": 0.48, "robot0:slide2": 0.0}
#: Physics time (s) before the first frame, for the arm to settle over the start cell.
SETTLE_S = 2.0
#: Physics timesteps between updates of the mocap target.
SUBSTEPS_PER_TARGET = 5
#: Fraction of an action's time spent moving; the rest the gripper holds still.
MOVE_FRACTION = 0.7


def fetch_assets_dir() -> Path:
    """gymnasium-robotics' Fetch model directory (reach.xml, robot.xml, shared.xml)."""
    # find_spec, not import: importing gymnasium_robotics prints a deprecation notice.
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or not spec.submodule_search_locations:
        raise RenderError("gymnasium-robotics is not installed (pip install gymnasium-robotics==1.4.2)")
    return Path(spec.submodule_search_locations[0]) / "envs" / "assets" / "fetch"


@dataclass(frozen=True)
class ClipTiming:
    """Frame counts of a clip: a still, one block of frames per action, a still.

    Frame ``i`` is shown from ``i / fps`` to ``(i + 1) / fps`` seconds.
    """

    fps: int
    start_frames: int
    action_frames: int
    end_frames: int

    @classmethod
    def for_fps(cls, fps: int, start_s: float = 0.5, action_s: float = 1.0, end_s: float = 0.5) -> ClipTiming:
        return cls(fps, max(1, round(start_s * fps)), max(2, round(action_s * fps)), max(1, round(end_s * fps)))

    def n_frames(self, n_actions: int) -> int:
        return self.start_frames + n_actions * self.action_frames + self.end_frames

    def duration(self, n_actions: int) -> float:
        """Seconds."""
        return self.n_frames(n_actions) / self.fps

    def segments(self, n_actions: int) -> list[tuple[float, float]]:
        """``(start, end)`` seconds of each action; ``end`` is when the action has finished."""
        first = self.start_frames
        return [
            ((first + k * self.action_frames) / self.fps, (first + (k + 1) * self.action_frames) / self.fps)
            for k in range(n_actions)
        ]


def build_spec(study: StudyDefinition, width: int, height: int):
    """The FetchReach model plus grid, objects and camera, as an uncompiled ``mujoco.MjSpec``."""
    import mujoco

    spec = mujoco.MjSpec.from_file(str(fetch_assets_dir() / "reach.xml"))
    spec.visual.global_.offwidth = width
    spec.visual.global_.offheight = height
    # The default gradient skybox shows its cube seams as lines; a flat sky is calmer.
    for texture in spec.textures:
        if texture.type == mujoco.mjtTexture.mjTEXTURE_SKYBOX:
            texture.builtin = mujoco.mjtBuiltin.mjBUILTIN_FLAT
            texture.rgb1 = [0.86, 0.89, 0.93]
            texture.rgb2 = [0.86, 0.89, 0.93]
    # Light so that the 0.93-grey table is not saturated to white and the grid shows. Most
    # of it comes from the camera (the headlight), not from above: the grid's greys stay
    # the same, but the faces of the white wrist and gripper turned toward the camera are
    # lit, so from above they read as a light-grey arm rather than a dark block.
    spec.visual.headlight.ambient = [0.05, 0.05, 0.05]
    spec.visual.headlight.diffuse = [HEADLIGHT_DIFFUSE] * 3
    for light in spec.lights:
        light.ambient = [0.15, 0.15, 0.15]
        light.diffuse = [OVERHEAD_DIFFUSE] * 3

    # Multisampling quadruples llvmpipe's work per pixel; without it edges are slightly
    # jagged but a cold render of the paper's clips takes half the time.
    spec.visual.quality.offsamples = OFFSCREEN_SAMPLES

    # The grid is a thin slab on the tabletop with a checker texture: one geom, and
    # mipmapped texture edges do not shimmer the way edges of many small boxes do.
    n = study.grid_size
    spec.add_texture(
        name="study_grid", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        width=64, height=64, rgb1=list(GRID_LIGHT_RGB), rgb2=list(GRID_DARK_RGB),
    )
    grid_material = spec.add_material(
        name="study_grid", texrepeat=[n / 2, n / 2], texuniform=False, specular=0.0, shininess=0.5, reflectance=0.0
    )
    grid_material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "study_grid"
    decoration = dict(contype=0, conaffinity=0)
    thickness = GRID_THICKNESS_M / 2  # a half-size: thick enough not to z-fight with the tabletop
    spec.worldbody.add_geom(
        name="study_grid", type=mujoco.mjtGeom.mjGEOM_BOX, size=[GRID_SIDE_M / 2, GRID_SIDE_M / 2, thickness],
        pos=[*GRID_CENTRE_XY, TABLE_TOP_Z + thickness], material="study_grid", **decoration,
    )
    half_side = object_side(n) / 2
    for which in ("goal", "distractor"):
        x, y = cell_centre(study.objects_cell(which), n)
        spec.worldbody.add_geom(
            name=f"object_{which}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[half_side] * 3,
            pos=[x, y, TABLE_TOP_Z + 2 * thickness + half_side], rgba=list(study.objects[which].rgba),
            **decoration,
        )
    return spec


class FetchGridScene:
    """A compiled scene, its physics state and an offscreen renderer of ``width × height`` pixels.

    Call :func:`app.rendering.gl.configure_gl` before creating one.
    """

    def __init__(self, study: StudyDefinition, width: int, height: int):
        import mujoco

        self._mujoco = mujoco
        self.study = study
        self.width, self.height = width, height
        self.model = build_spec(study, width, height).compile()
        # Hide FetchReach's goal marker and the mocap body's green cross-hair lines.
        self.model.site("target0").rgba[:] = 0.0
        mocap_body = self.model.body("robot0:mocap").id
        self.model.geom_rgba[self.model.geom_bodyid == mocap_body] = 0.0
        self.data = mujoco.MjData(self.model)
        self._grip_site = self.model.site("robot0:grip").id
        self._finger_qpos = [
            self.model.joint(name).qposadr[0]
            for name in ("robot0:l_gripper_finger_joint", "robot0:r_gripper_finger_joint")
        ]
        # The arm's blue covers would compete with the blue cube the participants judge by.
        blue = np.all(np.abs(self.model.geom_rgba[:, :3] - FETCH_BLUE_RGB) < 0.01, axis=1)
        self.model.geom_rgba[blue, :3] = ARM_GREY_RGB
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.renderer = mujoco.Renderer(self.model, height, width)
        s = object_side(study.grid_size)
        self.hover_z = TABLE_TOP_Z + s + HOVER_CLEARANCE_M + FINGERTIP_BELOW_GRIP_M
        self.touch_z = TABLE_TOP_Z + s + TOUCH_CLEARANCE_M + FINGERTIP_BELOW_GRIP_M
        self._object_cells = {study.goal, study.distractor}
        self._start = study.start
        mujoco.mj_forward(self.model, self.data)
        self.set_camera(study.camera)
        self.inset = None
        if study.camera.inset.enabled:
            try:
                self.inset = Inset(self, study.camera.inset)
            except BaseException:  # a refused setting: give the GL context back before saying so
                self.renderer.close()
                raise

    def set_camera(self, camera: StudyCamera) -> None:
        """View the scene from ``camera`` from now on (the clips use the study's; the
        inset's camera is fitted with it, see app.rendering.inset.overview_camera)."""
        self.camera.lookat[:] = camera.lookat
        self.camera.distance = camera.distance_m
        self.camera.azimuth = camera.azimuth_deg
        self.camera.elevation = camera.elevation_deg
        self.model.vis.global_.fovy = camera.fovy_deg
        self.view = camera
        self.renderer.update_scene(self.data, camera=self.camera)
        self._projection = Projection.of(self.renderer, self.width, self.height)

    @property
    def view_axes(self) -> np.ndarray:
        """The current view's unit vectors in world coordinates, rows (right, up, forward), shape (3, 3)."""
        return self._projection.axes.copy()

    def close(self) -> None:
        if self.inset is not None:
            self.inset.close()
        self.renderer.close()

    # ------------------------------------------------------------ physics
    def grip_position(self) -> np.ndarray:
        """World position (x, y, z) in metres of the gripper's grip site, shape (3,)."""
        return self.data.site_xpos[self._grip_site].copy()

    def _mocap_target(self, grip_xyz: np.ndarray) -> np.ndarray:
        # The weld holds the gripper link where the mocap is; the grip site hangs 0.02 m below it.
        return grip_xyz + np.array([0.0, 0.0, 0.02])

    def reset(self, start: Cell) -> None:
        """Put the arm at rest as FetchReach does, then hold the gripper over ``start``."""
        mj, m, d = self._mujoco, self.model, self.data
        mj.mj_resetData(m, d)
        for name, value in INITIAL_QPOS.items():
            d.qpos[m.joint(name).qposadr[0]] = value
        m.eq_data[:, :7] = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]  # FetchEnv's reset_mocap_welds
        mj.mj_forward(m, d)
        x, y = cell_centre(start, self.study.grid_size)
        d.mocap_pos[0] = self._mocap_target(np.array([x, y, self.hover_z]))
        d.mocap_quat[0] = GRIPPER_QUAT
        self._advance_to(d.time + SETTLE_S)

    def _advance_to(self, time_s: float, target=None, t0: float = 0.0) -> None:
        """Step physics until ``data.time`` is ``time_s`` (to the nearest 2 ms timestep).

        ``target(t)`` gives the grip position ``t`` seconds after ``t0``; the mocap
        follows it, updated every :data:`SUBSTEPS_PER_TARGET` timesteps (10 ms): smooth
        to the eye and five times fewer Python calls than every step.
        """
        mj, m, d = self._mujoco, self.model, self.data
        remaining = round((time_s - d.time) / m.opt.timestep)
        while remaining > 0:
            chunk = min(SUBSTEPS_PER_TARGET, remaining)
            if target is not None:
                d.mocap_pos[0] = self._mocap_target(target(d.time + chunk * m.opt.timestep - t0))
            mj.mj_step(m, d, nstep=chunk)
            d.qpos[self._finger_qpos] = 0.0  # the gripper stays closed, as in FetchReach
            remaining -= chunk

    # ------------------------------------------------------------- frames
    def render(self) -> np.ndarray:
        """The current view with its markers and the overview inset (if the study has one),
        uint8 RGB of shape (height, width, 3)."""
        frame = self.render_view()
        return frame if self.inset is None else self.inset.paste(frame)

    def render_view(self) -> np.ndarray:
        """The current view with its markers and without the inset, uint8 RGB (height, width, 3)."""
        self._update_scene()
        return self.renderer.render()

    def segmentation(self) -> np.ndarray:
        """What each pixel of the current view shows, int32 of shape (height, width, 2).

        ``[..., 0]`` is a geom id and ``[..., 1]`` its ``mjtObj`` type (mjOBJ_GEOM);
        the markers are ``(-1, mjOBJ_UNKNOWN)`` and the background ``(-1, -1)``.
        """
        return render_segmentation(self.renderer, self._update_scene)

    def project(self, points: np.ndarray) -> np.ndarray:
        """Pixel coordinates ``(u, v)`` of world points in the current view, (n, 3) m -> (n, 2) px
        (see :class:`Projection`)."""
        return self._projection(points)

    def _update_scene(self) -> None:
        self.renderer.update_scene(self.data, camera=self.camera)
        self._add_markers()

    def _add_markers(self) -> None:
        """Append the start cell's outline and the gripper's shadow to the scene about to be rendered."""
        n = self.study.grid_size
        cell = grid_cell_size(n)
        z = TABLE_TOP_Z + GRID_THICKNESS_M
        box, cylinder = self._mujoco.mjtGeom.mjGEOM_BOX, self._mujoco.mjtGeom.mjGEOM_CYLINDER
        cx, cy = cell_centre(self._start, n)
        w = START_OUTLINE_FRACTION * cell
        half = cell / 2 - w / 2  # the outline lies just inside the cell's edges
        for dx, dy, sx, sy in ((half, 0, w / 2, cell / 2), (-half, 0, w / 2, cell / 2),
                               (0, half, cell / 2 - w, w / 2), (0, -half, cell / 2 - w, w / 2)):
            self._add_geom(box, [sx, sy, 0.0004], [cx + dx, cy + dy, z + 0.0004], START_OUTLINE_RGBA)
        gx, gy, _ = self.grip_position()
        self._add_geom(cylinder, [SHADOW_RADIUS_FRACTION * cell, 0.0002, 0.0],
                       [gx, gy, z + 0.0012], SHADOW_RGBA)

    def _add_geom(self, geom_type, size, pos, rgba) -> None:
        scene = self.renderer.scene
        if scene.ngeom >= scene.maxgeom:
            raise RenderError("the MuJoCo scene has no room for the video's markers")
        geom = scene.geoms[scene.ngeom]
        self._mujoco.mjv_initGeom(geom, geom_type, np.asarray(size, dtype=float), np.asarray(pos, dtype=float),
                                  np.eye(3).flatten(), np.asarray(rgba, dtype=np.float32))
        geom.category = self._mujoco.mjtCatBit.mjCAT_DECOR
        geom.objtype, geom.objid = self._mujoco.mjtObj.mjOBJ_UNKNOWN, -1
        geom.segid = scene.ngeom  # as mjv_updateScene numbers its geoms, so segmentation can tell it apart
        scene.ngeom += 1

    def play(self, cells: Sequence[Cell], timing: ClipTiming,
             touch: bool = True) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Frames of one clip along ``cells``: yields ``(frame (h, w, 3) uint8, grip position (3,) m)``.

        Yields exactly ``timing.n_frames(len(cells) - 1)`` frames, each showing the
        scene at the end of its 1/fps interval. The stills are held frames: the arm
        is at rest there (it moves < 0.01 mm), so the start still repeats the first
        frame and the end still repeats the last frame of the last action, and only
        the frames of the actions are rendered. ``touch=False`` keeps the gripper at its
        hover height at the end too (the teach mode's move atlas, whose moves must join).
        """
        n = self.study.grid_size
        self.reset(cells[0])
        clip_start = self.data.time
        segments = timing.segments(len(cells) - 1)
        still = self.render(), self.grip_position()
        for _ in range(timing.start_frames):
            yield still
        last = len(cells) - 2
        for k, ((a, b), (seg_start, seg_end)) in enumerate(zip(zip(cells, cells[1:]), segments)):
            start = np.array([*cell_centre(a, n), self.hover_z])
            end_z = self.touch_z if touch and k == last and tuple(b) in self._object_cells else self.hover_z
            end = np.array([*cell_centre(b, n), end_z])
            path = _MinimumJerk(start, end, MOVE_FRACTION * (seg_end - seg_start))
            t0 = clip_start + seg_start
            self._advance_to(t0)
            for m in range(1, timing.action_frames + 1):
                self._advance_to(t0 + m / timing.fps, path, t0)
                still = self.render(), self.grip_position()
                yield still
        for _ in range(timing.end_frames):
            yield still


class _MinimumJerk:
    """Position along the straight line ``start → end`` at time t with a minimum-jerk profile."""

    def __init__(self, start: np.ndarray, end: np.ndarray, duration: float):
        self.start, self.end, self.duration = start, end, duration

    def __call__(self, t: float) -> np.ndarray:
        u = min(max(t / self.duration, 0.0), 1.0)
        s = u**3 * (10 - 15 * u + 6 * u**2)
        return self.start + s * (self.end - self.start)
