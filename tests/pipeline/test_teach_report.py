"""The teach report's figures on tiny hand-made sessions, and the teach crowd's noise model."""

from pathlib import Path

import numpy as np
import pytest

from pipeline.crowd import CrowdModel
from pipeline.engine import AgentSpec
from pipeline.teach import TeachLearner, TeachPlan, session_seed
from pipeline.teach_crowd import TeachingParticipant
from pipeline.teach_report import TaughtSession, counterfactual_returns, feedback_quality, pooled_curve, \
    teach_report, teacher_table
from pipeline.task import ReachTask

TASK = ReachTask(grid=6, start=(0, 2), goal=(2, 1), distractor=(2, 3), steps=7)
PLAN = TeachPlan(TASK, AgentSpec("clear"), taught=2, unsupervised_between=1).to_dict()
E, N, NE, SE = 3, 1, 2, 4  # action indices: E (+x), N (+y), NE, SE


def answer(x, y, action, text, decision):
    return {"episode": 1, "step": 0, "state_x": x, "state_y": y, "action": action, "answer": text,
            "decision": decision, "value": 0.0}


def session(name="p", answers=(), episodes=()):
    return TaughtSession(name, "synthetic", "completed", PLAN, 1, list(answers), list(episodes))


def test_feedback_quality_counts_by_hand():
    # From (0, 2) toward the goal (2, 1): SE -> (1, 1) is a closest outcome (good); N -> (0, 3) is not.
    s = session(answers=[
        answer(0, 2, SE, "good", "keep"),      # correct, kept: correct after
        answer(0, 2, N, "good", "invert"),     # wrong, inverted: correct after
        answer(0, 2, N, "bad", "discard"),     # correct, withheld: not judged after
        answer(0, 2, SE, "bad", "keep"),       # wrong, kept: wrong after
        answer(0, 2, E, "none", "add"),        # no answer: not counted, ADD counted
    ])
    q = feedback_quality(s)
    assert (q["good_or_bad"], q["correct_before"], q["kept_or_inverted"], q["correct_after"]) == (4, 2, 3, 2)
    assert q["share_correct_before"] == 0.5 and q["share_correct_after"] == pytest.approx(2 / 3)
    assert q["decisions"] == {"keep": 2, "invert": 1, "add": 1, "discard": 1}
    table = teacher_table(s, TeachPlan(TASK, AgentSpec("q"), 1, 0))
    assert table[TASK.state_index((0, 2)), SE] == 0  # +1 and -1 cancel
    assert table[TASK.state_index((0, 2)), N] == 0
    assert np.count_nonzero(table) == 0
    table = teacher_table(session(answers=[answer(1, 1, E, "good", "keep")] * 2), TeachPlan(TASK, AgentSpec("q"), 1, 0))
    assert table[TASK.state_index((1, 1)), E] == 1 and np.count_nonzero(table) == 1


def test_pooled_curve_over_the_participants_that_got_there():
    returns = np.array([[1.0, 3.0, np.nan], [3.0, 5.0, 7.0]])
    c = pooled_curve(returns)
    assert c["n"] == [2, 2, 1] and c["mean"] == [2.0, 4.0, 7.0]
    assert c["low"][0] < 2.0 < c["high"][0] and c["low"][2] == c["high"][2] == 7.0


def test_the_counterfactual_is_seeded_and_uses_the_answers():
    episodes = [{"episode": e, "taught": e % 2 == 1, "return": float(e)} for e in range(1, 4)]
    moves = [answer(0, 2, a, "good" if a == SE else "bad", "keep") for a in range(9)]
    taught = session(answers=moves + [answer(1, 1, E, "good", "keep")], episodes=episodes)
    a = counterfactual_returns(taught, AgentSpec("ps", C=0.9), runs=4, seed=0)
    assert a.shape == (4, 3) and np.array_equal(a, counterfactual_returns(taught, AgentSpec("ps", C=0.9), 4, 0))
    silent = session(episodes=episodes)
    # without answers the teacher model never speaks: the learner's own stream, no feedback
    quiet = counterfactual_returns(silent, AgentSpec("ps", C=0.9), 4, 0)
    for run in range(4):
        learner = TeachLearner(TeachPlan(TASK, AgentSpec("ps", C=0.9), 3, 0), session_seed(0, f"counterfactual:p:{run}"))
        while not learner.done_:
            learner.answer(0)
        assert learner.returns_ == list(quiet[run])
    assert not np.array_equal(quiet, a)  # the answers changed what the learner did
    report, curves = teach_report([taught, session("empty")], runs=2, seed=0)
    assert [p["participant"] for p in report["participants"]] == ["p"]  # no finished episode: left out
    assert curves["clear"].shape == (2, 3) and set(report["counterfactual"]["learners"]) >= {"q", "clear"}
    with pytest.raises(ValueError, match="no teach session has a finished episode"):
        teach_report([session("empty")], runs=1, seed=0)


