"""The teach mode's analysis: learning curves, feedback quality before/after CLEAR, decisions,
and a counterfactual of the same answers fed to other learners.

Input: one :class:`TaughtSession` per participant, as stored by the server (the answers with
CLEAR's decisions, and every finished episode's return).

Ground truth: an answer is correct iff it agrees with the true-goal oracle of the paper's
simulation (:func:`pipeline.teacher.oracle_feedback` aimed at the true goal): "good" iff the
move's outcome is among the closest (Chebyshev) to the goal of all the actions' outcomes.
Unlike the labelling mode's "strictly closer" test, it calls staying on the goal good, which
is what a learner that has found the goal does for the rest of its episode. Before CLEAR:
correct answers / answers "good" or "bad". After CLEAR: as in the replay (Section V-B),
correct / answers kept or inverted, an inverted answer counting as its opposite; "none"
answers and discarded ones are not counted, ADD decisions are counted apart.

Counterfactual (assumptions in :data:`COUNTERFACTUAL_ASSUMPTIONS`): each participant's
answers become a teacher model, ``T_p(s, a)`` = the sign of the sum of their answers on
(s, a) (0, i.e. no feedback, where they never answered or their answers cancel). Q-learning,
Policy Shaping at the paper's C values and Policy Shaping with CLEAR then learn the session's
task for the session's number of episodes, every episode taught by ``T_p`` with the paper's
80 % feedback rate, ``runs`` times each with paired seeds. The learners are
:class:`pipeline.teach.TeachLearner` (proven equal to the engine).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.clear import CLEARConfig
from pipeline.engine import AgentSpec
from pipeline.stats import auc, bootstrap_mean_ci, mean_curve_band
from pipeline.teach import DELTA_OF_ANSWER, TeachLearner, TeachPlan, plan_from_dict, session_seed
from pipeline.teacher import FEEDBACK_RATE, true_feedback

#: Policy Shaping trusts of the paper's Fig. 4 (besides p*): the counterfactual's PS learners.
PAPER_PS_C: tuple[float, ...] = (0.1, 0.25, 0.75, 0.9)
DECISION_NAMES = ("keep", "invert", "add", "discard")

COUNTERFACTUAL_ASSUMPTIONS: tuple[str, ...] = (
    "A participant's answers are a fixed teacher model: for a state-action pair they answered, the sign of the "
    "sum of their answers there (ties and pairs they never saw give no feedback). People may change their mind "
    "as the robot learns; the model does not.",
    "The teacher model speaks on a move it has an answer for with the paper's 80 % feedback rate (the "
    "simulated teacher's rate), not on every move as the live participant did.",
    "Every episode of the counterfactual run is taught (the live sessions had unsupervised episodes between "
    "taught ones); each run lasts as many episodes as the participant's session.",
    "Moves the participant never saw have no feedback, so learners that explore elsewhere get less feedback "
    "than the live learner did: the comparison favours the live learner's own visits.",
    "Each learner runs `runs` times per participant with paired seeds; the 95 % CI of a learner's AUC is a "
    "percentile bootstrap over participants (over runs when there is one participant).",
)


@dataclass
class TaughtSession:
    """One participant's stored session."""

    participant: str
    platform: str
    status: str
    plan: dict[str, Any]
    seed: int
    answers: list[dict[str, Any]] = field(default_factory=list)
    """In answer order: {episode, step, state_x, state_y, action, answer, decision, value}."""
    episodes: list[dict[str, Any]] = field(default_factory=list)
    """{episode, taught, return} of every finished episode, in order."""


def answer_is_correct(truth: np.ndarray, plan: TeachPlan, answer: dict[str, Any]) -> bool | None:
    """Whether a good/bad answer agrees with ``truth`` (``(S, A)`` ±1, the true-goal oracle); None for "none"."""
    if answer["answer"] == "none":
        return None
    s = plan.task.state_index((answer["state_x"], answer["state_y"]))
    return bool(truth[s, answer["action"]] == 1) == bool(answer["answer"] == "good")


