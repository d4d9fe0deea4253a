"""The teach mode: each participant teaches their own learner live (docs/teach/index.md).

Its page is ``templates/teach.html``; besides the clips it renders the move atlas (every
move from every cell, app.rendering.atlas), which the server mounts at ``/atlas``; its
runtime holds the study's plan and the learners in memory (app.services.teach).
"""

from __future__ import annotations

from app.api.routes import teach
from app.modes.base import Page, Panel, RenderStep, StudyMode
from app.rendering.atlas import MoveAtlas, ensure_atlas, find_atlas, write_placeholder_atlas
from app.services.teach import TeachRuntime, teach_page_config
from pipeline.study import default_study_path


def atlas_summary(atlas: MoveAtlas) -> str:
    return f"{len(atlas.manifest['cells'])} cells x {len(atlas.manifest['actions'])} moves"


TEACH = StudyMode(
    name="teach",
    page=Page(template="teach.html", config=lambda _rs, runtime: teach_page_config(runtime)),
    routers=(teach.router, teach.admin_router),
    completion_path="/api/teach/complete",
    completion_rule="every taught episode of the participant's learner is answered",
    panel=Panel(template="admin/_teach.html", build=teach.teach_panel),
    example_study=default_study_path().with_name("paper-teach.toml"),
    render=RenderStep(name="move atlas", url="/atlas", ensure=ensure_atlas, find=find_atlas,
                      placeholder=write_placeholder_atlas, summary=atlas_summary),
    runtime=TeachRuntime,
)
