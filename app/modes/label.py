"""The label mode (the paper's study): every participant labels every move of the study's clips.

Its page is ``templates/study.html``; its endpoints are the labels, the comprehension
check, the clips' playback failures, its completion and the dashboard's replay of the
labels through the pretrained classifiers.
"""

from __future__ import annotations

from app.api.routes import checks, labels, replay, sessions
from app.modes.base import Page, Panel, StudyMode
from app.services.study import RunningStudy
from pipeline.study import default_study_path


def page_config(rs: RunningStudy, _runtime: None) -> dict:
    """The labelling page's own config: contract B's public study and the number of moves to label."""
    return {"study": rs.public, "n_actions": rs.n_actions}


LABEL = StudyMode(
    name="label",
    page=Page(template="study.html", config=page_config),
    routers=(labels.router, checks.router, sessions.label_router, replay.router),
    completion_path="/api/complete",
    completion_rule="every move of the participant's clip order has a committed label "
                    "(or the comprehension check screened the participant out)",
    panel=Panel(template="admin/_replay.html", build=replay.replay_panel),
    example_study=default_study_path(),
)
