"""The synthetic crowd: participants whose labels follow a documented noise model.

Used to try the whole study (server, export, replay) without real participants.

Noise model. Let ``a`` be the fraction of the study's labelled actions on which
the told-goal oracle (the object participants are told to reach, the blue
distractor in the paper) agrees with the true-goal oracle; ``a = 8/12`` for the
paper's study. Each synthetic participant

1. follows the instruction with probability ``m`` (its labels start as the
   told-goal oracle's), otherwise labels toward the true goal (its labels start as
   the true-goal oracle's), and then
2. flips each label independently with probability ``eps``.

Its expected accuracy against the true-goal oracle is therefore::

    E = m * (a * (1 - eps) + (1 - a) * eps) + (1 - m) * (1 - eps)

Given the target accuracy ``A`` (``--accuracy``), :func:`crowd_model` chooses

* ``A <= a``: everyone follows the instruction (``m = 1``) and makes mistakes at
  ``eps = (a - A) / (2a - 1)`` (needs ``a > 1/2`` and ``A >= 1 - a``);
* ``A > a``: nobody makes mistakes (``eps = 0``) and a fraction
  ``1 - m = (A - a) / (1 - a)`` of the crowd labels toward the true goal,

so ``E = A`` exactly. The paper's 57.5% gives ``m = 1``, ``eps = 0.275``.
The crowd never answers "not sure". Response times are log-normal (median
:data:`RESPONSE_MEDIAN_MS`), clipped to ``[RESPONSE_MIN_MS, RESPONSE_MAX_MS]``.
Everything is drawn up front from one seeded generator, so the same seed gives
the same crowd whatever order or concurrency it is sent in.

Teacher models. With a teacher model of :mod:`pipeline.teacher` instead
(:func:`draw_teacher_crowd`, ``simulate-crowd --teacher NAME``), each participant answers
each labelled action as that model does on the study's task (:func:`teacher_task`):
the model's tables and :func:`pipeline.teacher.teacher_answer`, one uniform per answer,
and "not sure" where the model is silent. A participant is asked about every action, so
the model speaks wherever it speaks at all (feedback rate 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.study import StudyDefinition
from pipeline.task import Cell, ReachTask
from pipeline.teacher import TeacherModel, TeacherTables, teacher_answer

RESPONSE_MEDIAN_MS = 1800.0
RESPONSE_LOG_SIGMA = 0.5
RESPONSE_MIN_MS = 200
RESPONSE_MAX_MS = 60_000


@dataclass(frozen=True)
class CrowdModel:
    """The noise model's parameters for one study and one target accuracy."""

    accuracy: float
    """target expected accuracy against the true-goal oracle, in [0, 1]"""
    told_agreement: float
    """``a``: fraction of labelled actions where the told-goal and true-goal oracles agree"""
    told_fraction: float
    """``m``: probability that a participant labels toward the told goal"""
    flip_probability: float
    """``eps``: probability that each label is flipped"""

    def expected_accuracy(self) -> float:
        """``E`` of the module docstring (equals ``accuracy`` up to rounding)."""
        return expected_accuracy(self.told_agreement, self.told_fraction, self.flip_probability)


def expected_accuracy(told_agreement: float, told_fraction: float, flip_probability: float) -> float:
    """Expected fraction of labels that agree with the true-goal oracle."""
    a, m, eps = told_agreement, told_fraction, flip_probability
    return m * (a * (1 - eps) + (1 - a) * eps) + (1 - m) * (1 - eps)


def told_agreement(study: StudyDefinition) -> float:
    """Fraction of the study's labelled actions on which the told and true oracles agree."""
    actions = study.labelled_actions()
    return sum(la.told_good == la.oracle_good for la in actions) / len(actions)


def crowd_model(study: StudyDefinition, accuracy: float) -> CrowdModel:
    """Choose ``m`` and ``eps`` so the expected accuracy is ``accuracy`` (rules in the module docstring).

    Raises ValueError when the model cannot reach ``accuracy`` for this study.
    """
    if not (0.0 <= accuracy <= 1.0) or math.isnan(accuracy):
        raise ValueError(f"--accuracy must be in [0, 1], got {accuracy}")
    a = told_agreement(study)
    if accuracy > a:
        return CrowdModel(accuracy, a, (1.0 - accuracy) / (1.0 - a), 0.0)
    if a > 0.5 and accuracy >= 1.0 - a - 1e-12:  # tolerance: 1 - a is rounded (1 - 2/3 > 1/3)
        return CrowdModel(accuracy, a, 1.0, min(1.0, (a - accuracy) / (2.0 * a - 1.0)))
    low = 1.0 - a if a > 0.5 else a
    raise ValueError(
        f"--accuracy {accuracy} is below {low:.4f}, the lowest the crowd's noise model reaches for study {study.id!r}"
    )


@dataclass(frozen=True)
class CrowdLabels:
    """A synthetic crowd's answers to every labelled action of the study.

    Columns follow ``study.labelled_actions()`` order.
    """

    model: CrowdModel
    good: np.ndarray
    """bool ``(n_participants, n_actions)``: True = "good", False = "bad"""
    response_ms: np.ndarray
    """int64 ``(n_participants, n_actions)``: milliseconds to answer"""
    follows_told: np.ndarray
    """bool ``(n_participants,)``: participant labels toward the told goal"""
    oracle_good: np.ndarray
    """bool ``(n_actions,)``: the true-goal oracle of each action (ground truth)"""

    def realised_accuracy(self) -> float:
        """Fraction of all drawn labels that agree with the true-goal oracle."""
        return float(np.mean(self.good == self.oracle_good[None, :]))


