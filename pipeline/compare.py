"""Pairwise comparisons of robot clips (the ``compare`` mode): clips, pairs, and a reward learned from choices.

A participant sees two clips of the robot and chooses the better one (Christiano et al. 2017,
"Deep reinforcement learning from human preferences", the form of feedback the paper cites as
its [18]). Everything here is pure and seeded; the server stores the pairs it showed and the
choices, and replays them through the same functions.

- A :class:`Clip` is ``k`` steps of the task's own dynamics (:class:`pipeline.task.ReachTask`,
  all nine moves, a move off the grid stays) from a stated start cell, so the move atlas
  (every move from every cell, rendered once) plays it with no new rendering. The pool has
  the windows of the study's main paths (the paper's four paths), clips of a uniformly
  random policy, and clips of an ε-greedy policy of the current learner (the greedy policy
  of the Q-values the current learned reward gives, by value iteration on the task's known
  dynamics).
- The reward model is Bradley-Terry over the task's state-action features: the feature of
  a move ``(s, a)`` is the one-hot of the cell it enters (the task's reward depends on that
  cell alone), a clip's features are their sum, ``R(clip) = w · φ(clip)`` and
  ``P(left preferred) = σ(R(left) - R(right))``; "equally good" counts as ½ to each side,
  "can't tell" is left out (B-Pref's skip). It is fitted by L2-penalised maximum likelihood.
- Pairs are chosen at random or actively: an ensemble of reward models, each fitted to a
  bootstrap resample of the answers stored so far, and the pair whose predicted preference
  varies most across the ensemble is shown (the ``imitation`` library's
  ``PreferenceComparisons`` with an ensemble's disagreement as the active-selection score).
  The ensemble is refitted once every ``refit_every`` answers, from the first answers in
  the order they were stored; which answers a pair saw is stored with it (its ``basis``),
  so the pair is a function of (settings, seed, participant, trial, those answers) and
  ``compare-replay`` recomputes it. (The server fits beside its writer and chooses from the
  last ensemble whose fit has finished, so a pair's basis may lag: see app.services.compare.)
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cache, cached_property
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from threadpoolctl import ThreadpoolController

from pipeline.actions import ACTIONS, action_between
from pipeline.task import Cell, ReachTask

if TYPE_CHECKING:
    from pipeline.study import StudyDefinition

#: a participant's answer; "equal" and "cant_tell" only where the study offers them
Choice = Literal["left", "right", "equal", "cant_tell"]
CHOICES: tuple[str, ...] = ("left", "right", "equal", "cant_tell")
#: the role of a shown pair: practice (first, never analysed), catch (one clip clearly better) or main
PairRole = Literal["practice", "catch", "main"]
#: the discount of the current learner's value iteration (the paper's γ, Section IV)
LEARNER_GAMMA = 0.9


class CompareSettings(BaseModel):
    """The ``[compare]`` table of a study TOML. The task (grid, start, cubes, paths) is the study's.

    Defaults (argued in docs/compare/index.md): 12 main pairs of 3-move clips (2.4 s each,
    played side by side), 1 practice pair first and the study's catch pairs mixed in, so a
    session is 15 pairs of about 8-10 s, some 2-3 minutes.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    segment_steps: int = Field(default=3, ge=1, le=20, description="k: the moves of one clip")
    selection: Literal["active", "random"] = Field(
        default="active", description="active: the pair the reward ensemble disagrees on most; random: uniform")
    pairs: int = Field(default=12, ge=1, le=200, description="main pairs per participant")
    practice_pairs: int = Field(default=1, ge=0, le=5, description="pairs shown first and never analysed")
    allow_equal: bool = Field(default=True, description="offer 'Equally good'")
    allow_cant_tell: bool = Field(default=False, description="offer 'Can't tell'")
    random_clips: int = Field(default=6, ge=0, le=100, description="clips of a uniformly random policy")
    learner_clips: int = Field(default=4, ge=0, le=100, description="clips of the current learner's ε-greedy policy")
    epsilon: float = Field(default=0.2, ge=0.0, le=1.0, description="the learner clips' exploration rate")
    starts: tuple[Cell, ...] = Field(
        default=(), description="start cells of the random and learner clips; default the study's start")
    ensemble: int = Field(default=5, ge=2, le=50, description="bootstrap reward models for active selection")
    refit_every: int = Field(default=10, ge=1, le=1000, description="answers between two refits of the ensemble")
    l2: float = Field(default=1.0, gt=0.0, description="the reward model's L2 penalty on w")
    seed: int = Field(default=0, ge=0, description="root seed of the clips, the pairs and the bootstrap")


