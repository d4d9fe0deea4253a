"""The simulated teacher of Section IV-A: a perfect oracle toward the goal it believes in.

The teacher believes the distractor is the goal (when the distractor is placed on the
true goal, that is the true goal). For an action it says +1 ("good") iff the action's
outcome cell is at the smallest Chebyshev distance to its target among the outcomes of
all the task's actions (several actions can tie), else -1 ("bad"). It speaks on a
fraction ``feedback_rate`` of actions (the paper: 80 %).

p* is "the true percentage of correct feedback" (Section IV): the fraction of the
teacher's feedback that equals the feedback of the same oracle aimed at the true goal.
It depends on where the learner goes, so two figures exist:

- :func:`static_p_star`: uniform over the start cells × the task's actions. Known
  before any run, identical for every learner; this is what PS-p* uses as its C.
- the measured p* of a run (``pipeline.engine.BatchResult.p_star``): over the
  feedback actually given on the visited state-action pairs.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from dataclasses import fields as dataclass_fields
from typing import Any, ClassVar, NamedTuple

import numpy as np

from pipeline.task import Cell, ReachTask

#: Default probability that the teacher gives feedback on an action (Section IV-A).
FEEDBACK_RATE = 0.8


def teacher_target(task: ReachTask) -> Cell:
    """The cell the simulated teacher aims at: the distractor (the goal when they coincide)."""
    return task.distractor


def oracle_feedback(task: ReachTask, target: Cell) -> np.ndarray:
    """``(S, A)`` int64 in {+1, -1}: an oracle's verdict on each task action toward ``target``.

    +1 iff the action's outcome minimises the Chebyshev distance to ``target`` among
    the outcomes of all task actions from that state (a move off the grid: task.off_grid).
    """
    distance = np.abs(task.outcome_cells - np.asarray(target)).max(axis=2)
    best = distance.min(axis=1, keepdims=True)
    return np.where(distance == best, 1, -1).astype(np.int64)


def teacher_feedback(task: ReachTask) -> np.ndarray:
    """``(S, A)`` int64: the simulated teacher's verdicts (toward :func:`teacher_target`)."""
    return oracle_feedback(task, teacher_target(task))


def true_feedback(task: ReachTask) -> np.ndarray:
    """``(S, A)`` int64: the verdicts of the oracle aimed at the true goal."""
    return oracle_feedback(task, task.goal_cell)


def static_p_star(task: ReachTask, model: TeacherModel | None = None, feedback_rate: float = FEEDBACK_RATE) -> float:
    """p* over the start cells × task actions, each pair equally weighted.

    The recommended C for PS-p*: it is known before running, does not depend on the
    learner, and needs no pilot run. ``model`` (default the paper's teacher) is the teacher
    whose p* it is: the expected share of its answers that agree with the true-goal oracle,
    each pair weighted by how often it speaks about it (a crowd at its mean accuracy,
    :meth:`TeacherModel.mean_accuracy`); 0.5 for a teacher silent on every start pair.
    """
    if model is None or isinstance(model, PaperTeacher):
        agree = teacher_feedback(task) == true_feedback(task)
        return float(agree[task.start_states].mean())
    tables = model.tables(task, feedback_rate)
    right = tables.correct * model.mean_accuracy()  # the probability that an answer is its verdict
    agree = np.where(tables.verdict == true_feedback(task), right, 1.0 - right)[task.start_states]
    speak = tables.speak[task.start_states]
    return float((speak * agree).sum() / speak.sum()) if speak.sum() > 0 else 0.5


# --- teacher models beyond the paper's -------------------------------------------------------
#
# A teacher model is two (S, A) tables and, for a crowd, one draw per run. At step t of a run
# the simulated teacher speaks about the pair (s, a) iff u < speak[s, a], where u is the step's
# feedback uniform (the one the paper's teacher compares with the feedback rate); it then says
# the flip of its verdict iff u < speak[s, a] * (1 - correct[s, a] * accuracy[run]). Given that it
# speaks, u / speak is uniform, so the answer is its verdict with probability
# correct[s, a] * accuracy[run], without a draw of its own: every path (the reference, the
# numpy and compiled kernels) reads the same uniforms, and the paper's teacher (speak = the
# feedback rate, correct = 1, accuracy = 1) gives the very same answers as before, bit for bit.

