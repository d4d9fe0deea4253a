"""Choosing MuJoCo's offscreen OpenGL backend before MuJoCo creates any context.

MuJoCo reads ``MUJOCO_GL`` once, when ``mujoco`` is imported, so a failed backend
cannot be retried in the same process. Each candidate is therefore probed in a
short subprocess (about a second) that renders one tiny frame; the first that
works is written to ``os.environ["MUJOCO_GL"]`` for this process.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable, Mapping

from app.rendering.errors import RenderError

#: Tried in this order when ``MUJOCO_GL`` is not set.
FALLBACK_ORDER: tuple[str, ...] = ("egl", "osmesa")

INSTALL_HINT = (
    "cannot render offscreen: install Mesa EGL (apt-get install libegl1 libgl1-mesa-dri) "
    "or OSMesa (apt-get install libosmesa6)"
)

_PROBE = (
    "import mujoco\n"
    "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><geom size=\"1\"/></worldbody></mujoco>')\n"
    "r = mujoco.Renderer(m, 16, 16)\n"
    "r.update_scene(mujoco.MjData(m))\n"
    "r.render()\n"
    "r.close()\n"
)

_chosen: str | None = None


def probe_backend(name: str) -> str | None:
    """Render one 16×16 frame with ``MUJOCO_GL=name`` in a subprocess.

    Returns None if it worked, else the last line of the failure.
    """
    env = dict(os.environ, MUJOCO_GL=name)
    env.pop("PYOPENGL_PLATFORM", None)  # mujoco sets it to match MUJOCO_GL
    try:
        done = subprocess.run(
            [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=120
        )
    except subprocess.TimeoutExpired:
        return "timed out"
    if done.returncode == 0:
        return None
    lines = [line for line in done.stderr.strip().splitlines() if line.strip()]
    return lines[-1] if lines else f"exit code {done.returncode}"


def choose_backend(
    environ: Mapping[str, str] = os.environ, probe: Callable[[str], str | None] = probe_backend
) -> str:
    """The backend to use: ``MUJOCO_GL`` if set (and working), else the first of egl, osmesa that works.

    Raises RenderError with a one-line message naming what to install.
    """
    requested = environ.get("MUJOCO_GL", "").strip().lower()
    candidates = (requested,) if requested else FALLBACK_ORDER
    failures = []
    for name in candidates:
        error = probe(name)
        if error is None:
            return name
        failures.append(f"{name}: {error}")
    tried = "; ".join(failures)
    if requested:
        raise RenderError(f"{INSTALL_HINT}, or unset MUJOCO_GL (MUJOCO_GL={requested} failed: {tried})")
    raise RenderError(f"{INSTALL_HINT} (tried {tried})")


def configure_gl() -> str:
    """Choose the backend once per process and export it as ``MUJOCO_GL``; returns its name.

    If ``mujoco`` was imported before, its backend is already fixed (glfw when
    ``MUJOCO_GL`` was unset); it is then only checked.
    """
    global _chosen
    if _chosen is None:
        if "mujoco" in sys.modules and not os.environ.get("MUJOCO_GL", "").strip():
            error = probe_backend("glfw")
            if error is not None:
                raise RenderError(
                    f"{INSTALL_HINT}, and set MUJOCO_GL=egl before anything imports mujoco "
                    f"(mujoco was imported with its default glfw, which failed: {error})"
                )
            _chosen = "glfw"
        else:
            _chosen = choose_backend()
        os.environ["MUJOCO_GL"] = _chosen
    return _chosen
