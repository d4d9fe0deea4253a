import numpy as np
import pytest

from pipeline.clear import CLEARConfig
from pipeline.engine import AgentSpec, agent_stream, run_batch
from pipeline.task import ReachTask
from pipeline.teacher import static_p_star


def test_result_shapes_and_progress():
    calls = []
    agents = [AgentSpec("q"), AgentSpec("clear"), AgentSpec("ps", C=0.9)]
    result = run_batch(ReachTask(grid=4), agents, 2, 5, 0, progress=calls.append)
    assert result.returns.shape == (3, 2, 5) and result.returns.dtype == np.float64
    assert result.feedback_given.shape == (3, 2) and result.p_star.shape == (3,)
    assert list(result.classifiers) == [1] and result.classifiers[1].n_models == 2
    assert sum(calls) == 3 * 2 * 5  # agent-episodes


def test_returns_are_sums_of_rewards():
    task = ReachTask(grid=4)
    result = run_batch(task, [AgentSpec("q")], 3, 20, 5)
    steps = task.n_steps
    # Every return is k·10 + m·0.1 - (steps - k - m)·0.1 for some counts k, m.
    lowest, highest = steps * task.step_reward, steps * task.goal_reward
    assert np.all(result.returns >= lowest - 1e-9) and np.all(result.returns <= highest + 1e-9)


def test_the_teacher_is_always_right_when_the_distractor_is_the_goal():
    task = ReachTask(grid=5, distractor=(4, 4))
    result = run_batch(task, [AgentSpec("q"), AgentSpec("ps", C=static_p_star(task))], 2, 10, 0)
    np.testing.assert_array_equal(result.p_star, [1.0, 1.0])
    assert np.all(result.feedback_given > 0)


def test_measured_p_star_is_near_the_feedback_rate_share():
    task = ReachTask(grid=5, distractor=(0, 0))
    result = run_batch(task, [AgentSpec("q")], 4, 20, 0, feedback_rate=0.8)
    steps = 4 * 20 * task.n_steps
    assert 0.75 < result.feedback_given.sum() / steps < 0.85
    assert 0.3 < result.p_star[0] < 0.9
    assert run_batch(task, [AgentSpec("q")], 2, 5, 0, feedback_rate=0.0).feedback_given.sum() == 0


def test_a_fifty_by_fifty_grid_runs():
    task = ReachTask(grid=50, distractor=(0, 49))
    result = run_batch(task, [AgentSpec("q"), AgentSpec("clear", clear=CLEARConfig(features="raw"))], 2, 3, 0)
    assert result.returns.shape == (2, 2, 3) and np.all(np.isfinite(result.returns))


def test_streams_depend_on_run_and_settings_only():
    a = agent_stream(1, 0, AgentSpec("ps", C=0.25)).random(3)
    np.testing.assert_array_equal(a, agent_stream(1, 0, AgentSpec("ps", C=0.25)).random(3))
    assert not np.array_equal(a, agent_stream(1, 1, AgentSpec("ps", C=0.25)).random(3))
    assert not np.array_equal(a, agent_stream(1, 0, AgentSpec("ps", C=0.75)).random(3))
    # Settings a kind does not use do not change its stream.
    assert AgentSpec("q", C=0.1).stream_key == AgentSpec("q").stream_key


@pytest.mark.parametrize("call, message", [
    (lambda: run_batch(ReachTask(grid=4), [], 1, 1, 0), "no agents"),
    (lambda: run_batch(ReachTask(grid=4), [AgentSpec()], 0, 1, 0), "runs and episodes"),
    (lambda: run_batch(ReachTask(grid=4), [AgentSpec()], 1, 1, 0, feedback_rate=2.0), "feedback_rate"),
    (lambda: AgentSpec("ps", C=-0.1), "C must be in"),
    (lambda: AgentSpec("sarsa"), "agent kind"),
])
def test_bad_arguments_raise(call, message):
    with pytest.raises(ValueError, match=message):
        call()