#: Discount of the optimal values Q* the value-aware teachers judge by (the paper's γ).
TEACHER_GAMMA = 0.9


class TeacherTables(NamedTuple):
    """What a teacher model says on a task, by state and action (see the section comment above)."""

    verdict: np.ndarray
    """``(S, A)`` int64 ±1: its answer when it is right about its own target."""
    speak: np.ndarray
    """``(S, A)`` float64: the probability that it speaks about the pair when it is taken."""
    correct: np.ndarray
    """``(S, A)`` float64: the probability that a spoken answer is the verdict (else its flip)."""


def optimal_values(task: ReachTask, gamma: float = TEACHER_GAMMA, sweeps: int = 2000) -> np.ndarray:
    """``(S, A)`` Q* of ``task`` (reward of the cell entered, discount ``gamma``) by value iteration."""
    reward = task.reward[task.next_state]
    value = np.zeros(task.n_states)
    for _ in range(sweeps):
        q = reward + gamma * value[task.next_state]
        new = q.max(axis=1)
        if np.array_equal(new, value):
            break
        value = new
    return np.asarray(reward + gamma * value[task.next_state], dtype=np.float64)


def value_gap(task: ReachTask) -> np.ndarray:
    """``(S, A)`` g = (Q*(s, a) − max over a' ≠ a of Q*(s, a')) / (max Q*(s, ·) − min Q*(s, ·)).

    Positive for the one best action, 0 for tied best actions, negative otherwise; scaled by the
    state's range of Q*, so a teacher's tolerance does not depend on how far the goal is.
    """
    q = optimal_values(task)
    order = np.sort(q, axis=1)
    best, second = order[:, -1:], order[:, -2:-1]
    others_best = np.where(q == best, second, best)
    spread = np.maximum(best - order[:, :1], 1e-12)
    return np.asarray((q - others_best) / spread, dtype=np.float64)


def goal_distance(task: ReachTask) -> np.ndarray:
    """``(S, A)`` the Chebyshev distance from each action's outcome cell to the true goal (moves)."""
    return np.asarray(np.abs(task.outcome_cells - np.asarray(task.goal_cell)).max(axis=2), dtype=np.int64)


@dataclass(frozen=True)
class TeacherModel:
    """A simulated teacher; subclasses name it (``name``) and cite their source in the docstring."""

    name: ClassVar[str] = ""

    def tables(self, task: ReachTask, feedback_rate: float) -> TeacherTables:
        """Its tables on ``task``; ``feedback_rate`` is the probability of speaking where it speaks at all."""
        raise NotImplementedError

    def run_accuracy(self, seed: int, runs: np.ndarray) -> np.ndarray:
        """``(len(runs),)`` float64 the factor on ``correct`` for each run number: 1 but for a crowd."""
        return np.ones(len(runs))

    def mean_accuracy(self) -> float:
        """The expected factor on ``correct`` over runs: 1 but for a crowd."""
        return 1.0

    def describe(self) -> dict[str, Any]:
        """Its name and parameters (recorded with every result)."""
        return {"name": self.name, **asdict(self)}


@dataclass(frozen=True)
class PaperTeacher(TeacherModel):
    """Section IV-A's teacher: a perfect oracle toward the goal it believes in, the distractor.

    It speaks on a fraction ``feedback_rate`` of actions and is always right about its own
    target; it is wrong about the true goal wherever the two goals' verdicts differ (the
    misled-goal teacher). With the distractor on the true goal it is a perfect teacher.
    """

    name: ClassVar[str] = "paper"

    def tables(self, task: ReachTask, feedback_rate: float) -> TeacherTables:
        shape = (task.n_states, task.n_actions)
        return TeacherTables(teacher_feedback(task), np.full(shape, float(feedback_rate)), np.ones(shape))