@dataclass(frozen=True)
class Clip:
    """``len(actions)`` moves from ``start``; ``source`` says where it came from ("path:goal-left", "random",
    "learner", "catch:name"). Two clips with the same start and moves are the same clip (:attr:`key`)."""

    source: str
    start: Cell
    actions: tuple[int, ...]

    @cached_property  # a frozen dataclass keeps its __dict__: the key is built once per clip
    def key(self) -> str:
        """``"x,y:a1-a2-..."``: the clip's identity (actions are indices into pipeline.actions.ACTIONS)."""
        return f"{self.start[0]},{self.start[1]}:" + "-".join(str(a) for a in self.actions)

    def cells(self, task: ReachTask) -> list[Cell]:
        """The cells visited, start first: ``len(actions) + 1`` of them."""
        s = task.state_index(self.start)
        out = [self.start]
        for a in self.actions:
            s = int(task.next_state[s, a])
            out.append((int(task.cells[s][0]), int(task.cells[s][1])))
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"source": self.source, "start": list(self.start), "actions": list(self.actions)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Clip:
        return cls(str(d["source"]), (int(d["start"][0]), int(d["start"][1])), tuple(int(a) for a in d["actions"]))


@dataclass(frozen=True)
class Comparison:
    """One stored answer: the two clips as shown and the choice."""

    left: Clip
    right: Clip
    choice: str


@dataclass(frozen=True)
class Pair:
    """A pair to show: its role, its clips (left, right) and, for a catch pair, the right answer."""

    role: PairRole
    left: Clip
    right: Clip
    expected: str | None = None


@dataclass(frozen=True)
class Fitted:
    """What a basis gives a pair's choice: the reward ensemble fitted to its answers and the pool it makes."""

    models: np.ndarray
    """``(ensemble, S)``: the bootstrap reward models (:meth:`ComparePlan.ensemble`)."""
    pool: list[Clip]
    """The clips main pairs are drawn from (:meth:`ComparePlan.pool`)."""
    scores: np.ndarray
    """``(ensemble, len(pool))``: each model's return of each pool clip."""


def features(task: ReachTask, clip: Clip) -> np.ndarray:
    """``(S,)`` float64: how often the clip enters each cell (the one-hot of each move's next cell, summed)."""
    phi = np.zeros(task.n_states)
    for cell in clip.cells(task)[1:]:
        phi[task.state_index(cell)] += 1.0
    return phi


def true_return(task: ReachTask, clip: Clip) -> float:
    """The task's reward summed over the clip's moves (Section IV-A's reward for each cell entered)."""
    return float(features(task, clip) @ task.reward)