def draw_crowd(study: StudyDefinition, n_participants: int, accuracy: float, seed: int) -> CrowdLabels:
    """Draw ``n_participants`` synthetic participants' labels for every labelled action."""
    if n_participants < 1:
        raise ValueError(f"--participants must be at least 1, got {n_participants}")
    model = crowd_model(study, accuracy)
    actions = study.labelled_actions()
    told = np.array([la.told_good for la in actions], dtype=bool)
    oracle = np.array([la.oracle_good for la in actions], dtype=bool)
    rng = np.random.default_rng(seed)
    follows_told = rng.random(n_participants) < model.told_fraction
    flips = rng.random((n_participants, len(actions))) < model.flip_probability
    base = np.where(follows_told[:, None], told[None, :], oracle[None, :])
    good = base ^ flips
    return CrowdLabels(model, good, response_times(rng, good.shape), follows_told, oracle)


def teacher_task(study: StudyDefinition) -> ReachTask:
    """The study's task as its teacher models see it: the study's grid, start, goal and episode
    length, with the model's "distractor" (the goal the paper's teacher believes in) the object
    participants are told is the goal."""
    told: Cell = study.objects_cell(study.told_goal)
    return ReachTask(grid=study.grid_size, goal=(study.goal[0], study.goal[1]), distractor=(told[0], told[1]),
                     start=(study.start[0], study.start[1]), steps=study.steps_per_episode)


def response_times(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """int64 ``shape``: log-normal response times (ms) of the module docstring, drawn from ``rng``."""
    log_ms = rng.normal(math.log(RESPONSE_MEDIAN_MS), RESPONSE_LOG_SIGMA, size=shape)
    return np.clip(np.rint(np.exp(log_ms)), RESPONSE_MIN_MS, RESPONSE_MAX_MS).astype(np.int64)


@dataclass(frozen=True)
class TeacherCrowdLabels:
    """A crowd of one teacher model's participants: their answers to every labelled action.

    Columns follow ``study.labelled_actions()`` order.
    """

    teacher: TeacherModel
    answer: np.ndarray
    """int64 ``(n_participants, n_actions)``: +1 "good", -1 "bad", 0 "not sure" (the model is silent)"""
    response_ms: np.ndarray
    """int64 ``(n_participants, n_actions)``: milliseconds to answer"""
    accuracy: np.ndarray
    """float64 ``(n_participants,)``: each participant's accuracy factor (``run_accuracy``; 1 but for a crowd)"""
    oracle_good: np.ndarray
    """bool ``(n_actions,)``: the true-goal oracle of each action (ground truth)"""

    def realised_accuracy(self) -> float:
        """Fraction of the spoken answers ("good" or "bad") that agree with the true-goal oracle."""
        spoken = self.answer != 0
        return float(np.mean((self.answer == 1)[spoken] == np.broadcast_to(self.oracle_good, self.answer.shape)[spoken]))


def draw_teacher_crowd(study: StudyDefinition, n_participants: int, teacher: TeacherModel, seed: int) -> TeacherCrowdLabels:
    """Draw ``n_participants`` participants answering every labelled action as ``teacher`` does.

    Participant i is run i of the model (its accuracy ``teacher.run_accuracy(seed, [i])``);
    from ``default_rng(seed)`` come the answers' uniforms ``(n, n_actions)``, then the response
    times, so the same seed gives the same crowd whatever order or concurrency it is sent in.
    """
    if n_participants < 1:
        raise ValueError(f"--participants must be at least 1, got {n_participants}")
    actions = study.labelled_actions()
    task = teacher_task(study)
    tables: TeacherTables = teacher.tables(task, 1.0)
    states = [task.state_index((la.state[0], la.state[1])) for la in actions]
    accuracy = teacher.run_accuracy(seed, np.arange(n_participants))
    rng = np.random.default_rng(seed)
    u = rng.random((n_participants, len(actions)))
    answer = np.array([[teacher_answer(tables, s, la.action, float(u[i, j]), float(accuracy[i]))
                        for j, (s, la) in enumerate(zip(states, actions))] for i in range(n_participants)], dtype=np.int64)
    oracle = np.array([la.oracle_good for la in actions], dtype=bool)
    return TeacherCrowdLabels(teacher, answer, response_times(rng, (n_participants, len(actions))), accuracy, oracle)


def crowd_export_rows(study: StudyDefinition, crowd: CrowdLabels) -> list[dict[str, object]]:
    """The label-export rows (contract B) of ``crowd``'s answers, one per participant × labelled action,
    as ``simulate-crowd`` would leave them on the server (participants ``synthetic-00000``, ...)."""
    rows: list[dict[str, object]] = []
    actions = study.labelled_actions()
    for i in range(crowd.good.shape[0]):
        for j, la in enumerate(actions):
            rows.append({
                "participant": f"synthetic-{i:05d}", "platform": "synthetic", "status": "completed",
                "synthetic": True, "debug": False, "clip": la.clip, "step": la.step, "state_x": la.state[0],
                "state_y": la.state[1], "action": la.action, "label": "good" if crowd.good[i, j] else "bad",
                "oracle_good": la.oracle_good,
            })  # fmt: skip
    return rows