def feedback_quality(session: TaughtSession) -> dict[str, Any]:
    """Counts and shares of correct answers before and after CLEAR, and CLEAR's decision counts."""
    plan = plan_from_dict(session.plan)
    truth = true_feedback(plan.task)
    given = correct_before = judged_after = correct_after = 0
    decisions = dict.fromkeys(DECISION_NAMES, 0)
    for a in session.answers:
        correct = answer_is_correct(truth, plan, a)
        if a["decision"] is not None:
            decisions[a["decision"]] += 1
        if correct is None:
            continue
        given += 1
        correct_before += correct
        if a["decision"] in ("keep", "invert"):
            judged_after += 1
            correct_after += correct if a["decision"] == "keep" else not correct
    def share(k: int, n: int) -> float | None:
        return k / n if n else None  # JSON null when undefined

    return {"answers": len(session.answers), "good_or_bad": given, "correct_before": correct_before,
            "share_correct_before": share(correct_before, given), "kept_or_inverted": judged_after,
            "correct_after": correct_after, "share_correct_after": share(correct_after, judged_after),
            "decisions": decisions}


def teacher_table(session: TaughtSession, plan: TeachPlan) -> np.ndarray:
    """``(S, A)`` int in {-1, 0, +1}: the sign of the participant's summed answers per pair."""
    total = np.zeros((plan.task.n_states, plan.task.n_actions), dtype=np.int64)
    for a in session.answers:
        total[plan.task.state_index((a["state_x"], a["state_y"])), a["action"]] += DELTA_OF_ANSWER[a["answer"]]
    return np.sign(total)


def counterfactual_learners(clear: CLEARConfig) -> dict[str, AgentSpec]:
    """Name -> learner of the counterfactual: Q, PS at the paper's C values, PS with CLEAR under
    ``clear`` (the sessions' own C and options)."""
    learners = {"q": AgentSpec("q")}
    learners.update({f"ps-{c:g}": AgentSpec("ps", C=c) for c in PAPER_PS_C})
    learners["clear"] = AgentSpec("clear", clear=clear)
    return learners


def counterfactual_returns(session: TaughtSession, agent: AgentSpec, runs: int, seed: int,
                           feedback_rate: float = FEEDBACK_RATE) -> np.ndarray:
    """``(runs, E)`` returns of ``agent`` taught by the participant's teacher model (module docstring)."""
    plan = plan_from_dict(session.plan)
    taught = TeachPlan(plan.task, agent, plan.episodes, 0)
    table = teacher_table(session, plan)
    out = np.zeros((runs, plan.episodes))
    for run in range(runs):
        learner = TeachLearner(taught, session_seed(seed, f"counterfactual:{session.participant}:{run}"))
        while not learner.done_:
            speaks = learner.feedback_uniform_ < feedback_rate
            learner.answer(int(table[learner.state_, learner.action_]) if speaks else 0)
        out[run] = learner.returns_
    return out


def learning_curves(sessions: Sequence[TaughtSession]) -> np.ndarray:
    """``(P, E)`` returns per participant and episode, NaN where a participant has not got there."""
    length = max((len(s.episodes) for s in sessions), default=0)
    returns = np.full((len(sessions), length), np.nan)
    for i, s in enumerate(sessions):
        for e in s.episodes:
            returns[i, e["episode"] - 1] = e["return"]
    return returns


def pooled_curve(returns: np.ndarray) -> dict[str, Any]:
    """Per episode: participants that reached it, mean return and the 95 % Student-t band over them."""
    out: dict[str, list[float]] = {"episode": [], "n": [], "mean": [], "low": [], "high": []}
    for e in range(returns.shape[1]):
        reached = returns[~np.isnan(returns[:, e]), e]
        mean, low, high = mean_curve_band(reached[:, None])
        for key, value in zip(("episode", "n", "mean", "low", "high"), (e + 1, reached.size, mean[0], low[0], high[0])):
            out[key].append(float(value) if key in ("mean", "low", "high") else int(value))
    return out