def test_the_teach_crowd_follows_the_noise_model():
    careful = CrowdModel(accuracy=1.0, told_agreement=0.5, told_fraction=0.0, flip_probability=0.0)
    p = TeachingParticipant(careful, TASK, (2, 3), seed=0, index=0)
    assert not p.follows_told and p.target == (2, 1)
    assert p.answer((0, 2), SE)[0] == "good" and p.answer((0, 2), N)[0] == "bad"
    assert p.answer((2, 1), 0)[0] == "good"  # staying on the goal is a closest outcome
    confused = CrowdModel(accuracy=0.5, told_agreement=0.5, told_fraction=1.0, flip_probability=0.25)
    answers = [TeachingParticipant(confused, TASK, (2, 3), 3, i).answer((0, 2), NE)[0] for i in range(2000)]
    assert abs(answers.count("bad") / 2000 - 0.25) < 0.03  # NE -> (1, 3) is good toward (2, 3); flipped 25 %
    again = [TeachingParticipant(confused, TASK, (2, 3), 3, i).answer((0, 2), NE) for i in range(5)]
    assert again == [TeachingParticipant(confused, TASK, (2, 3), 3, i).answer((0, 2), NE) for i in range(5)]
    assert all(200 <= ms <= 60_000 for _, ms in again)


def template_report(participants: int, assumptions: list[str]) -> dict:
    """A teach report's dict by hand: every field report.md prints, a missing share among them."""
    def participant(i: int) -> dict:
        return {"participant": f"abcdef0123456789{i}", "platform": "synthetic", "status": "completed",
                "learner": ("clear", "q")[i % 2], "returns": [1.0] * (3 + i), "answers": 10 + i,
                "share_correct_before": None if i else 0.5, "share_correct_after": 0.123456,
                "decisions": {"keep": 1 + i, "invert": 2, "add": 3, "discard": 4}}

    return {"participants": [participant(i) for i in range(participants)], "ground_truth": "manhattan",
            "pooled": {"feedback": {"answers": 20, "good_or_bad": 15, "share_correct_before": 0.6, "correct_before": 9,
                                    "share_correct_after": None, "correct_after": 0, "kept_or_inverted": 0,
                                    "decisions": {"keep": 3, "invert": 1, "add": 0, "discard": 2}}},
            "counterfactual": {"runs_per_participant": 5, "episodes": 40, "assumptions": assumptions,
                               "learners": {"q": {"auc_mean": 12.345, "ci95": [1.25, 30.0]},
                                            "clear": {"auc_mean": -3.0, "ci95": [-5.0, -1.05]}}}}


def test_report_markdown_is_the_template_fed_the_report_byte_for_byte():
    # golden/teach_report*.md were written by the hand-built Markdown this template replaced
    from pipeline.teach_report import report_markdown

    golden = Path(__file__).parent / "golden"
    assert report_markdown(template_report(2, ["one", "two"])) == (golden / "teach_report.md").read_text()
    assert report_markdown(template_report(0, [])) == (golden / "teach_report_empty.md").read_text()


def test_the_report_names_each_sessions_options_and_the_counterfactual_runs_under_them():
    from pipeline.clear import CLEARConfig

    plan = TeachPlan(TASK, AgentSpec("clear", clear=CLEARConfig(prior="uniform", filter_at="arrival")), 2, 1)
    episodes = [{"episode": e, "taught": e % 2 == 1, "return": float(e)} for e in range(1, 4)]
    s = TaughtSession("p", "synthetic", "completed", plan.to_dict(), 1, [answer(0, 2, SE, "good", "keep")], episodes)
    report, _ = teach_report([s], 1, 0)
    assert report["participants"][0]["options"] == plan.options()
    assert report["participants"][0]["options"]["prior"] == "uniform"
    clear = report["counterfactual"]["options"]["clear"]
    assert (clear["prior"], clear["filter_at"], clear["C"]) == ("uniform", "arrival", 0.8)
