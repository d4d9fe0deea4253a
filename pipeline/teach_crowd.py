"""The synthetic crowd of the teach mode: :mod:`pipeline.crowd`'s noise model, answering live moves.

The same two parameters as the labelling mode's crowd, chosen by the same rule from the
target accuracy (:func:`pipeline.crowd.crowd_model`): each synthetic participant teaches
toward the told goal with probability ``m`` (otherwise toward the true goal) and flips each
answer with probability ``eps``. An answer before flipping is the verdict of the paper's
simulated oracle aimed at the participant's target (:func:`pipeline.teacher.oracle_feedback`:
"good" iff the move's outcome is among the closest, in Chebyshev distance, of all the actions'
outcomes; so staying on the target is good, bumping into the table's edge is not). The crowd
always answers (never "none").

Unlike the labelling crowd, the moves are not known in advance (the learner chooses them),
so each participant draws from its own generator ``default_rng([seed, i])``: whether it
follows the told goal, then per answer the flip and the response time. The same seed
gives each participant the same answers to the same moves whatever the concurrency.

With a teacher model of :mod:`pipeline.teacher` instead (:class:`TeacherParticipant`,
``simulate-crowd --teacher NAME``), participant i answers as run i of that model: the
model's tables on the study's task (:func:`pipeline.crowd.teacher_task`) and
:func:`pipeline.teacher.teacher_answer`, one uniform per answer from ``default_rng([seed, i])``,
and "none" where the model is silent.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.crowd import RESPONSE_LOG_SIGMA, RESPONSE_MAX_MS, RESPONSE_MEDIAN_MS, RESPONSE_MIN_MS, CrowdModel, response_times
from pipeline.task import Cell, ReachTask
from pipeline.teacher import TeacherModel, TeacherTables, oracle_feedback, teacher_answer

#: A teach answer by the sign of a teacher model's answer.
ANSWER_TEXT = {1: "good", -1: "bad", 0: "none"}


class TeachingParticipant:
    """One synthetic teacher on ``task``: ``answer(cell, action)`` -> ("good" | "bad", response_ms)."""

    def __init__(self, model: CrowdModel, task: ReachTask, told_target: Cell, seed: int, index: int) -> None:
        self.model, self.task = model, task
        self._rng = np.random.default_rng([int(seed), int(index)])
        self.follows_told = bool(self._rng.random() < model.told_fraction)
        self.target: Cell = (told_target[0], told_target[1]) if self.follows_told else task.goal_cell
        self._verdicts = oracle_feedback(task, self.target)

    def answer(self, cell: Cell, action: int) -> tuple[str, int]:
        good = self._verdicts[self.task.state_index((cell[0], cell[1])), int(action)] == 1
        flip = self._rng.random() < self.model.flip_probability
        ms = math.exp(self._rng.normal(math.log(RESPONSE_MEDIAN_MS), RESPONSE_LOG_SIGMA))
        return ("good" if good != flip else "bad"), int(min(max(round(ms), RESPONSE_MIN_MS), RESPONSE_MAX_MS))


class TeacherParticipant:
    """Participant ``index`` answering as ``teacher`` on ``task``: ``answer(cell, action)`` ->
    ("good" | "bad" | "none", response_ms).

    ``tables`` are ``teacher.tables(task, 1.0)`` (built once for the whole crowd): a participant
    answers every move it is shown, so the model speaks wherever it speaks at all.
    """

    def __init__(self, teacher: TeacherModel, tables: TeacherTables, task: ReachTask, seed: int, index: int) -> None:
        self.teacher, self.tables, self.task = teacher, tables, task
        self._rng = np.random.default_rng([int(seed), int(index)])
        self.accuracy = float(teacher.run_accuracy(seed, np.array([index]))[0])

    def answer(self, cell: Cell, action: int) -> tuple[str, int]:
        u = float(self._rng.random())
        said = teacher_answer(self.tables, self.task.state_index((cell[0], cell[1])), int(action), u, self.accuracy)
        return ANSWER_TEXT[said], int(response_times(self._rng, (1,))[0])
