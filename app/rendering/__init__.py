"""Offscreen MuJoCo videos of the Fetch robot for a study (``ensure_rendered``).

See :mod:`app.rendering.scene` for the scene and the cell ↔ table mapping,
:mod:`app.rendering.inset` for the live overview of the whole robot in every frame,
:mod:`app.rendering.gl` for the choice of OpenGL backend, :mod:`app.rendering.encode`
for the video formats and :mod:`app.rendering.cache` for the cache.
"""

from app.rendering.cache import RENDERER_VERSION, RenderedStudy, ensure_rendered, media_directory
from app.rendering.errors import RenderError

__all__ = ["RENDERER_VERSION", "RenderError", "RenderedStudy", "ensure_rendered", "media_directory"]
