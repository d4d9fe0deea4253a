"""The filter benchmark's teach counterfactual: the same answers taught live to each filter's learner.

**Scenario** (issue 23's newcomer): a teacher answers every move of the study's taught episodes
(rounds) by the true-goal oracle (:func:`pipeline.teacher.true_feedback`, the teach report's
ground truth: "good" iff the move's outcome is among the closest to the rewarded goal) for the
first :data:`HONEST_ROUNDS` rounds, then inverts every answer for the rest (four of the paper
study's ten). Beside it, the **honest** teacher answers every round by the oracle. Each filter's
learner (:class:`pipeline.teach.TeachLearner` on the teach study's plan, CLEAR at C and its other
options from the study's ``[teach]`` table, the filter at its defaults) is taught by both, on the
same seeds (paired: the same learner stream, so until the answers differ the two runs are the same).

**Figures, per filter and teacher, per round** (mean over seeds, 95% percentile bootstrap CI over
seeds, :func:`pipeline.stats.bootstrap_mean_ci`):

- ``score``: the return of the round's taught episode, what the page shows a participant;
- ``told_accuracy``: the share of the round's answers after which the value Policy Shaping uses
  for the answered pair has the sign of the true goal's verdict (what the learner is told, right
  or wrong; 0 counts as wrong).

And per filter, over the inverted rounds: the paired difference newcomer − honest of both (CI over
seeds), and ``moved``, the share of seeds in which the learner's moves in those rounds differ at
all. Under Section III's rule what the learner is told takes the classifier's sign whatever the
answer, so the inverted answers leave ``told_accuracy`` where it was (they move the learner only
through |Δ|, the summed answers' magnitude); a filter that keeps the teacher's sign is told the
inverted answers, so its ``told_accuracy`` falls.

**Real sessions** (``--db``): :func:`session_counterfactual` feeds each stored teach session's
answers, as a teacher model, to each filter's learner (:func:`pipeline.teach_report.counterfactual_returns`,
the teach report's counterfactual) and reports each filter's AUC with its CI.

Keys written into the benchmark's JSON (``teach``), by :func:`teach_section`::

    teach: {scenario: {honest_rounds, rounds, inverted_rounds, teacher, seeds, study, plan},
            rounds: [1..n], filters: {name: {params, honest: {score: {mean, low, high},
                                                              told_accuracy: {mean, low, high}},
                                             newcomer: {... as honest},
                                             inverted_rounds: {score_difference: {mean, ci95},
                                                               told_accuracy_difference: {mean, ci95},
                                                               moved}}}}
    (with --db: teach.sessions: {participants, runs, episodes, filters: {name: {auc_mean, ci95}}})
"""

from __future__ import annotations

import dataclasses
import io
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.clear import CLEARConfig
from pipeline.engine import AgentSpec
from pipeline.filters import DEFAULT_FILTER, FILTERS, make_filter
from pipeline.stats import auc, bootstrap_mean_ci
from pipeline.teach import TeachLearner, TeachPlan, plan_for, session_seed
from pipeline.teacher import true_feedback

if TYPE_CHECKING:
    from pipeline.study import StudyDefinition
    from pipeline.teach_report import TaughtSession

#: Rounds the newcomer answers honestly before inverting every answer (issue 23: six, then four inverted).
HONEST_ROUNDS = 6
#: Paired seeds per filter and teacher.
SEEDS = 30
TEACHERS = ("honest", "newcomer")


def teach_plan(study: StudyDefinition, filter_name: str) -> TeachPlan:
    """The teach study's plan with its CLEAR learner running ``filter_name`` (at its defaults)."""
    if study.teach is None:
        raise ValueError(f"study {study.id!r} has no [teach] table; the teach counterfactual needs a teach study")
    plan = plan_for(study.teach, study.grid_size, study.start, study.goal, study.distractor, study.steps_per_episode)
    clear = plan.agent.clear if plan.agent.kind == "clear" else CLEARConfig(C=study.teach.C)
    clear = dataclasses.replace(clear, filter=filter_name, filter_params=())
    return TeachPlan(plan.task, AgentSpec("clear", clear=clear), plan.taught, plan.unsupervised_between)


