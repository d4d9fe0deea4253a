"""The compare mode: participants choose the better of two clips of the robot (docs/compare/index.md).

Its page is ``templates/compare.html``; its clips are sequences of the move atlas's segments
(the teach mode's, rendered by the same step and mounted at ``/atlas``), so nothing is
rendered per pair; its runtime holds the study's plan (pipeline.compare) and the atlas.
"""

from __future__ import annotations

from app.api.routes import checks, compare
from app.modes.base import Page, Panel, StudyMode
from app.modes.crowd import CrowdOptions, send_crowd
from app.modes.teach import TEACH
from app.services.compare import CompareRuntime, compare_page_config
from pipeline.study import StudyDefinition, default_study_path


def run_crowd(options: CrowdOptions, study: StudyDefinition) -> str:
    """Synthetic comparers (pipeline.compare_crowd: Boltzmann-rational at the stated accuracy) answer
    every pair to the end; the summary line."""
    from pipeline.compare import plan_for
    from pipeline.compare_crowd import boltzmann_crowd

    if options.participants < 1:
        raise ValueError(f"--participants must be at least 1, got {options.participants}")
    if options.teacher is not None:  # the teacher models judge single moves, not pairs of clips
        raise ValueError("--teacher: the compare mode's comparers have their own model (pass --accuracy)")
    plan = plan_for(study)
    crowd = boltzmann_crowd(plan, options.participants, options.accuracy, options.seed)
    agreeing, answered = [0] * options.participants, [0] * options.participants

    def compare_answers(i: int):
        def answer(pair: dict) -> tuple[str, int]:
            choice, ms, agrees = crowd[i].answer(pair["left"]["key"], pair["right"]["key"])
            answered[i] += 1
            agreeing[i] += agrees
            return choice, ms
        return answer

    comprehension = study.checks.comprehension
    send_crowd(options, study, compare_answers=compare_answers,
               comprehension=comprehension.correct if comprehension is not None else None)
    total = sum(answered)
    return (f"simulate-crowd: {options.participants} participants compared every pair, {total} answers sent to "
            f"{options.url}; realised accuracy {sum(agreeing) / max(1, total):.4f} against the true reward's "
            f"preference (target {options.accuracy}; Boltzmann-rational, beta {crowd[0].beta:.3f})")


COMPARE = StudyMode(
    name="compare",
    page=Page(template="compare.html", config=lambda _rs, runtime: compare_page_config(runtime)),
    # the comprehension check is the labelling mode's own (app.services.checks), with its screen-out
    routers=(compare.router, compare.admin_router, checks.router),
    completion_path="/api/compare/complete",
    completion_rule="every pair of the participant's session (practice, main and catch) is answered "
                    "(or the comprehension check screened the participant out)",
    panel=Panel(template="admin/_compare.html", build=compare.compare_panel),
    example_study=default_study_path().with_name("paper-compare.toml"),
    render=TEACH.render,
    runtime=CompareRuntime,
    crowd=run_crowd,
)
