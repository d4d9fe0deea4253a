"""The teach mode: each participant teaches their own learner live (docs/teach/index.md).

Its page is ``templates/teach.html``: the labelling page's consent, guide picture, comprehension
check (with its screen-out) and progress bar, then the moves and, between rounds, the chart (shown
only when participants are told the rewarded goal: docs/teach/told-goal.md). Besides the clips it renders the move atlas (every
move from every cell, app.rendering.atlas), which the server mounts at ``/atlas``; its
runtime holds the study's plan and the learners in memory (app.services.teach).
"""

from __future__ import annotations

from app.api.routes import checks, teach
from app.modes.base import Assets, Page, Panel, RenderStep, StudyMode
from app.modes.crowd import CrowdOptions, send_crowd
from app.rendering.atlas import ensure_atlas, find_atlas, write_placeholder_atlas
from app.services.teach import TeachRuntime, teach_page_config
from pipeline.study import StudyDefinition, default_study_path


def atlas_summary(atlas: Assets) -> str:
    """A move atlas's size, for ``render``'s output."""
    return f"{len(atlas.manifest['cells'])} cells x {len(atlas.manifest['actions'])} moves"


def run_crowd(options: CrowdOptions, study: StudyDefinition) -> str:
    """Synthetic participants each teach their own learner to the end (pipeline.teach_crowd,
    the same noise model as the label mode's crowd, or the teacher model ``options.teacher``);
    the summary line."""
    from pipeline.crowd import crowd_model, teacher_task
    from pipeline.teach import plan_for
    from pipeline.teach_crowd import TeacherParticipant, TeachingParticipant
    from pipeline.teacher import make_teacher, true_feedback

    if options.participants < 1:
        raise ValueError(f"--participants must be at least 1, got {options.participants}")
    if study.teach is None:  # pipeline.study gives every teach-mode study its [teach] settings
        raise ValueError(f"study {study.id!r} is not in the teach mode")
    task = plan_for(study.teach, study.grid_size, study.start, study.goal, study.distractor,
                    study.steps_per_episode).task
    truth = true_feedback(task)
    crowd: list[TeachingParticipant] | list[TeacherParticipant]
    if options.teacher is not None:
        teacher = make_teacher(options.teacher)
        taught = teacher_task(study)
        tables = teacher.tables(taught, 1.0)
        crowd = [TeacherParticipant(teacher, tables, taught, options.seed, i) for i in range(options.participants)]
        said = f"as teacher {teacher.describe()}"
    else:
        model = crowd_model(study, options.accuracy)
        crowd = [TeachingParticipant(model, task, study.objects_cell(study.told_goal), options.seed, i)
                 for i in range(options.participants)]
        said = (f"(target {options.accuracy}; model: told-goal fraction {model.told_fraction:.3f}, flip "
                f"probability {model.flip_probability:.3f})")
    answered = [0] * options.participants
    agreeing = [0] * options.participants
    silent = [0] * options.participants

    def teach_answers(i: int):
        def answer(move: dict) -> tuple[str, int]:
            text, ms = crowd[i].answer(move["state"], move["action"])
            if text != "none":
                answered[i] += 1
                agreeing[i] += (text == "good") == (truth[task.state_index(tuple(move["state"])), move["action"]] == 1)
            silent[i] += text == "none"
            return text, ms
        return answer

    # attentive, as the labelling crowd: they pass the comprehension check first (as the page asks)
    check = study.checks.comprehension
    send_crowd(options, study, teach_answers=teach_answers,
               comprehension=check.correct if check is not None else None)
    total = sum(answered)
    accuracy = f"{sum(agreeing) / total:.4f}" if total else "n/a"
    quiet = f" and {sum(silent)} none" if options.teacher is not None else ""
    return (f"simulate-crowd: {options.participants} participants taught their learners to the end, {total} "
            f"answers{quiet} sent to {options.url}; realised accuracy {accuracy} against the true-goal oracle {said}")


TEACH = StudyMode(
    name="teach",
    page=Page(template="teach.html", config=teach_page_config),
    # the comprehension check is the labelling mode's own (app.services.checks), with its screen-out
    routers=(teach.router, teach.admin_router, checks.router),
    completion_path="/api/teach/complete",
    completion_rule="every taught episode of the participant's learner is answered",
    panel=Panel(template="admin/_teach.html", build=teach.teach_panel),
    example_study=default_study_path().with_name("paper-teach.toml"),
    render=RenderStep(name="move atlas", url="/atlas", ensure=ensure_atlas, find=find_atlas,
                      placeholder=write_placeholder_atlas, summary=atlas_summary),
    runtime=TeachRuntime,
    crowd=run_crowd,
)