def run_session(plan: TeachPlan, seed: int, invert_after: int | None) -> dict[str, np.ndarray]:
    """One taught session by the oracle, inverted from round ``invert_after + 1`` on (None: never).

    Returns ``score`` ``(rounds,)`` (each taught episode's return), ``told`` ``(rounds,)`` (share of the
    round's answers after which the answered pair's value has the oracle's sign) and ``moves`` ``(m,)``
    (every action the learner took in a taught episode, in order).
    """
    truth = true_feedback(plan.task)
    learner = TeachLearner(plan, seed)
    score, told, answered = np.zeros(plan.taught), np.zeros(plan.taught), np.zeros(plan.taught)
    moves = []
    while not learner.done_:
        round_ = plan.taught_number(learner.episode_)
        verdict = int(truth[learner.state_, learner.action_])
        moves.append(learner.action_)
        outcome = learner.answer(-verdict if invert_after is not None and round_ > invert_after else verdict)
        value = outcome.feedback.value or 0.0
        told[round_ - 1] += np.sign(value) == verdict
        answered[round_ - 1] += 1
        for episode in outcome.episodes:
            if episode.taught:
                score[plan.taught_number(episode.episode) - 1] = episode.episode_return
    return {"score": score, "told": told / np.maximum(answered, 1), "moves": np.array(moves)}


def _band(values: np.ndarray, seed: int) -> dict[str, list[float]]:
    """Per column of ``values`` ``(seeds, rounds)``: the mean and its 95% bootstrap CI over seeds."""
    cis = [bootstrap_mean_ci(values[:, k], seed + k) for k in range(values.shape[1])]
    return {"mean": values.mean(axis=0).tolist(), "low": [lo for lo, _ in cis], "high": [hi for _, hi in cis]}


def _difference(values: np.ndarray, seed: int) -> dict[str, Any]:
    low, high = bootstrap_mean_ci(values, seed)
    return {"mean": float(values.mean()), "ci95": [low, high]}


def teach_section(study: StudyDefinition, filters: Sequence[str] = tuple(FILTERS), seeds: int = SEEDS,
                  seed: int = 0, honest_rounds: int = HONEST_ROUNDS) -> dict[str, Any]:
    """The benchmark JSON's ``teach`` (module docstring) on the teach ``study`` (e.g. paper-teach.toml)."""
    if seeds < 2:
        raise ValueError(f"the teach counterfactual needs at least 2 seeds, got {seeds}")
    out: dict[str, Any] = {}
    plan = teach_plan(study, DEFAULT_FILTER)
    if not 0 <= honest_rounds < plan.taught:
        raise ValueError(f"honest rounds must be in [0, {plan.taught}), got {honest_rounds}")
    for name in filters:
        plan = teach_plan(study, name)
        runs = {teacher: [run_session(plan, session_seed(seed, f"filter-bench:teach:{k}"),
                                      honest_rounds if teacher == "newcomer" else None) for k in range(seeds)]
                for teacher in TEACHERS}
        arrays = {t: {key: np.stack([r[key] for r in runs[t]]) for key in ("score", "told")} for t in TEACHERS}
        later = slice(honest_rounds, plan.taught)
        moved = [not np.array_equal(h["moves"], n["moves"]) for h, n in zip(runs["honest"], runs["newcomer"])]
        out[name] = {
            "params": make_filter(name).params,
            **{t: {"score": _band(arrays[t]["score"], seed), "told_accuracy": _band(arrays[t]["told"], seed)}
               for t in TEACHERS},
            "inverted_rounds": {
                "score_difference": _difference(
                    (arrays["newcomer"]["score"][:, later] - arrays["honest"]["score"][:, later]).mean(axis=1), seed),
                "told_accuracy_difference": _difference(
                    (arrays["newcomer"]["told"][:, later] - arrays["honest"]["told"][:, later]).mean(axis=1), seed),
                "moved": float(np.mean(moved)),
            },
        }
    return {
        "scenario": {"honest_rounds": honest_rounds, "rounds": plan.taught,
                     "inverted_rounds": list(range(honest_rounds + 1, plan.taught + 1)),
                     "teacher": "the true-goal oracle (pipeline.teacher.true_feedback) on every move of a taught "
                                "episode; the newcomer inverts every answer after the honest rounds",
                     "seeds": seeds, "seed": seed, "study": study.id, "plan": plan.to_dict()},
        "rounds": list(range(1, plan.taught + 1)),
        "filters": out,
    }