@dataclass(frozen=True)
class MistakeTeacher(TeacherModel):
    """B-Pref's *mistake* teacher (Lee et al. 2021, "B-Pref: Benchmarking Preference-Based
    Reinforcement Learning", NeurIPS Datasets and Benchmarks): an oracle of the true goal that
    flips each answer with probability ``error`` (B-Pref: 0.1, on a whole segment comparison).

    Adapted to per-action labels: the flip applies to each answer about an action. With
    ``error = 1 − p`` it is the teacher of known accuracy p the benchmark sweeps (40–100 %).
    """

    name: ClassVar[str] = "mistake"
    error: float = 0.1

    def __post_init__(self) -> None:
        if not 0.0 <= self.error <= 1.0:
            raise ValueError(f"mistake teacher: error {self.error} is outside [0, 1]")

    def tables(self, task: ReachTask, feedback_rate: float) -> TeacherTables:
        shape = (task.n_states, task.n_actions)
        return TeacherTables(true_feedback(task), np.full(shape, float(feedback_rate)), np.full(shape, 1.0 - self.error))


@dataclass(frozen=True)
class MyopicTeacher(TeacherModel):
    """B-Pref's *myopic* teacher (Lee et al. 2021): it weighs the last steps of a segment more
    (reward at step t by γ^(H−t), γ = 0.9), so it misjudges what happens far from what it sees.

    Adapted to per-action labels: there is no segment, so short sight is a horizon in space. An
    action whose outcome is within ``horizon`` moves of the true goal is judged right; beyond
    it every action earns the same −0.1 as far as the teacher can see, and it answers at
    chance (right with probability 0.5).
    """

    name: ClassVar[str] = "myopic"
    horizon: int = 4

    def tables(self, task: ReachTask, feedback_rate: float) -> TeacherTables:
        shape = (task.n_states, task.n_actions)
        correct = np.where(goal_distance(task) <= self.horizon, 1.0, 0.5)
        return TeacherTables(true_feedback(task), np.full(shape, float(feedback_rate)), correct)


@dataclass(frozen=True)
class SkipTeacher(TeacherModel):
    """B-Pref's *skip* teacher (Lee et al. 2021): it skips a query when neither segment reaches
    a reward worth judging (both returns below a threshold).

    Adapted to per-action labels: it stays silent about an action whose outcome is more than
    ``horizon`` moves from the true goal (nothing but the −0.1 step cost in view), and is an
    oracle of the true goal where it speaks.
    """

    name: ClassVar[str] = "skip"
    horizon: int = 4

    def tables(self, task: ReachTask, feedback_rate: float) -> TeacherTables:
        shape = (task.n_states, task.n_actions)
        speak = np.where(goal_distance(task) <= self.horizon, float(feedback_rate), 0.0)
        return TeacherTables(true_feedback(task), speak, np.ones(shape))


@dataclass(frozen=True)
class EqualTeacher(TeacherModel):
    """B-Pref's *equal* teacher (Lee et al. 2021): it calls two segments equally preferable when
    their returns differ by less than a threshold, a label of weight ½ to each side.

    Adapted to per-action labels: "as good as the best alternative" has no sign, so it adds
    nothing to Δ. It stays silent about an action whose scaled value gap to the best other
    action, :func:`value_gap`, is within ``tolerance`` (ties included), and is an oracle of the
    true goal elsewhere.
    """

    name: ClassVar[str] = "equal"
    tolerance: float = 0.05

    def tables(self, task: ReachTask, feedback_rate: float) -> TeacherTables:
        shape = (task.n_states, task.n_actions)
        speak = np.where(np.abs(value_gap(task)) <= self.tolerance, 0.0, float(feedback_rate))
        return TeacherTables(true_feedback(task), speak, np.ones(shape))


