"""Markdown reports: the report's dict fed to a Jinja2 template.

The numbers are computed by the report's own module; the prose and the tables' layout
live in a template beside the code (``pipeline/templates/*.md.j2``, or a directory the
caller names, e.g. the server's ``templates/``), the way the HTML versions of the same
reports are rendered. Templates are plain text: nothing is escaped, blocks take their
own line (``trim_blocks``, ``lstrip_blocks``) and an undefined name is an error.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jinja2

#: The pipeline's own report templates (shipped as package data).
TEMPLATES = Path(__file__).resolve().parent / "templates"


@functools.cache
def _environment(directory: Path) -> jinja2.Environment:
    return jinja2.Environment(loader=jinja2.FileSystemLoader(directory), undefined=jinja2.StrictUndefined,
                              trim_blocks=True, lstrip_blocks=True, keep_trailing_newline=True, autoescape=False)


def render_markdown(template: str, context: Mapping[str, Any], *, directory: Path = TEMPLATES) -> str:
    """``template`` (a file name in ``directory``) rendered with ``context``: the report's dict plus the
    formatting functions its template calls."""
    return _environment(Path(directory)).get_template(template).render(**context)
