import numpy as np

from pipeline.actions import ACTIONS
from pipeline.task import ReachTask
from pipeline.teacher import oracle_feedback, static_p_star, teacher_feedback, true_feedback


def good_actions(task, table, cell):
    return {ACTIONS[a] for a in np.flatnonzero(table[task.state_index(cell)] == 1)}


def test_single_optimal_action():
    task = ReachTask(grid=3)
    table = oracle_feedback(task, (0, 0))
    assert good_actions(task, table, (2, 2)) == {"SW"}
    assert good_actions(task, table, (1, 0)) == {"W"}


def test_ties_are_all_good():
    task = ReachTask(grid=3)
    # From (0, 1) toward (2, 1): E, SE and NE all reach Chebyshev distance 1.
    assert good_actions(task, oracle_feedback(task, (2, 1)), (0, 1)) == {"E", "SE", "NE"}


def test_at_the_target_staying_and_bumping_the_edge_are_good():
    task = ReachTask(grid=3)
    assert good_actions(task, oracle_feedback(task, (0, 0)), (0, 0)) == {"stay", "SE", "S", "SW", "W", "NW"}


def test_verdicts_are_plus_or_minus_one():
    table = oracle_feedback(ReachTask(), (3, 7))
    assert set(np.unique(table)) == {-1, 1}


def test_teacher_aims_at_the_distractor():
    task = ReachTask(grid=5, distractor=(0, 4))
    np.testing.assert_array_equal(teacher_feedback(task), oracle_feedback(task, (0, 4)))
    np.testing.assert_array_equal(true_feedback(task), oracle_feedback(task, (4, 4)))


def test_static_p_star():
    assert static_p_star(ReachTask(distractor=(14, 14))) == 1.0
    task = ReachTask(grid=3, distractor=(0, 0))
    agree = teacher_feedback(task) == true_feedback(task)
    assert static_p_star(task) == agree[task.start_states].mean()
    near, far = static_p_star(ReachTask(distractor=(13, 14))), static_p_star(ReachTask(distractor=(0, 0)))
    assert 0.5 < far < near < 1.0