@dataclass(frozen=True)
class BoltzmannTeacher(TeacherModel):
    """A Boltzmann-rational teacher, whose errors fall with the value gap (the noise model of
    B-Pref's "stochastic" teacher and of Bradley-Terry reward learning, Christiano et al. 2017,
    applied to one action against its best alternative).

    P(correct | s, a) = σ(β · |g(s, a)|), with g the scaled value gap of :func:`value_gap`
    (Q* of the true task, γ = 0.9) and σ the logistic function: an answer about a clearly
    better or clearly worse action is almost always right, one about a near-tie is a coin flip.
    Its verdict is the true-goal oracle's.
    """

    name: ClassVar[str] = "boltzmann"
    beta: float = 10.0

    def tables(self, task: ReachTask, feedback_rate: float) -> TeacherTables:
        shape = (task.n_states, task.n_actions)
        correct = 1.0 / (1.0 + np.exp(-self.beta * np.abs(value_gap(task))))
        return TeacherTables(true_feedback(task), np.full(shape, float(feedback_rate)), correct)


@dataclass(frozen=True)
class CrowdTeacher(TeacherModel):
    """A heterogeneous crowd: each run is taught by another participant, whose accuracy is drawn
    from Beta(``a``, ``b``) (default Beta(8, 2): mean 0.8, sd 0.12, the paper's 80 % on average).

    Each participant is an oracle of the true goal that answers right with their accuracy.
    The accuracy of run r is drawn from its own stream, ``SeedSequence(seed, spawn_key=(r,
    CROWD_STREAM))``, so every learner of run r meets the same participant (paired seeds),
    whatever the chunking.
    """

    name: ClassVar[str] = "crowd"
    a: float = 8.0
    b: float = 2.0

    def __post_init__(self) -> None:
        if self.a <= 0 or self.b <= 0:
            raise ValueError(f"crowd teacher: Beta({self.a}, {self.b}) needs positive parameters")

    def tables(self, task: ReachTask, feedback_rate: float) -> TeacherTables:
        shape = (task.n_states, task.n_actions)
        return TeacherTables(true_feedback(task), np.full(shape, float(feedback_rate)), np.ones(shape))

    def mean_accuracy(self) -> float:
        return self.a / (self.a + self.b)

    def run_accuracy(self, seed: int, runs: np.ndarray) -> np.ndarray:
        return np.array([np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(int(r), CROWD_STREAM))).beta(
            self.a, self.b) for r in runs], dtype=np.float64)


#: The key that separates a crowd's accuracy streams from the learners' (ASCII "crwd").
CROWD_STREAM = 0x63727764

#: Teacher models by name.
TEACHERS: dict[str, type[TeacherModel]] = {
    model.name: model
    for model in (PaperTeacher, MistakeTeacher, MyopicTeacher, SkipTeacher, EqualTeacher, BoltzmannTeacher, CrowdTeacher)
}


def make_teacher(text: str) -> TeacherModel:
    """A teacher from ``NAME`` or ``NAME:key=value,key=value``, e.g. ``mistake:error=0.3``.

    Raises ValueError (one line) for an unknown name or parameter.
    """
    name, _, rest = text.strip().partition(":")
    if name not in TEACHERS:
        raise ValueError(f"--teacher: unknown teacher {name!r} (use {', '.join(TEACHERS)})")
    model = TEACHERS[name]
    fields = {f.name: f.type for f in dataclass_fields(model)}
    params: dict[str, float] = {}
    for item in filter(None, (p.strip() for p in rest.split(","))):
        key, _, value = item.partition("=")
        if key not in fields:
            raise ValueError(f"--teacher: {name} has no parameter {key!r} (it has {', '.join(fields) or 'none'})")
        try:
            params[key] = int(value) if fields[key] in (int, "int") else float(value)
        except ValueError:
            raise ValueError(f"--teacher: {key}={value!r} is not a number") from None
    return model(**params)


def teacher_answer(tables: TeacherTables, s: int, a: int, u: float, accuracy: float = 1.0) -> int:
    """What the teacher says about (s, a) given the step's feedback uniform ``u``: 0 (silent) or ±1.

    The rule every path follows (the kernels are its twins): it speaks iff u < speak; it
    flips its verdict iff u < speak · (1 − correct · accuracy).
    """
    speak = float(tables.speak[s, a])
    if not u < speak:
        return 0
    verdict = int(tables.verdict[s, a])
    return -verdict if u < speak * (1.0 - float(tables.correct[s, a]) * accuracy) else verdict
