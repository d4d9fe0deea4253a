"""The record a study mode is: everything that differs between modes, as fields.

``pipeline.study`` validates ``mode`` in the study TOML; the server looks the record up
once (:func:`app.modes.mode_of`) and asks it, instead of testing the string: which page
``/study`` shows, what ``serve`` and ``render`` render besides the clips, which routers
the app mounts, which panel the dashboard shows and what ``simulate-crowd`` runs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from fastapi import APIRouter, Request

from app.modes.crowd import CrowdOptions
from app.services.study import RunningStudy
from pipeline.study import StudyDefinition


class Assets(Protocol):
    """What a mode renders besides the clips (the teach mode's move atlas): a directory of files."""

    @property
    def directory(self) -> Path: ...

    @property
    def manifest(self) -> dict: ...

    @property
    def fresh(self) -> bool:
        """True iff this call rendered it."""


@dataclass(frozen=True)
class RenderStep:
    """What ``serve`` and ``render`` make for a mode besides the clips, and where the server finds it.

    ``ensure(study, media_root, progress=, width=, height=, fps=, force=)`` renders what is
    missing (cached like the clips); ``find(study, media_root)`` is the newest rendered one
    or None; ``placeholder(study, media_root)`` writes solid-colour stand-ins (no MuJoCo).
    The server mounts ``directory`` at ``url``.
    """

    #: what it is, for messages ("move atlas")
    name: str
    #: the URL path the server serves its directory under ("/atlas")
    url: str
    ensure: Callable[..., Assets]
    find: Callable[[StudyDefinition, Path], Assets | None]
    placeholder: Callable[[StudyDefinition, Path], Assets]
    #: one line for ``render``'s output, e.g. "36 cells x 4 moves"
    summary: Callable[[Assets], str]


@dataclass(frozen=True)
class Page:
    """The participant page ``/study`` shows for a mode.

    ``config(rs, runtime)`` is the mode's part of the page's JSON config; the route adds
    who the participant is (the platform record's ``page_identity``), the same for every mode.
    """

    template: str
    config: Callable[[RunningStudy, Any], dict]


@dataclass(frozen=True)
class Panel:
    """The mode's panel of the admin dashboard: ``build(request, include_debug)`` gives the
    dict that ``template`` (included by templates/admin/dashboard.html) reads as ``panel``."""

    template: str
    build: Callable[[Request, bool], dict]


@dataclass(frozen=True)
class StudyMode:
    """One study mode: what the server, the commands and the dashboard do for it.

    A study's ``mode`` names one of these (:data:`app.modes.MODES`). Every field is the
    mode's own; code that needs one asks the record.
    """

    #: the value of ``mode`` in the study TOML
    name: str
    page: Page
    #: the routers the app mounts for this mode only; the other modes' endpoints answer 404
    routers: tuple[APIRouter, ...]
    #: the participant endpoint that gives the completion code, and the rule it keeps
    completion_path: str
    completion_rule: str
    panel: Panel
    #: the shipped study TOML of this mode (the manual's HTTP API reference is built from it)
    example_study: Path
    #: ``crowd(options, study)``: the synthetic crowd ``simulate-crowd`` sends through a running
    #: server (app.modes.crowd.send_crowd); returns the line it prints
    crowd: Callable[[CrowdOptions, StudyDefinition], str]
    #: what is rendered besides the clips, or None
    render: RenderStep | None = None
    #: ``runtime(rs, assets)``: the state the mode's endpoints share in a server process, or None
    runtime: Callable[[RunningStudy, Any], Any] | None = None