def session_counterfactual(sessions: Sequence[TaughtSession], runs: int = 20, seed: int = 0,
                           filters: Sequence[str] = tuple(FILTERS)) -> dict[str, Any]:
    """``teach.sessions``: every stored session's answers as a teacher model (the teach report's
    counterfactual), taught to each filter's learner; each filter's AUC mean and 95% CI over participants
    (over runs with one participant). Sessions whose plan differs in length from the first are left out."""
    from pipeline.teach import plan_from_dict
    from pipeline.teach_report import counterfactual_returns

    sessions = [s for s in sessions if s.answers]
    if not sessions:
        raise ValueError("no teach session has an answer yet; nothing to replay")
    first = plan_from_dict(sessions[0].plan)
    comparable = [s for s in sessions if plan_from_dict(s.plan).episodes == first.episodes]
    clear = first.agent.clear if first.agent.kind == "clear" else CLEARConfig(C=first.agent.C)
    out = {}
    for name in filters:
        agent = AgentSpec("clear", clear=dataclasses.replace(clear, filter=name, filter_params=()))
        per = np.stack([counterfactual_returns(s, agent, runs, seed) for s in comparable])  # (P, runs, E)
        by_participant = auc(per).mean(axis=1)
        low, high = bootstrap_mean_ci(by_participant if len(comparable) > 1 else auc(per[0]), seed)
        out[name] = {"auc_mean": float(by_participant.mean()), "ci95": [low, high]}
    return {"participants": [s.participant for s in comparable], "runs": runs, "episodes": first.episodes,
            "filters": out}


def teach_png(section: dict[str, Any]) -> bytes:
    """Two panels, one line per filter (honest solid, newcomer dashed), against the round: the score, and
    the share of answers after which the learner is told the true goal's sign; the inverted rounds shaded."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    rounds = section["rounds"]
    first_inverted = section["scenario"]["honest_rounds"] + 0.5
    fig = Figure(figsize=(10, 4.2), dpi=100)
    axes = fig.subplots(1, 2)
    for ax, key, label in ((axes[0], "score", "score (taught episode's return)"),
                           (axes[1], "told_accuracy", "told the true goal's sign (share of answers)")):
        ax.axvspan(first_inverted, rounds[-1] + 0.5, color="0.9", linewidth=0)
        for i, (name, entry) in enumerate(section["filters"].items()):
            color = f"C{i}"
            for teacher, style in (("honest", "-"), ("newcomer", "--")):
                band = entry[teacher][key]
                ax.plot(rounds, band["mean"], style, color=color, linewidth=1.4,
                        label=f"{name} ({teacher})" if key == "score" else None)
                ax.fill_between(rounds, band["low"], band["high"], color=color, alpha=0.1, linewidth=0)
        ax.set_xlabel("round (shaded: the newcomer's answers inverted)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="lower right", fontsize="x-small", ncol=2)
    fig.suptitle("Teach counterfactual per filter: honest teacher against the newcomer (95% CI over seeds)")
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", metadata={"Software": None})
    return buffer.getvalue()