def targets_of(choices: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """``(y, used)``: y = 1 for left, 0 for right, ½ for equal; ``used`` False for "can't tell"."""
    y = np.array([{"left": 1.0, "right": 0.0, "equal": 0.5}.get(c, np.nan) for c in choices], dtype=np.float64)
    return np.nan_to_num(y), ~np.isnan(y)


def fit_bradley_terry(differences: np.ndarray, y: np.ndarray, weights: np.ndarray, l2: float,
                      tolerance: float = 1e-10) -> np.ndarray:
    """The reward weights ``w`` ``(F,)`` maximising Σ weights·[y log σ(d·w) + (1-y) log σ(-d·w)] - l2/2 |w|².

    ``differences`` ``(n, F)`` are φ(left) - φ(right), ``y`` ``(n,)`` the targets in [0, 1],
    ``weights`` ``(n,)`` how often each answer counts (a bootstrap's counts). The problem is
    strictly convex (the L2 term), so Newton's method from w = 0, halving a step that does
    not lower the loss, finds its one optimum in a few steps (F is the grid's cells: small).
    """
    n_features = differences.shape[1]
    w = np.zeros(n_features)
    if differences.shape[0] == 0 or not weights.any():
        return w

    def loss(v: np.ndarray) -> float:
        z = differences @ v
        # -log σ(z) = logaddexp(0, -z): stable for either sign
        return float(weights @ (y * np.logaddexp(0.0, -z) + (1.0 - y) * np.logaddexp(0.0, z))) + 0.5 * l2 * float(v @ v)

    current = loss(w)
    for _ in range(100):
        p = 0.5 * (1.0 + np.tanh(0.5 * (differences @ w)))  # σ(z) without overflow
        gradient = differences.T @ (weights * (p - y)) + l2 * w
        hessian = (differences.T * (weights * p * (1.0 - p))) @ differences + l2 * np.eye(n_features)
        step: np.ndarray = np.linalg.solve(hessian, gradient)
        size = 1.0
        while True:
            trial = w - size * step
            value = loss(trial)
            if value <= current or size < 1e-8:
                break
            size *= 0.5
        w, previous, current = trial, current, value
        if previous - current <= tolerance * max(1.0, abs(current)):
            break
    return w


@cache
def _blas() -> ThreadpoolController:
    """The process's BLAS thread pools (inspected once: threadpoolctl reads the loaded libraries)."""
    return ThreadpoolController()


def bootstrap_ensemble(differences: np.ndarray, y: np.ndarray, n_models: int, l2: float,
                       rng: np.random.Generator) -> np.ndarray:
    """``(n_models, F)``: one Bradley-Terry fit per bootstrap resample (multinomial counts) of the ``n`` answers.

    BLAS runs on one thread here. Why: the matrices are small ((n, F) with F the grid's cells),
    and OpenBLAS's threads spin for work: on a busy 2-core machine a 5-model fit of 2,400 answers
    took 430 ms of CPU with its threads and 18 ms without (BENCHMARKS.md, compare mode). One
    thread also keeps the sums in one order wherever the fit runs (the server, compare-replay).
    """
    n = differences.shape[0]
    models = np.zeros((n_models, differences.shape[1]))
    with _blas().limit(limits=1, user_api="blas"):
        for m in range(n_models):
            counts = rng.multinomial(n, np.full(n, 1.0 / n)).astype(np.float64) if n else np.zeros(0)
            models[m] = fit_bradley_terry(differences, y, counts, l2)
    return models


def preference(models: np.ndarray, phi_left: np.ndarray, phi_right: np.ndarray) -> np.ndarray:
    """``(n_models, n_pairs)``: each model's P(left preferred) for pairs given as ``(n_pairs, F)`` features."""
    z = models @ (phi_left - phi_right).T
    p: np.ndarray = 0.5 * (1.0 + np.tanh(0.5 * z))
    return p


def greedy_q(task: ReachTask, cell_reward: np.ndarray, gamma: float = LEARNER_GAMMA, sweeps: int = 200) -> np.ndarray:
    """``(S, A)``: the Q-values of ``cell_reward`` ``(S,)`` (the reward for entering each cell), by value iteration."""
    q = np.zeros((task.n_states, task.n_actions))
    r = cell_reward[task.next_state]
    for _ in range(sweeps):
        q = r + gamma * q.max(axis=1)[task.next_state]
    return q


@dataclass
class ComparePlan:
    """What a comparison study shows: the task, the fixed clips, the catch pairs and each session's schedule."""

    settings: CompareSettings
    task: ReachTask
    fixed: list[Clip]
    catch: list[tuple[Clip, Clip]]
    """(better, worse) clips of each catch pair."""
    starts: tuple[Cell, ...]
    # caches: what a pair's choice recomputes from the same inputs (keyed by them)
    _ensembles: dict[tuple[tuple[str, str, str], ...], np.ndarray] = field(default_factory=dict, repr=False)
    _pools: dict[tuple[tuple[str, str, str], ...], list[Clip]] = field(default_factory=dict, repr=False)
    _features: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def features_of(self, clip: Clip) -> np.ndarray:
        """:func:`features` of the clip, computed once per clip."""
        phi = self._features.get(clip.key)
        if phi is None:
            phi = self._features[clip.key] = features(self.task, clip)
        return phi

    @property
    def trials(self) -> int:
        """Pairs one participant answers: practice, main and catch."""
        return self.settings.practice_pairs + self.settings.pairs + len(self.catch)

    def role(self, seq: int) -> PairRole:
        """The role of a session's ``seq``-th pair (from 0): practice first, the catch pairs spread evenly."""
        s = self.settings
        if seq < s.practice_pairs:
            return "practice"
        i = seq - s.practice_pairs
        return "catch" if i in self._catch_positions() else "main"

    def _catch_positions(self) -> set[int]:
        n_catch, total = len(self.catch), self.settings.pairs + len(self.catch)
        return {round((j + 1) * total / (n_catch + 1)) - 1 for j in range(n_catch)}

    def catch_index(self, seq: int) -> int:
        """Which catch pair the ``seq``-th pair is (the catch pairs in turn)."""
        before = sorted(self._catch_positions())
        return before.index(seq - self.settings.practice_pairs) % len(self.catch)

    # ------------------------------------------------------------------ the model
    def basis(self, n_answers: int) -> int:
        """The answers the ensemble was fitted to when ``n_answers`` main answers were stored: a multiple of refit_every."""
        every = self.settings.refit_every
        return (n_answers // every) * every

    def ensemble(self, answers: Sequence[Comparison]) -> np.ndarray:
        """``(ensemble, S)``: the bootstrap reward models fitted to ``answers`` (cached by the answers)."""
        key = _answers_key(answers)
        cached = self._ensembles.get(key)
        if cached is not None:
            return cached
        d, y = self.design(answers)
        rng = np.random.default_rng([self.settings.seed, 3, len(answers)])
        models = bootstrap_ensemble(d, y, self.settings.ensemble, self.settings.l2, rng)
        if len(self._ensembles) > 64:
            self._ensembles.clear()
        self._ensembles[key] = models
        return models

    def design(self, answers: Sequence[Comparison]) -> tuple[np.ndarray, np.ndarray]:
        """``(differences (n, S), y (n,))`` of the answers that state a preference ("can't tell" left out)."""
        y, used = targets_of([a.choice for a in answers])
        rows = [self.features_of(a.left) - self.features_of(a.right) for a, u in zip(answers, used) if u]
        d = np.array(rows) if rows else np.zeros((0, self.task.n_states))
        return d, y[used]

    # ------------------------------------------------------------------ the pool
    def learner_clips(self, answers: Sequence[Comparison]) -> list[Clip]:
        """Clips of the ε-greedy policy of the learner the answers train (the ensemble's mean reward)."""
        s = self.settings
        if s.learner_clips == 0:
            return []
        reward = self.ensemble(answers).mean(axis=0)
        q = greedy_q(self.task, reward)
        rng = np.random.default_rng([s.seed, 2, len(answers)])
        clips = []
        for i in range(s.learner_clips):
            start = self.starts[i % len(self.starts)]
            state, moves = self.task.state_index(start), []
            for _ in range(s.segment_steps):
                explore, a_random = rng.random(), int(rng.integers(self.task.n_actions))
                a = a_random if explore < s.epsilon else int(np.argmax(q[state]))
                moves.append(a)
                state = int(self.task.next_state[state, a])
            clips.append(Clip("learner", start, tuple(moves)))
        return clips

    def pool(self, answers: Sequence[Comparison]) -> list[Clip]:
        """The clips pairs are drawn from after ``answers``: the fixed ones and the current learner's, each key once."""
        key = _answers_key(answers)
        cached = self._pools.get(key)
        if cached is not None:
            return cached
        out, seen = [], set()
        for clip in [*self.fixed, *self.learner_clips(answers)]:
            if clip.key not in seen:
                seen.add(clip.key)
                out.append(clip)
        if len(self._pools) > 64:
            self._pools.clear()
        self._pools[key] = out
        return out

    def fitted(self, answers: Sequence[Comparison]) -> Fitted:
        """The :class:`Fitted` of a basis's ``answers``: the ensemble, the pool and their scores."""
        models, pool = self.ensemble(answers), self.pool(answers)
        return Fitted(models, pool, models @ np.array([self.features_of(c) for c in pool]).T)

    # ------------------------------------------------------------------ choosing a pair
    def choose(self, participant: int, seq: int, answers: Sequence[Comparison],
               shown: Sequence[tuple[str, str]] = (), fitted: Fitted | None = None) -> Pair:
        """The ``seq``-th pair of participant ``participant`` given the first main ``answers`` (its basis).

        ``shown``: the (left key, right key) pairs this participant has seen; a main pair is
        one not yet shown to them while any is left. Left and right are a seeded coin.
        ``fitted``: ``self.fitted(answers)`` when the caller has it already (the server fits
        beside its writer); the same pair either way.
        """
        s = self.settings
        rng = np.random.default_rng([s.seed, 4, participant, seq])
        role = self.role(seq)
        if role == "catch":
            better, worse = self.catch[self.catch_index(seq)]
            if rng.random() < 0.5:
                return Pair("catch", better, worse, "left")
            return Pair("catch", worse, better, "right")
        if role == "main":
            fitted = fitted if fitted is not None else self.fitted(answers)
            pool = fitted.pool
        else:
            pool = [c for c in self.fixed if c.source.startswith("path:")]
        pool = pool if len(pool) >= 2 else self.fixed
        candidates = [(i, j) for i in range(len(pool)) for j in range(i + 1, len(pool))]
        seen = {frozenset(p) for p in shown}
        fresh = [(i, j) for i, j in candidates if frozenset((pool[i].key, pool[j].key)) not in seen]
        candidates = fresh or candidates
        order = rng.permutation(len(candidates))
        if role == "main" and s.selection == "active":
            assert fitted is not None  # set above for a main pair
            scores = fitted.scores if pool is fitted.pool else \
                fitted.models @ np.array([self.features_of(c) for c in pool]).T  # (models, clips)
            i, j = np.array([candidates[k] for k in order]).T
            spread = (0.5 * (1.0 + np.tanh(0.5 * (scores[:, i] - scores[:, j])))).var(axis=0)
            # the first maximum in the seeded order: ties (e.g. before any answer) are broken at random
            pick = candidates[order[int(np.argmax(np.round(spread, 12)))]]
        else:
            pick = candidates[order[0]]
        a, b = pool[pick[0]], pool[pick[1]]
        if rng.random() < 0.5:
            a, b = b, a
        return Pair(role, a, b)


def _answers_key(answers: Sequence[Comparison]) -> tuple[tuple[str, str, str], ...]:
    return tuple((a.left.key, a.right.key, a.choice) for a in answers)


def plan_for(study: StudyDefinition) -> ComparePlan:
    """The plan of a compare-mode study: its task, fixed clips (path windows, random) and catch pairs.

    Raises ValueError when the study has no [compare] settings, or catch paths that do not
    make a pair (one whose moves are all good and one whose moves are all bad).
    """
    s = study.compare
    if s is None:
        raise ValueError(f"study {study.id!r} is not in the compare mode")
    task = ReachTask(grid=study.grid_size, goal=study.goal, distractor=study.distractor, start=study.start,
                     steps=s.segment_steps)
    starts = s.starts or (study.start,)
    fixed: list[Clip] = []
    k = s.segment_steps
    for path in study.paths:
        if path.role != "main":
            continue
        moves = [action_between(a, b) for a, b in zip(path.cells, path.cells[1:])]
        for offset in range(max(1, len(moves) - k + 1)):
            fixed.append(Clip(f"path:{path.name}", path.cells[offset], tuple(moves[offset:offset + k])))
    rng = np.random.default_rng([s.seed, 1])
    for i in range(s.random_clips):
        fixed.append(Clip("random", starts[i % len(starts)], tuple(int(a) for a in rng.integers(len(ACTIONS), size=k))))
    unique: dict[str, Clip] = {}
    for clip in fixed:
        unique.setdefault(clip.key, clip)
    good, bad = [], []
    for clip_index in study.clips_of_role("catch"):
        path = study.paths[clip_index]
        verdicts = {a.told_good for a in study.shown_actions() if a.clip == clip_index}
        clip = Clip(f"catch:{path.name}", path.cells[0],
                    tuple(action_between(a, b) for a, b in zip(path.cells, path.cells[1:])))
        if verdicts == {True}:
            good.append(clip)
        elif verdicts == {False}:
            bad.append(clip)
    if study.clips_of_role("catch") and not (good and bad):
        raise ValueError(f"study {study.id!r}: a catch pair needs a catch path whose moves are all good and one whose "
                         "moves are all bad")
    catch = [(g, b) for g in good for b in bad]
    return ComparePlan(s, task, list(unique.values()), catch, tuple(starts))


def replay_pairs(plan: ComparePlan, trials: Sequence[dict[str, Any]], answers: Sequence[Comparison]) -> list[str]:
    """Recompute every shown pair; the differences from what was stored (empty: exact).

    ``trials``: each shown pair as stored, ``{"participant", "seq", "role", "left", "right",
    "basis"}`` (clips as :meth:`Clip.to_dict`), in (participant, seq) order; ``answers``: the
    main answers in the order they were stored (a pair's basis is a prefix of them).
    """
    differences = []
    shown: dict[int, list[tuple[str, str]]] = {}
    for t in trials:
        participant, seq, basis = int(t["participant"]), int(t["seq"]), int(t["basis"])
        again = plan.choose(participant, seq, answers[:basis], shown.get(participant, []))
        stored = (t["role"], Clip.from_dict(t["left"]).key, Clip.from_dict(t["right"]).key)
        replayed = (again.role, again.left.key, again.right.key)
        if stored != replayed:
            differences.append(f"participant {participant} pair {seq}: stored {stored}, replayed {replayed}")
        if t["role"] == "main":
            shown.setdefault(participant, []).append((stored[1], stored[2]))
    return differences
