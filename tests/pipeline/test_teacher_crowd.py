"""simulate-crowd's teacher-model participants: on the study's labelled actions (label mode) and on
live moves (teach mode), each model's answers have the property that defines it, from its tables."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.crowd import draw_teacher_crowd, teacher_task
from pipeline.study import load_study
from pipeline.teach_crowd import TeacherParticipant
from pipeline.teacher import goal_distance, make_teacher, teacher_feedback, true_feedback, value_gap

STUDY = load_study()
TASK = teacher_task(STUDY)
ACTIONS = STUDY.labelled_actions()
S = np.array([TASK.state_index(la.state) for la in ACTIONS])
A = np.array([la.action for la in ACTIONS])
TRUE = true_feedback(TASK)[S, A]
N = 300


def crowd(text: str, seed: int = 0) -> np.ndarray:
    """``(N, 12)`` the answers (+1, -1, 0) of N participants of teacher ``text``."""
    return draw_teacher_crowd(STUDY, N, make_teacher(text), seed).answer


def test_the_paper_teacher_answers_every_move_toward_the_told_object():
    assert TASK.distractor == STUDY.objects_cell(STUDY.told_goal)
    assert (crowd("paper") == teacher_feedback(TASK)[S, A]).all()


def test_the_mistake_teacher_flips_at_its_error_rate():
    assert (crowd("mistake:error=0") == TRUE).all() and (crowd("mistake:error=1") == -TRUE).all()
    assert (crowd("mistake:error=0.3") != TRUE).mean() == pytest.approx(0.3, abs=0.03)


def test_the_myopic_teacher_is_right_near_the_goal_and_at_chance_beyond():
    near = goal_distance(TASK)[S, A] <= 1
    assert near.any() and (~near).any()  # the study's actions have both
    answers = crowd("myopic:horizon=1")
    assert (answers[:, near] == TRUE[near]).all()
    assert (answers[:, ~near] == TRUE[~near]).mean() == pytest.approx(0.5, abs=0.05)


def test_the_skip_teacher_says_not_sure_exactly_beyond_its_horizon():
    far = goal_distance(TASK)[S, A] > 1
    answers = crowd("skip:horizon=1")
    assert (answers[:, far] == 0).all() and (answers[:, ~far] == TRUE[~far]).all()


def test_the_equal_teacher_says_nothing_where_values_are_equal():
    tied = np.abs(value_gap(TASK)[S, A]) <= 0.05
    assert tied.any() and (~tied).any()
    answers = crowd("equal")
    assert (answers[:, tied] == 0).all() and (answers[:, ~tied] == TRUE[~tied]).all()


def test_the_boltzmann_teacher_errs_on_near_ties_and_not_on_clear_gaps():
    gap = np.abs(value_gap(TASK)[S, A])
    right = (crowd("boltzmann") == TRUE).mean(axis=0)
    assert right[gap == 0].mean() == pytest.approx(0.5, abs=0.06)
    assert (right[gap > 0.9] > 0.99).all()


def test_each_crowd_participant_is_right_at_their_own_beta_accuracy():
    drawn = draw_teacher_crowd(STUDY, N, make_teacher("crowd:a=2,b=2"), 5)
    assert drawn.accuracy.std() > 0.15  # Beta(2, 2): sd 0.22, participants differ
    assert drawn.accuracy.tolist() == make_teacher("crowd:a=2,b=2").run_accuracy(5, np.arange(N)).tolist()
    right = (drawn.answer == TRUE).mean(axis=1)
    assert np.corrcoef(drawn.accuracy, right)[0, 1] > 0.7


def test_the_same_seed_gives_the_same_crowd_and_another_seed_another():
    a, b = draw_teacher_crowd(STUDY, 20, make_teacher("mistake:error=0.3"), 9), draw_teacher_crowd(
        STUDY, 20, make_teacher("mistake:error=0.3"), 9)
    assert (a.answer == b.answer).all() and (a.response_ms == b.response_ms).all()
    assert not (draw_teacher_crowd(STUDY, 20, make_teacher("mistake:error=0.3"), 10).answer == a.answer).all()


def test_a_teaching_participant_answers_as_its_model_whatever_the_order():
    skip, tables = make_teacher("skip:horizon=1"), make_teacher("skip:horizon=1").tables(TASK, 1.0)
    moves = [(la.state, la.action) for la in ACTIONS]
    said = [TeacherParticipant(skip, tables, TASK, 3, 0).answer(cell, a)[0] for cell, a in moves]
    far = goal_distance(TASK)[S, A] > 1
    assert [s for s, f in zip(said, far) if f] == ["none"] * int(far.sum())
    assert [s for s, f in zip(said, far) if not f] == ["good" if t == 1 else "bad" for t in TRUE[~far]]
    # participant i's answers depend on its seed and index only, not on the other participants
    crowd_of = {i: TeacherParticipant(skip, tables, TASK, 3, i) for i in (2, 1, 0)}
    alone = TeacherParticipant(skip, tables, TASK, 3, 0)
    for cell, a in moves:
        crowd_of[1].answer(cell, a)
        assert crowd_of[0].answer(cell, a) == alone.answer(cell, a)
