"""The renderer's one domain error."""

from __future__ import annotations


class RenderError(ValueError):
    """Videos cannot be rendered here (no offscreen GL, no encoder, bad size); one-line message."""
