import numpy as np
import pytest

from pipeline.actions import ACTIONS
from pipeline.engine import AgentSpec, run_batch
from pipeline.task import ReachTask
from pipeline.teacher import (
    TEACHERS,
    BoltzmannTeacher,
    CrowdTeacher,
    MistakeTeacher,
    MyopicTeacher,
    PaperTeacher,
    SkipTeacher,
    make_teacher,
    oracle_feedback,
    static_p_star,
    teacher_answer,
    teacher_feedback,
    true_feedback,
    value_gap,
)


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


def test_static_p_star_of_a_teacher_model_is_its_share_of_right_answers():
    task = ReachTask(grid=5, distractor=(0, 0))
    assert static_p_star(task, PaperTeacher(), 0.8) == static_p_star(task)  # the paper's p*, bit for bit
    assert static_p_star(task, MistakeTeacher(error=0.3), 0.5) == pytest.approx(0.7)
    assert static_p_star(task, CrowdTeacher(a=6.0, b=2.0)) == pytest.approx(0.75)
    assert static_p_star(task, SkipTeacher(horizon=-1)) == 0.5  # silent everywhere
    myopic = static_p_star(task, MyopicTeacher(horizon=1))
    assert 0.5 < myopic < 1.0  # right near the goal, at chance beyond



# --- teacher models beyond the paper's ---------------------------------------------------------

def test_the_paper_teacher_is_the_oracle_of_the_distractor_at_the_feedback_rate():
    task = ReachTask(grid=5, distractor=(0, 4))
    tables = PaperTeacher().tables(task, 0.8)
    np.testing.assert_array_equal(tables.verdict, teacher_feedback(task))
    assert (tables.speak == 0.8).all() and (tables.correct == 1.0).all()
    # speaks iff u < 0.8, and then always its verdict
    assert teacher_answer(tables, 3, 2, 0.79) == tables.verdict[3, 2] and teacher_answer(tables, 3, 2, 0.8) == 0


def test_an_answer_is_right_with_probability_correct_times_accuracy():
    task = ReachTask(grid=5, distractor=(0, 4))
    tables = make_teacher("mistake:error=0.25").tables(task, 0.8)
    u = (np.arange(10_000) + 0.5) / 10_000
    answers = np.array([teacher_answer(tables, 7, 4, x) for x in u])
    assert (answers != 0).mean() == pytest.approx(0.8)
    assert (answers[answers != 0] == tables.verdict[7, 4]).mean() == pytest.approx(0.75)
    halved = np.array([teacher_answer(tables, 7, 4, x, accuracy=0.5) for x in u])
    assert (halved[halved != 0] == tables.verdict[7, 4]).mean() == pytest.approx(0.375)


def test_a_mistake_teachers_measured_accuracy_is_one_minus_its_error():
    task = ReachTask(grid=5, distractor=(0, 4))
    batch = run_batch(task, [AgentSpec("q")], runs=20, episodes=20, seed=3, teacher=make_teacher("mistake:error=0.3"))
    assert batch.feedback_agreeing.sum() / batch.feedback_given.sum() == pytest.approx(0.7, abs=0.02)


def test_a_crowd_pairs_its_participants_across_learners_and_draws_from_its_beta():
    crowd = CrowdTeacher(a=8, b=2)
    runs = np.arange(4000)
    accuracy = crowd.run_accuracy(5, runs)
    assert accuracy.mean() == pytest.approx(0.8, abs=0.01) and accuracy.std() == pytest.approx(0.1206, abs=0.01)
    np.testing.assert_array_equal(crowd.run_accuracy(5, runs[10:20]), accuracy[10:20])  # the run decides, not the chunk
    task = ReachTask(grid=5, distractor=(0, 4))
    batch = run_batch(task, [AgentSpec("q"), AgentSpec("q")], runs=3, episodes=10, seed=1, teacher=crowd)
    np.testing.assert_array_equal(batch.feedback_agreeing[0], batch.feedback_agreeing[1])  # same uniforms, same participant


def test_the_boltzmann_teacher_is_right_by_the_logistic_of_its_value_gap():
    task = ReachTask(grid=5, distractor=(0, 4))
    tables = BoltzmannTeacher(beta=4.0).tables(task, 0.8)
    np.testing.assert_allclose(tables.correct, 1 / (1 + np.exp(-4.0 * np.abs(value_gap(task)))))
    gap = value_gap(task)
    assert ((gap > 0) == (tables.verdict == 1)).mean() > 0.6  # the unique best action is what the oracle calls good
    assert (tables.correct[gap == 0] == 0.5).all()


def test_skip_and_equal_stay_silent_where_they_should_and_myopic_guesses_beyond_its_horizon():
    task = ReachTask(grid=9, distractor=(0, 8))
    far = np.abs(task.outcome_cells - np.asarray(task.goal_cell)).max(axis=2) > 2
    assert (make_teacher("skip:horizon=2").tables(task, 0.8).speak[far] == 0).all()
    assert (make_teacher("myopic:horizon=2").tables(task, 0.8).correct[far] == 0.5).all()
    equal = make_teacher("equal:tolerance=0.05").tables(task, 0.8)
    assert (equal.speak[np.abs(value_gap(task)) <= 0.05] == 0).all() and (equal.speak == 0.8).any()


def test_every_teacher_has_a_name_and_a_cited_docstring():
    assert list(TEACHERS) == ["paper", "mistake", "myopic", "skip", "equal", "boltzmann", "crowd"]
    for name, model in TEACHERS.items():
        assert model.name == name and model.__doc__ and make_teacher(name).describe()["name"] == name


@pytest.mark.parametrize("text, message", [("oracle", "unknown teacher"), ("mistake:eror=0.1", "no parameter"),
                                           ("mistake:error=x", "not a number"), ("mistake:error=2", "outside")])
def test_bad_teacher_names_and_parameters_are_one_line_errors(text, message):
    with pytest.raises(ValueError, match=message):
        make_teacher(text)