def teach_report(sessions: Sequence[TaughtSession], runs: int, seed: int) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The report (JSON-ready) and the counterfactual curves ``name -> (P·runs, E)`` (for the plot).

    Only sessions with at least one finished episode are analysed; the counterfactual uses
    sessions whose plans have the same number of episodes as the first one.
    """
    sessions = [s for s in sessions if s.episodes]
    if not sessions:
        raise ValueError("no teach session has a finished episode yet; nothing to report")
    returns = learning_curves(sessions)
    participants = []
    for s in sessions:
        participants.append({"participant": s.participant, "platform": s.platform, "status": s.status,
                             "learner": s.plan["agent"]["kind"], "options": plan_from_dict(s.plan).options(),
                             "seed": s.seed,
                             "returns": [e["return"] for e in s.episodes],
                             "taught": [e["taught"] for e in s.episodes], **feedback_quality(s)})
    pooled_quality = {key: sum(p[key] for p in participants)
                      for key in ("answers", "good_or_bad", "correct_before", "kept_or_inverted", "correct_after")}
    pooled_quality["share_correct_before"] = (pooled_quality["correct_before"] / pooled_quality["good_or_bad"]
                                              if pooled_quality["good_or_bad"] else None)
    pooled_quality["share_correct_after"] = (pooled_quality["correct_after"] / pooled_quality["kept_or_inverted"]
                                             if pooled_quality["kept_or_inverted"] else None)
    pooled_quality["decisions"] = {d: sum(p["decisions"][d] for p in participants) for d in DECISION_NAMES}

    episodes = plan_from_dict(sessions[0].plan).episodes
    comparable = [s for s in sessions if plan_from_dict(s.plan).episodes == episodes]
    first = plan_from_dict(sessions[0].plan)
    learners = counterfactual_learners(first.agent.clear)
    curves, aucs = {}, {}
    for name, agent in learners.items():
        per = np.stack([counterfactual_returns(s, agent, runs, seed) for s in comparable])  # (P, runs, E)
        curves[name] = per.reshape(-1, episodes)
        by_participant = auc(per).mean(axis=1)  # (P,)
        values = by_participant if len(comparable) > 1 else auc(per[0])
        low, high = bootstrap_mean_ci(values, seed)
        aucs[name] = {"auc_mean": float(by_participant.mean()), "ci95": [low, high]}
    report = {
        "participants": participants,
        "pooled": {"curve": pooled_curve(returns), "feedback": pooled_quality},
        "counterfactual": {"runs_per_participant": runs, "episodes": episodes, "feedback_rate": FEEDBACK_RATE,
                           "participants": [s.participant for s in comparable], "learners": aucs,
                           "options": {name: TeachPlan(first.task, agent, episodes, 0).options()
                                       for name, agent in learners.items()},
                           "assumptions": list(COUNTERFACTUAL_ASSUMPTIONS)},
        "ground_truth": "good iff the move's outcome is among the closest (Chebyshev) to the true goal of all "
                        "the actions' outcomes (the paper's simulated oracle aimed at the true goal)",
    }
    return report, curves


def _fmt(value: float | None) -> str:
    return "–" if value is None else f"{value:.3f}"


def report_markdown(report: dict[str, Any]) -> str:
    """The report as Markdown (tables of the JSON's figures): templates/teach_report.md.j2 fed ``report``."""
    from pipeline.markdown import render_markdown

    return render_markdown("teach_report.md.j2", {**report, "fmt": _fmt})


def participant_curves_png(report: dict[str, Any]) -> bytes:
    """Each participant's return per episode (taught episodes marked) and the pooled mean with its band."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.2), dpi=100)
    ax = fig.subplots()
    for p in report["participants"]:
        episodes = np.arange(1, len(p["returns"]) + 1)
        (line,) = ax.plot(episodes, p["returns"], linewidth=0.8, alpha=0.6)
        taught = np.array(p["taught"])
        ax.plot(episodes[taught], np.array(p["returns"])[taught], "o", color=line.get_color(), markersize=3)
    c = report["pooled"]["curve"]
    ax.plot(c["episode"], c["mean"], color="black", linewidth=2, label="pooled mean")
    ax.fill_between(c["episode"], c["low"], c["high"], color="black", alpha=0.15, linewidth=0)
    ax.set_xlabel("episode (dots: taught)")
    ax.set_ylabel("return (sum of rewards)")
    ax.set_title("Teach mode: return per episode")
    ax.legend(loc="upper left", fontsize="small")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", metadata={"Software": None})
    return buffer.getvalue()
