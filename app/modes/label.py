"""The label mode (the paper's study): every participant labels every move of the study's clips.

Its page is ``templates/study.html``; its endpoints are the labels, the comprehension
check, the clips' playback failures, its completion and the dashboard's replay of the
labels through the pretrained classifiers.
"""

from __future__ import annotations

from app.api.routes import checks, labels, replay, sessions
from app.modes.base import Page, Panel, StudyMode
from app.modes.crowd import CrowdOptions, send_crowd
from app.services.study import RunningStudy
from pipeline.study import StudyDefinition, default_study_path


def page_config(rs: RunningStudy, _runtime: None) -> dict:
    """The labelling page's own config: contract B's public study and the number of moves to label."""
    return {"study": rs.public, "n_actions": rs.n_actions}


def run_crowd(options: CrowdOptions, study: StudyDefinition) -> str:
    """Synthetic participants label every move of their clip order (pipeline.crowd's noise model, or
    the teacher model ``options.teacher``; practice and catch moves answered as told) and complete;
    the summary line."""
    from pipeline.crowd import draw_crowd, draw_teacher_crowd
    from pipeline.teacher import make_teacher

    if options.teacher is not None:
        return teacher_crowd(options, study, draw_teacher_crowd(study, options.participants, make_teacher(options.teacher),
                                                                options.seed))
    crowd = draw_crowd(study, options.participants, options.accuracy, options.seed)
    runs = send_labels(options, study, lambda i, j: "good" if crowd.good[i, j] else "bad", crowd.response_ms)
    return crowd_summary(options, study, crowd, runs)


def send_labels(options: CrowdOptions, study: StudyDefinition, label, response_ms) -> list:
    """Send the crowd whose participant i labels analysed action j ``label(i, j)`` in
    ``response_ms[i, j]`` ms (practice and catch moves: as told, in the participant's median time)."""
    import numpy as np

    index = {(la.clip, la.step): j for j, la in enumerate(study.labelled_actions())}
    # practice and catch moves: the simulated crowd is attentive (it answers them as told)
    checks = {(la.clip, la.step): la.expected_label for la in study.shown_actions() if la.role != "main"}
    comprehension = study.checks.comprehension

    def answers(i: int):
        def answer(clip: int, step: int) -> tuple[str, int]:
            if (clip, step) in checks:
                return checks[(clip, step)], int(np.median(response_ms[i]))
            j = index[(clip, step)]
            return label(i, j), int(response_ms[i, j])
        return answer

    def same_clips(info: dict) -> None:
        server_steps = {int(c["index"]): len(c.get("steps", [])) for c in info.get("clips", [])}
        ours = {clip: len(path.cells) - 1 for clip, path in enumerate(study.paths)}
        if server_steps != ours:
            raise ValueError(f"the server's clips {server_steps} differ from study {study.id!r}'s {ours}")

    return send_crowd(options, study, check=same_clips, answers=answers,
                      comprehension=comprehension.correct if comprehension is not None else None)


def teacher_crowd(options: CrowdOptions, study: StudyDefinition, crowd) -> str:
    """Send a teacher model's crowd (pipeline.crowd.TeacherCrowdLabels: "not sure" where it is
    silent); the summary line."""
    text = {1: "good", -1: "bad", 0: "not_sure"}
    silent = int((crowd.answer == 0).sum())
    if silent and not study.allow_not_sure:  # the server would refuse them; a guess would be another model
        raise ValueError(f"simulate-crowd: teacher {crowd.teacher.name} is silent on {silent} analysed moves, and study "
                         f"{study.id!r} does not allow \"not sure\" (set allow_not_sure = true in a copy of its TOML)")
    runs = send_labels(options, study, lambda i, j: text[int(crowd.answer[i, j])], crowd.response_ms)
    stored = sum(len(r.acknowledged) for r in runs)
    return (f"simulate-crowd: {options.participants} participants completed, {stored} labels stored by {options.url} "
            f"as teacher {crowd.teacher.describe()}; {int((crowd.answer == 0).sum())} analysed moves answered not sure, "
            f"realised accuracy {crowd.realised_accuracy():.4f} against the true-goal oracle over the others")


def crowd_summary(options: CrowdOptions, study: StudyDefinition, crowd, runs: list) -> str:
    """simulate-crowd's line: the labels the server acknowledged (= stored, the practice and catch
    moves included) and the realised accuracy over the analysed moves that were sent."""
    import numpy as np

    index = {(la.clip, la.step): j for j, la in enumerate(study.labelled_actions())}
    sent = np.zeros(crowd.good.shape, dtype=bool)
    for r in runs:
        for key in r.acknowledged.keys() & index.keys():
            sent[r.index, index[key]] = True
    stored = sum(len(r.acknowledged) for r in runs)
    agree = crowd.good == crowd.oracle_good[None, :]
    m = crowd.model
    return (f"simulate-crowd: {options.participants} participants completed, {stored} labels stored by "
            f"{options.url} ({int(sent.sum())} of analysed moves, {stored - int(sent.sum())} practice and catch); "
            f"realised accuracy {agree[sent].mean():.4f} against the true-goal oracle over the analysed moves "
            f"(target {options.accuracy}; model: told-goal fraction {m.told_fraction:.3f}, flip probability "
            f"{m.flip_probability:.3f})")


LABEL = StudyMode(
    name="label",
    page=Page(template="study.html", config=page_config),
    routers=(labels.router, checks.router, sessions.label_router, replay.router),
    completion_path="/api/complete",
    completion_rule="every move of the participant's clip order has a committed label "
                    "(or the comprehension check screened the participant out)",
    panel=Panel(template="admin/_replay.html", build=replay.replay_panel),
    example_study=default_study_path(),
    crowd=run_crowd,
)
