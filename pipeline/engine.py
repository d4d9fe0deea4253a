"""The batched engine: many runs of many learners on one task, advanced in lockstep.

Every (agent, run) pair is one row of a batch of R = n_agents × runs rows. Each row
owns a Q table, a feedback table Δ and (for CLEAR) a naive Bayes model. Every row runs
episode e before any row starts e + 1, and CLEAR trains all its rows between episodes.
The compiled kernel splits a large batch into passes of consecutive runs, each pass
in lockstep, so that a pass's tables fit the CPU cache (:data:`PASS_TABLE_BYTES`).
Within an episode, the compiled kernel (:mod:`pipeline.kernel`, the default) advances
the rows one after another. The numpy kernel instead advances all rows with one numpy
operation per step. Neither has a Python loop over runs. State is
O(R × S × A): one table line per row and state holding Q, V and Δ (128 bytes for 9
actions, about 14 bytes per row, state and action); callers bound memory by passing
fewer runs per call and ``first_run`` to continue the same random streams.

Random stream (shared with :mod:`pipeline.reference`): row (agent, run) draws from
``numpy.random.Generator(PCG64(SeedSequence(seed, spawn_key=(run, agent.stream_key))))``,
so a row's numbers depend only on the seed, the run number and the agent's settings,
never on the other rows of the batch. Per episode it draws ``1 + 2·T`` uniforms in this
order: the start cell (``floor(u·n_starts)``), then per step t the action uniform
(inverse-CDF over the policy) and the feedback uniform (the teacher's answer, pipeline.teacher.teacher_answer).
All of them are drawn even when an episode ends early at the goal. A CLEAR row with
``prediction="sample"`` has a second stream, :func:`prediction_stream`, from which it
draws ``T·A`` uniforms per episode: number ``t·A + a`` draws pred_s of the pair (s_t, a)
at step t (the same number serves the request and, with ``filter_at="arrival"``, the
signal that arrives on that pair at that step).
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from scipy.special import log_expit, logit

from pipeline.clear import (CLEARConfig, SLOPE_SIGN, encode_sparse, episode_label, log_likelihood_tables, n_features,
                            probabilities_from_jll, sample_prediction)
from pipeline.filters import MAX_PARAMS, ClearFilter, Filter, check_config, filter_of, new_state
from pipeline.nb import CLEAR_CLASSES, FALL, RISE, STAGNATE, BatchedMultinomialNB
from pipeline.numpy_step import NumpyStep
from pipeline.policy import feedback_log_probs
from pipeline.task import ReachTask
from pipeline.teacher import FEEDBACK_RATE, PaperTeacher, TeacherModel, TeacherTables, true_feedback

if TYPE_CHECKING:
    from pipeline.kernel import ClearArrays

AGENT_KINDS = ("q", "ps", "clear")
KERNELS = ("numba", "numpy")
"""How :func:`run_batch` advances an episode: "numba" (default) runs the compiled kernel of
:mod:`pipeline.kernel`; "numpy" runs the same steps as whole-batch numpy operations."""


@dataclass(frozen=True)
class AgentSpec:
    """One learner: Q-learning, Policy Shaping with trust C, or CLEAR feeding Policy Shaping."""

    kind: str = "q"
    """"q" (no feedback), "ps" (Policy Shaping on the teacher's Δ) or "clear"."""
    C: float = 0.5
    """Policy Shaping trust in [0, 1] for kind "ps"; kind "clear" uses clear.C."""
    alpha: float = 0.9
    """Q-learning rate (Section IV: 0.9)."""
    gamma: float = 0.9
    """Discount (Section IV: 0.9)."""
    tau: float = 0.9
    """Initial Boltzmann temperature (Section IV: 0.9)."""
    tau_decay: float = 0.999
    """τ is multiplied by this after every episode (Section IV: 0.999)."""
    clear: CLEARConfig = field(default_factory=CLEARConfig)
    """CLEAR's settings; used by kind "clear" only."""

    def __post_init__(self) -> None:
        if self.kind not in AGENT_KINDS:
            raise ValueError(f"agent kind must be one of {AGENT_KINDS}, got {self.kind!r}")
        if not 0.0 <= self.C <= 1.0:
            raise ValueError(f"C must be in [0, 1], got {self.C}")
        if not (self.tau > 0 and self.tau_decay > 0):
            raise ValueError("tau and tau_decay must be positive")
        if self.kind == "clear":
            check_config(self.clear)

    @property
    def trust(self) -> float:
        """The C that Policy Shaping uses: 0.5 (no effect) for "q", C for "ps", clear.C for "clear"."""
        return {"q": 0.5, "ps": self.C, "clear": self.clear.C}[self.kind]

    @property
    def stream_key(self) -> int:
        """A 32-bit digest of the settings that matter to this kind: the random stream's key."""
        settings = asdict(self)
        if self.kind != "clear":
            settings.pop("clear")
        else:  # the filter draws no random number: every filter runs on the same ones (paired seeds)
            settings["clear"].pop("filter")
            settings["clear"].pop("filter_params")
        if self.kind != "ps":
            settings.pop("C")
        return zlib.crc32(json.dumps(settings, sort_keys=True).encode())


def agent_stream(seed: int, run: int, agent: AgentSpec) -> np.random.Generator:
    """The random stream of one (agent, run) row; see the module docstring."""
    return _stream(seed, run, agent.stream_key)


def prediction_stream(seed: int, run: int, agent: AgentSpec) -> np.random.Generator:
    """The stream of a CLEAR row's sampled predictions (``prediction="sample"``): a child of
    the row's own seed, so the row's main stream is the same under either prediction."""
    return _stream(seed, run, agent.stream_key, 1)


@dataclass
class BatchResult:
    """What :func:`run_batch` returns."""

    returns: np.ndarray
    """``(n_agents, runs, episodes)`` float64: each episode's return (sum of rewards)."""
    p_star: np.ndarray
    """``(n_agents,)``: fraction of the feedback given (over all runs) that agrees with the
    true-goal oracle; NaN if no feedback was given."""
    feedback_given: np.ndarray
    """``(n_agents, runs)`` int64: how many feedback signals the teacher gave."""
    feedback_agreeing: np.ndarray
    """``(n_agents, runs)`` int64: how many of them agree with the true-goal oracle."""
    passed: np.ndarray
    """``(n_agents, runs)`` int64: feedback values the learner used, one per action and step
    where the value fed to Policy Shaping is non-zero (the teacher's Δ for Policy Shaping,
    CLEAR's output for CLEAR; 0 for Q-learning)."""
    passed_agreeing: np.ndarray
    """``(n_agents, runs)`` int64: how many of them have the sign of the true-goal oracle's verdict."""
    spoken: np.ndarray
    """``(n_agents, runs)`` int64: of ``passed``, those on pairs the teacher spoke about (the Δ the
    filter read was non-zero: kept or turned); ``passed - spoken`` the filter added."""
    spoken_agreeing: np.ndarray
    """``(n_agents, runs)`` int64: of ``spoken``, those with the sign of the true-goal oracle's verdict."""
    classifiers: dict[int, BatchedMultinomialNB]
    """Agent index -> its runs' final classifiers (one model per run), CLEAR agents only."""


class _ClearRows:
    """CLEAR's state for the first ``n`` rows of a batch (CLEAR rows come first).

    Each row has its own naive Bayes model; rows that share a feature encoding form a
    contiguous group with one :class:`BatchedMultinomialNB`. The per-step work is done
    for all CLEAR rows at once from two tables rebuilt once per episode after training:
    ``by_state`` ``(K, n·S)`` (class prior + log likelihood of the state's features,
    line i·S + s) and ``by_action`` ``(K, A, n)``.
    """

    def __init__(self, configs: list[CLEARConfig], task: ReachTask, logit_c: np.ndarray,
                 kernel: str = "numpy", *, episodes: int) -> None:
        n = len(configs)
        self.kernel = kernel
        self.groups: list[tuple[slice, str, BatchedMultinomialNB]] = []
        start = 0
        while start < n:
            stop = start
            while stop < n and configs[stop].features == configs[start].features:
                stop += 1
            features = configs[start].features
            self.groups.append((slice(start, stop), features, BatchedMultinomialNB(
                stop - start, n_features(task.grid, task.n_actions, features),
                np.array([c.alpha for c in configs[start:stop]]),
                fit_prior=np.array([c.prior == "fitted" for c in configs[start:stop]]))))
            start = stop
        # The filter of each row (pipeline.filters): the paper's rule is computed inline below,
        # every other filter by its own decide() on the rows that name it (grouped by filter).
        filters = [filter_of(c) for c in configs]
        self.filter_code = np.array([f.code for f in filters], dtype=np.int64)
        self.filter_params = np.array([f.parameter_array() for f in filters]).reshape(n, MAX_PARAMS)
        self.filter_groups: list[tuple[Filter, np.ndarray]] = []
        for f in filters:
            if f.code != ClearFilter.code and not any(type(g) is type(f) and g.params == f.params
                                                      for g, _ in self.filter_groups):
                self.filter_groups.append((f, np.array([type(h) is type(f) and h.params == f.params for h in filters])))
        self.stateful = np.array([f.stateful for f in filters])
        self.any_stateful = bool(self.stateful.any())
        self.trust = np.array([c.C for c in configs])
        self.filter_state = new_state((n,))
        self.keep_untrained = np.array([c.before_training == "keep" for c in configs])
        self.sampled = np.array([c.prediction == "sample" for c in configs])
        self.arrival = np.array([c.filter_at == "arrival" for c in configs])
        # Untrained, a request row passes Δ or 0; an arrival row its filtered sum (which
        # before training holds the kept signals, or nothing).
        self.pass_untrained = self.keep_untrained | self.arrival
        self.any_sampled = bool(self.sampled.any())
        self.any_arrival = bool(self.arrival.any())
        self.skip_first = np.array([c.first_episode_label == "skip" for c in configs])
        self.add_scale = _same_for_all(np.array([c.add_scale for c in configs]))
        # add_scale·(1/x) = add_scale/x exactly when add_scale is 0 or a power of two
        # (scaling by 2^k commutes with rounding; here 1 <= x <= K), saving one operation.
        mantissa, exponent = np.frexp(self.add_scale)
        self.scale_by_division = isinstance(self.add_scale, float) and (
            self.add_scale == 0.0 or (mantissa == 0.5 and -1000 < exponent < 1000))
        self.logit_c = logit_c
        self.neg_logit_c = -logit_c
        self.finite_c = bool(np.isfinite(logit_c).all())
        observed = np.array([c.initial_r == "observed" for c in configs])
        self.r_max = np.where(observed, -np.inf, 0.0)
        self.r_min = np.where(observed, np.inf, 0.0)
        self.best_pairs = np.zeros((n, task.n_states * task.n_actions), dtype=bool)
        self.pair_offset = np.arange(n)[:, None] * (task.n_states * task.n_actions)
        # Each pair's three non-zero features (pipeline.clear.encode_sparse): indices and
        # values (None: all 1), by pair s·A + a.
        pair_cells = np.repeat(task.cells, task.n_actions, axis=0)
        pair_actions = np.tile(np.arange(task.n_actions), task.n_states)
        self.samples = []
        for _, features, _ in self.groups:
            index, value = encode_sparse(pair_cells, pair_actions, task.grid, features)
            self.samples.append((np.ascontiguousarray(index), None if features == "onehot" else value))
        self._ones = np.ones((task.n_states * task.n_actions, 3))
        n_classes = len(CLEAR_CLASSES)
        self.by_state = np.empty((n_classes, n * task.n_states))
        self.by_action = np.empty((n_classes, task.n_actions, n))
        self.trained = np.zeros(n, dtype=bool)
        # Per group, its model's α (one per row) and whether its log probabilities may be
        # computed in the kernel (pipeline.kernel.nb_log_probs): the counts start at 0 and
        # grow by e² times feature values, so with whole α and whole feature values, and a
        # class's smoothed total below 2^53 after ``episodes`` episodes, every sum is of
        # whole numbers and exact in any order.
        self._alpha = [np.ascontiguousarray(model._alpha[:, 0, 0]) for _, _, model in self.groups]
        self._fit_prior = [np.ascontiguousarray(model._fit_prior[:, 0]) for _, _, model in self.groups]
        squares = episodes * (episodes + 1) * (2 * episodes + 1) // 6  # Σ e² over the episodes
        self.whole_counts: list[bool] = []
        for alpha, (_, _, model), (_, feature_value) in zip(self._alpha, self.groups, self.samples):
            largest = 1.0 if feature_value is None else float(np.max(feature_value, initial=0.0))
            bound = 3 * largest * task.n_steps * squares + float(alpha.max()) * model.n_features
            self.whole_counts.append(bool(np.all(alpha == np.floor(alpha))) and bound < 2.0 ** 53 and (
                feature_value is None or bool(np.all(feature_value == np.floor(feature_value)))))
        self._refresh(task)

    def _refresh(self, task: ReachTask) -> None:
        grid = task.grid
        by_cell = self.by_state.reshape(self.by_state.shape[0], -1, grid, grid)  # a view: [k, i, x, y]
        for rows, features, model in self.groups:
            self.trained[rows] = model.trained_
            by_x, by_y, by_action = log_likelihood_tables(model, grid, task.n_actions, features)
            # State x·N + y: by_x[x] + by_y[y] for every (x, y) at once, written class-major.
            np.add(by_x.transpose(2, 0, 1)[:, :, :, None], by_y.transpose(2, 0, 1)[:, :, None, :],
                   out=by_cell[:, rows])
            self.by_action[:, :, rows] = by_action.transpose(2, 1, 0)
        self.any_trained = bool(self.trained.any())
        self.all_trained = bool(self.trained.all())

    def log_feedback_weights(self, lines: np.ndarray, delta: np.ndarray, out: np.ndarray,
                             u_pred: np.ndarray | None = None) -> None:
        """Write into ``out`` ``(A, n)`` log Pr_c of CLEAR's filtered Δ for every action.

        ``lines``: ``(n,)`` i·S + s for row i in state s; ``delta``: ``(A, n)`` the Δ stored for
        those state-action pairs (the teacher's; for a ``filter_at="arrival"`` row the sum of
        its filtered signals); ``u_pred``: ``(A, n)`` this step's prediction uniforms (rows
        with ``prediction="sample"``). The same operations as
        :func:`pipeline.clear.prediction_from_jll`, :func:`pipeline.clear.sample_prediction`
        and :func:`pipeline.clear.filtered_feedback`. Also sets :attr:`value` ``(A, n)``, the
        filtered Δ, and :attr:`sign` ``(A, n)``, sign(pred_s) (0 where untrained).
        """
        self.sign = np.zeros(delta.shape, dtype=np.int64)
        if not self.any_trained:
            value = np.where(self.pass_untrained, delta, 0.0)
        else:
            jll = np.take(self.by_state, lines, axis=1)[:, None, :] + self.by_action  # (K, A, n)
            top = jll.max(axis=0)
            evidence = np.exp(jll - top).sum(axis=0)  # 1/evidence: predict_proba of pred_s
            if self.scale_by_division:
                added = np.divide(self.add_scale, evidence, out=evidence)
            else:
                added = self.add_scale * np.divide(1.0, evidence, out=evidence)
            if self.filter_groups:  # before `added` takes evidence's memory
                probs = self.probs = np.moveaxis(probabilities_from_jll(jll, axis=0), 0, -1)  # (A, n, K)
                confidence = 1.0 / evidence
            fall = jll[FALL] == top  # pred_s ties go to the lowest class: fall, stagnate, rise
            stagnate = jll[STAGNATE] == top
            sign = np.where(fall, -1, np.where(stagnate, 0, 1))
            if self.any_sampled:
                assert u_pred is not None  # drawn by the caller whenever an agent samples pred_s
                drawn, confidence = sample_prediction(jll, u_pred, axis=0)
                sign = np.where(self.sampled, SLOPE_SIGN[drawn].astype(np.int64), sign)
                added = np.where(self.sampled, self.add_scale * confidence, added)
            value = np.where(delta != 0, np.abs(delta), added)
            value *= sign
            for filter_, rows in self.filter_groups:
                pred = np.where(fall, FALL, np.where(stagnate, STAGNATE, RISE))
                add_scale = self.add_scale if isinstance(self.add_scale, float) else self.add_scale[rows]
                _, filtered = filter_.decide(delta[:, rows], probs[:, rows], pred[:, rows], confidence[:, rows],
                                             self.trust[rows], add_scale, self.filter_state[rows])
                value[:, rows] = filtered
            if self.any_arrival:  # a stored non-zero sum was filtered signal by signal
                value = np.where(self.arrival & (delta != 0), delta, value)
            if not self.all_trained:
                value = np.where(self.trained, value, np.where(self.pass_untrained, delta, 0.0))
                sign = np.where(self.trained, sign, 0)
            self.sign = sign
        self.value = value
        if self.finite_c:  # no 0·inf to guard against: feedback_log_probs in one step
            log_expit(value * self.logit_c, out=out)
        else:
            out[...] = feedback_log_probs(value, self.logit_c)

    def observe(self, actions: np.ndarray, feedback: np.ndarray) -> None:
        """Stateful filters: each trained row's signal ``feedback`` ``(n,)`` (0: none) on the action
        just taken, with this step's probabilities (pipeline.filters.Filter.observe)."""
        if not (self.any_stateful and self.any_trained):
            return
        probs = np.take_along_axis(self.probs, actions[None, :, None], axis=0)[0]  # (n, K)
        for filter_, rows in self.filter_groups:
            if filter_.stateful:
                state = self.filter_state[rows]
                filter_.observe(state, np.where(self.trained[rows], feedback[rows], 0), probs[rows])
                self.filter_state[rows] = state

    def filtered_signal(self, actions: np.ndarray, feedback: np.ndarray) -> np.ndarray:
        """``filter_at="arrival"``: each row's signal ``feedback`` ``(n,)`` on the action just
        taken, filtered by this step's prediction: sign(pred_s)·|f| (KEEP, INVERT or
        DISCARD); before training f if ``before_training="keep"``, else 0."""
        sign = np.take_along_axis(self.sign, actions[None, :], axis=0)[0]
        return np.where(self.trained, sign * np.abs(feedback), np.where(self.keep_untrained, feedback, 0))

    def end_episode(self, task: ReachTask, episode: int, episodes: int, returns: np.ndarray,
                    pairs: np.ndarray, valid: np.ndarray) -> None:
        """Label this episode's pairs, train, then update R_max, R_min and traj_m.

        ``episode`` counts from 1; ``pairs`` ``(n, T)``: s_t·A + a_t; ``valid`` ``(n, T)``:
        whether step t was taken (False after the goal with ``end_at_goal``).
        """
        if self.kernel == "numba":
            self._end_episode_compiled(task, episode, episodes, returns, pairs, valid)
            return
        label = episode_label(returns, self.r_max, self.r_min, episode, episodes)
        best_flat = self.best_pairs.reshape(-1)
        pair_cells = pairs + self.pair_offset  # (row, pair) in best_flat
        include = valid & ~((label == STAGNATE)[:, None] & best_flat[pair_cells])
        if episode == 1:
            include &= ~self.skip_first[:, None]
        weight = np.where(include, float(episode * episode), 0.0)
        n_classes = self.by_state.shape[0]
        for (rows, _, model), (sample_feature, sample_value) in zip(self.groups, self.samples):
            # What partial_fit adds, summed directly: every sample of row i has the label
            # of i's episode and weight e² (0 if left out). The sums are of integers, so
            # they are exact whatever the order.
            m = rows.stop - rows.start
            row_pairs = pairs[rows]
            bins = sample_feature[row_pairs]  # (m, T, 3) feature indices
            bins += ((np.arange(m) * n_classes + label[rows]) * model.n_features)[:, None, None]
            row_weight = weight[rows]
            if sample_value is None:  # one-hot: every non-zero feature is 1
                bin_weight = np.repeat(row_weight, 3)
            else:
                bin_weight = (row_weight[:, :, None] * sample_value[row_pairs]).ravel()
            feature_count = np.bincount(bins.ravel(), bin_weight, minlength=m * n_classes * model.n_features)
            class_count = np.zeros((m, n_classes))
            class_count[np.arange(m), label[rows]] = row_weight.sum(axis=1)
            model.add_counts(class_count, feature_count.reshape(m, n_classes, model.n_features))
        new_best = returns > self.r_max
        if new_best.any():
            self.best_pairs[new_best] = False
            best_flat[pair_cells[new_best[:, None] & valid]] = True
        self.r_max = np.where(new_best, returns, self.r_max)
        self.r_min = np.minimum(self.r_min, returns)
        self._refresh(task)

    def _end_episode_compiled(self, task: ReachTask, episode: int, episodes: int, returns: np.ndarray,
                              pairs: np.ndarray, valid: np.ndarray) -> None:
        """:meth:`end_episode` with the labelling, counting, traj_m update and tables compiled
        (pipeline.kernel); the counts are integer sums, so they are the same whatever the order,
        and the tables are the same sums as :meth:`_refresh`'s."""
        from pipeline.kernel import clear_tables, clear_train, clear_update_best

        # (any_trained and all_trained are the numpy kernel's; they are not kept up here)
        for (rows, _, model), (sample_feature, sample_value) in zip(self.groups, self.samples):
            clear_train(episode, episodes, rows.start, returns, self.r_max, self.r_min, self.best_pairs,
                        self.skip_first, pairs, valid, sample_feature,
                        self._ones if sample_value is None else sample_value, model.feature_count_,
                        model.class_count_)
        clear_update_best(returns, self.r_max, self.r_min, self.best_pairs, pairs, valid)
        for g, (rows, features, model) in enumerate(self.groups):
            self._update_log_probs(g)
            clear_tables(rows.start, features == "onehot", model.feature_log_prob_, model.class_log_prior_,
                         model.class_count_, task.grid, task.n_actions, self.by_state, self.by_action, self.trained)

    def _update_log_probs(self, g: int) -> None:
        """Group g's model's log probabilities from its counts: compiled where the sums are exact."""
        model = self.groups[g][2]
        if not self.whole_counts[g]:
            model.update_log_probs()
            return
        from pipeline.kernel import nb_log_probs

        nb_log_probs(model.feature_count_, model.class_count_, self._alpha[g], self._fit_prior[g],
                     model.feature_log_prob_, model.class_log_prior_)
        model._by_feature = None

    def compiled_arrays(self, task: ReachTask) -> ClearArrays | None:
        """The :class:`pipeline.kernel.ClearArrays` of :func:`pipeline.kernel.run_episodes`, which
        ends CLEAR's episodes in the kernel: for one group whose sums are exact, else None."""
        if len(self.groups) != 1 or not self.whole_counts[0]:
            return None
        from pipeline.kernel import ClearArrays

        (_, features, model), (sample_feature, sample_value) = self.groups[0], self.samples[0]
        model._by_feature = None  # the kernel rewrites the log probabilities in place
        return ClearArrays(
            r_max=self.r_max, r_min=self.r_min, best_pairs=self.best_pairs, skip_first=self.skip_first,
            sample_feature=sample_feature, sample_value=self._ones if sample_value is None else sample_value,
            feature_count=model.feature_count_, class_count=model.class_count_, alpha=self._alpha[0],
            fit_prior=self._fit_prior[0], feature_log_prob=model.feature_log_prob_,
            class_log_prior=model.class_log_prior_, one_hot=features == "onehot", grid=task.grid)


class TaskArrays(NamedTuple):
    """A task as the kernels read it: by pair s·A + a, and its sizes."""

    starts: np.ndarray
    """``(n_starts,)`` the start states."""
    next_state: np.ndarray
    """``(S·A,)`` the state each pair leads to."""
    reward_of_pair: np.ndarray
    """``(S·A,)`` the reward of entering it."""
    teacher: np.ndarray
    """``(S·A,)`` int32 the simulated teacher's verdict ±1 (what it says unless it errs)."""
    agrees: np.ndarray
    """``(S·A,)`` bool: the verdict agrees with the true-goal oracle."""
    speak: np.ndarray
    """``(S·A,)`` float64 the probability that the teacher speaks (pipeline.teacher.TeacherTables)."""
    correct: np.ndarray
    """``(S·A,)`` float64 the probability that a spoken answer is the verdict."""
    truth: np.ndarray
    """``(S·A,)`` the true-goal oracle's ±1."""
    goal: int
    end_at_goal: bool
    n_states: int
    n_actions: int
    n_steps: int


def task_arrays(task: ReachTask, tables: TeacherTables) -> TaskArrays:
    """The kernels' view of ``task`` and its teacher's ``tables``."""
    next_state = task.next_state.ravel()
    teacher, truth = tables.verdict, true_feedback(task)
    return TaskArrays(starts=task.start_states, next_state=next_state,
                      reward_of_pair=task.reward[next_state],  # the reward depends on the cell entered
                      teacher=teacher.ravel().astype(np.int32), agrees=(teacher == truth).ravel(),
                      speak=np.ascontiguousarray(tables.speak, dtype=np.float64).ravel(),
                      correct=np.ascontiguousarray(tables.correct, dtype=np.float64).ravel(), truth=truth.ravel(),
                      goal=task.state_index(task.goal_cell), end_at_goal=task.end_at_goal, n_states=task.n_states,
                      n_actions=task.n_actions, n_steps=task.n_steps)


def _line_width(n_actions: int) -> int:
    """Float64 slots per table line: Q (A), V (1) and Δ (A int32 = ⌈A/2⌉ slots), rounded up
    to whole 64-byte cache lines."""
    slots = n_actions + 1 + (n_actions + 1) // 2
    return -(-slots // 8) * 8


def _aligned_zeros(shape: tuple[int, int]) -> np.ndarray:
    """A zeroed C-contiguous float64 array whose first element starts a 64-byte cache line."""
    size = shape[0] * shape[1]
    buffer = np.zeros(size + 8)
    skip = (-buffer.ctypes.data % 64) // 8
    return buffer[skip:skip + size].reshape(shape)


#: Random draws per block (8 MB): run_batch fills each row's next episodes' draws at once,
#: and the compiled kernel runs a block's episodes in one call.
DRAW_BLOCK_VALUES = 1 << 20

#: Bytes of Q/V/Δ table per pass of the compiled kernel (run_batch splits larger batches):
#: about the 2 MB of one core's L2 cache here. 15×15 with the paper's 7 learners gives
#: passes of 10 runs, 22 % faster per run than one pass of 100 (bench/simulate.py notes).
PASS_TABLE_BYTES = 2 << 20


def table_bytes_per_run(task: ReachTask, n_agents: int) -> int:
    """Bytes of Q/V/Δ table that one run of ``n_agents`` learners on ``task`` takes."""
    return n_agents * task.n_states * _line_width(task.n_actions) * 8


def runs_per_pass(task: ReachTask, n_agents: int) -> int:
    """Runs in each pass of the compiled kernel: as many as fit :data:`PASS_TABLE_BYTES`, at least 1."""
    return max(1, PASS_TABLE_BYTES // table_bytes_per_run(task, n_agents))


def _concatenate(parts: list[BatchResult], agents: Sequence[AgentSpec]) -> BatchResult:
    """One result from results of consecutive runs of the same agents."""
    given = np.concatenate([part.feedback_given for part in parts], axis=1)
    agreeing = np.concatenate([part.feedback_agreeing for part in parts], axis=1)
    classifiers = {
        i: BatchedMultinomialNB.from_counts(
            np.concatenate([part.classifiers[i].class_count_ for part in parts]),
            np.concatenate([part.classifiers[i].feature_count_ for part in parts]), agents[i].clear.alpha,
            fit_prior=agents[i].clear.prior == "fitted")
        for i in parts[0].classifiers}
    def joined(name: str) -> np.ndarray:
        return np.concatenate([getattr(part, name) for part in parts], axis=1)
    return BatchResult(joined("returns"), _p_star(given, agreeing), given, agreeing, joined("passed"),
                       joined("passed_agreeing"), joined("spoken"), joined("spoken_agreeing"), classifiers)


def _p_star(given: np.ndarray, agreeing: np.ndarray) -> np.ndarray:
    """Per agent, the share of its feedback (over all runs) that agrees with the true-goal
    oracle; NaN where it got none. ``given``, ``agreeing``: ``(n_agents, runs)``."""
    with np.errstate(invalid="ignore", divide="ignore"):
        shares: np.ndarray = agreeing.sum(axis=1) / given.sum(axis=1)
    return shares


def _stream(seed: int, run: int, stream_key: int, *child: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(
        np.random.SeedSequence(int(seed), spawn_key=(int(run), stream_key, *child))))


def _no_clear_arrays() -> ClearArrays:
    """:func:`pipeline.kernel.run_episodes`' CLEAR arrays for a batch without CLEAR rows: empty, of the right types."""
    from pipeline.kernel import ClearArrays

    n_classes = len(CLEAR_CLASSES)
    return ClearArrays(
        r_max=np.zeros(0), r_min=np.zeros(0), best_pairs=np.zeros((0, 0), dtype=bool), skip_first=np.zeros(0, dtype=bool),
        sample_feature=np.zeros((0, 3), dtype=np.intp), sample_value=np.zeros((0, 3)),
        feature_count=np.zeros((0, n_classes, 0)), class_count=np.zeros((0, n_classes)), alpha=np.zeros(0),
        fit_prior=np.zeros(0, dtype=bool), feature_log_prob=np.zeros((0, n_classes, 0)),
        class_log_prior=np.zeros((0, n_classes)), one_hot=True, grid=0)


def _same_for_all(values: np.ndarray) -> np.ndarray | float:
    """A scalar if every row has the same value (cheaper to broadcast, same bits), else the array."""
    return float(values[0]) if np.all(values == values[0]) else values


def run_batch(task: ReachTask, agents: Sequence[AgentSpec], runs: int, episodes: int, seed: int,
              feedback_rate: float = FEEDBACK_RATE, first_run: int = 0,
              progress: Callable[[int], None] | None = None, kernel: str = "numba",
              teacher: TeacherModel | None = None) -> BatchResult:
    """Run ``runs`` runs (numbered ``first_run`` ...) of every agent on ``task``, in lockstep.

    ``progress``, if given, is called after every episode, or after every block of episodes
    that the compiled kernel runs in one call (:func:`pipeline.kernel.run_episodes`), with
    the number of agent-episodes just run (they add up to ``len(agents)·runs·episodes``). Deterministic given the
    arguments; no global random state is used. ``kernel`` (:data:`KERNELS`) chooses how
    an episode is advanced. The two kernels give the same results; this is tested on
    small tasks and was checked on the paper's full sweep, where the files were
    byte-identical. "numba" (the default) runs :func:`pipeline.kernel.run_episode`, row
    after row. "numpy" runs the steps below as whole-batch numpy operations and needs no
    compiler.

    With ``kernel="numpy"`` an episode is :meth:`pipeline.numpy_step.NumpyStep.run_episode`:
    whole-batch numpy operations, what the steppers of :mod:`pipeline.learners` do for one row.

    ``teacher`` (:mod:`pipeline.teacher`, default the paper's) is the simulated teacher; it
    speaks where it speaks at all with probability ``feedback_rate``. A crowd's per-run
    accuracy is drawn from ``seed`` and the run number, so every agent of a run meets the
    same participant.
    """
    agents = list(agents)
    if not agents:
        raise ValueError("no agents to run")
    if runs < 1 or episodes < 1:
        raise ValueError(f"runs and episodes must be at least 1, got {runs} and {episodes}")
    if not 0.0 <= feedback_rate <= 1.0:
        raise ValueError(f"feedback_rate must be in [0, 1], got {feedback_rate}")
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    pass_runs = runs_per_pass(task, len(agents)) if kernel == "numba" else runs
    if runs > pass_runs:
        # The compiled kernel is fastest when a pass's tables fit the CPU cache; rows never
        # interact, so passes over consecutive runs give the same results as one call.
        return _concatenate([run_batch(task, agents, min(pass_runs, runs - first), episodes, seed, feedback_rate,
                                       first_run + first, progress, kernel, teacher)
                             for first in range(0, runs, pass_runs)], agents)

    # Rows are grouped by agent: CLEAR agents first (grouped by feature encoding), then
    # Policy Shaping, then Q-learning. The first two ("told" rows) use Δ; Q-learning
    # rows never read it.
    def group(i: int) -> int:
        spec = agents[i]
        if spec.kind == "clear":
            return -1 - ("onehot", "raw").index(spec.clear.features)
        return {"ps": 0, "q": 1}[spec.kind]
    order = sorted(range(len(agents)), key=group)
    n_rows = len(agents) * runs
    row_spec = [agents[i] for i in np.repeat(np.array(order), runs)]
    n_clear = sum(spec.kind == "clear" for spec in row_spec)
    n_told = n_clear + sum(spec.kind == "ps" for spec in row_spec)

    S, A, T = task.n_states, task.n_actions, task.n_steps
    teacher_model = PaperTeacher() if teacher is None else teacher
    k = task_arrays(task, teacher_model.tables(task, feedback_rate))
    # row i is run first_run + i % runs of its agent (rows are grouped by agent)
    row_accuracy = np.tile(teacher_model.run_accuracy(seed, np.arange(first_run, first_run + runs)), len(agents))
    next_state, reward_of_pair, verdict, agrees, truth, starts, goal = (
        k.next_state, k.reward_of_pair, k.teacher, k.agrees, k.truth, k.starts, k.goal)

    alpha = _same_for_all(np.array([a.alpha for a in row_spec]))
    gamma = _same_for_all(np.array([a.gamma for a in row_spec]))
    tau = _same_for_all(np.array([a.tau for a in row_spec]))
    tau_decay = _same_for_all(np.array([a.tau_decay for a in row_spec]))
    if isinstance(tau, float) != isinstance(tau_decay, float):
        tau = np.full(n_rows, tau) if isinstance(tau, float) else tau
        tau_decay = np.full(n_rows, tau_decay) if isinstance(tau_decay, float) else tau_decay
    logit_c = logit(np.array([a.trust for a in row_spec]))

    # One table line per (row, state), row i's state s on line i·S + s, holding Q(s, ·),
    # V(s) = max_a Q(s, a) and (as int32) the teacher's Δ(s, ·): one gather of a
    # cache-aligned line per row and step fetches all three. V is kept exact: it is
    # rewritten from the state's Q values after each update.
    width = _line_width(A)
    table = _aligned_zeros((n_rows * S, width))
    delta_offset = 2 * (A + 1)  # Δ(s, a) is int32 number delta_offset + a of the line
    can_rule_out = bool(np.isinf(logit_c[:n_told]).any())  # only C = 0 or 1 gives Pr_c = 0
    # log Pr_c(Δ) for every integer Δ a run can reach, per distinct C of the told rows: a
    # lookup gives the same bits as evaluating log_expit(Δ·logit C). Told row i's Δ = 0 is
    # at told_base[i]; the numpy kernel looks up its Policy Shaping rows, the compiled
    # kernel CLEAR's integer filtered Δ as well.
    told_trusts, told_index = np.unique(logit_c[:n_told], return_inverse=True)
    max_delta = episodes * T
    told_lookup = feedback_log_probs(np.arange(-max_delta, max_delta + 1.0)[None, :],
                                     told_trusts[:, None]).ravel() if n_told else np.zeros(1)
    told_base = (told_index * (2 * max_delta + 1) + max_delta).astype(np.intp)
    clear = _ClearRows([spec.clear for spec in row_spec[:n_clear]], task, logit_c[:n_clear],
                       kernel, episodes=episodes) if n_clear else None
    if kernel == "numba":
        try:
            from pipeline.kernel import EpisodeArrays, run_episode
        except ImportError as error:  # numba is a dependency, but a platform may lack a build of it
            raise ValueError(f"kernel 'numba' is not available ({error}); use kernel 'numpy'") from error

        # The kernel takes every setting per row and typed arrays even where a group is empty.
        delta32 = table.view(np.int32)  # Δ(s, a) of line l at [l, delta_offset + a]
        row_tau = np.broadcast_to(tau, n_rows).astype(np.float64)
        row_alpha = np.broadcast_to(alpha, n_rows).astype(np.float64)
        row_gamma = np.broadcast_to(gamma, n_rows).astype(np.float64)
        # CLEAR's per-state predictions, valid for the episode they were computed in.
        cached_in = np.full(n_clear * S, -1, dtype=np.int64)
        cached_sign = np.zeros(n_clear * S * A, dtype=np.int64)
        cached_log_pc0 = np.full(n_clear * S * A, np.nan)
        n_classes = len(CLEAR_CLASSES)
        by_state, by_action = np.zeros((n_classes, 0)), np.zeros((n_classes, A, 0))
        clear_trained = keep_untrained = np.zeros(0, dtype=bool)
        add_scale, add_by_division, clear_logit_c = np.zeros(0), False, np.zeros(0)
        sampled = arrival = np.zeros(0, dtype=bool)
        filter_code, filter_params = np.zeros(0, dtype=np.int64), np.zeros((0, MAX_PARAMS))
        filter_state, trust = new_state((0,)), np.zeros(0)
        if clear is not None:  # updated in place between episodes
            filter_code, filter_params, filter_state = clear.filter_code, clear.filter_params, clear.filter_state
            trust = clear.trust
            by_state, by_action, clear_trained = clear.by_state, clear.by_action, clear.trained
            keep_untrained, sampled, arrival = clear.keep_untrained, clear.sampled, clear.arrival
            add_scale = np.broadcast_to(clear.add_scale, n_clear).astype(np.float64)
            add_by_division = bool(clear.scale_by_division)
            clear_logit_c = np.ascontiguousarray(clear.logit_c, dtype=np.float64)

    # Row i of the batch is run first_run + i % runs of its agent.
    keys = [agents[i].stream_key for i in order]
    streams = [_stream(seed, first_run + run, key) for key in keys for run in range(runs)]
    # CLEAR rows with prediction "sample": this episode's T·A prediction uniforms, step-major
    u_pred = np.zeros((n_clear, T * A))
    pred_streams = [(i, _stream(seed, first_run + i % runs, row_spec[i].stream_key, 1))
                    for i in range(n_clear) if row_spec[i].clear.prediction == "sample"]
    draws_per_episode = 1 + 2 * T
    # Blocks of about 8 MB: fewer first-touch page faults and a cache-friendlier copy
    # than one large block, at the cost of one more call per row and block.
    block = max(1, min(episodes, DRAW_BLOCK_VALUES // (n_rows * draws_per_episode)))
    drawn = np.empty((n_rows, block * draws_per_episode))  # each row's stream, in order

    returns = np.zeros((n_rows, episodes))
    given = np.zeros(n_rows, dtype=np.int64)
    agreeing = np.zeros(n_rows, dtype=np.int64)
    passed = np.zeros(n_rows, dtype=np.int64)
    passed_agreeing = np.zeros(n_rows, dtype=np.int64)
    spoken = np.zeros(n_rows, dtype=np.int64)
    spoken_agreeing = np.zeros(n_rows, dtype=np.int64)
    traj_states = np.zeros((T + 1, n_rows), dtype=np.int64)  # s_0 .. s_T
    traj_actions = np.zeros((T, n_rows), dtype=np.int64)
    traj_pairs = np.zeros((T, n_rows), dtype=np.int64)  # s_t·A + a_t
    traj_valid = np.ones((T, n_rows), dtype=bool)
    if kernel == "numpy":
        numpy_step = NumpyStep(k, table, delta_offset, n_told, n_clear, clear, told_lookup, told_base, can_rule_out,
                               alpha, gamma, row_accuracy, {
                                   "returns": returns, "given": given, "agreeing": agreeing, "passed": passed,
                                   "passed_agreeing": passed_agreeing, "spoken": spoken,
                                   "spoken_agreeing": spoken_agreeing, "traj_states": traj_states,
                                   "traj_actions": traj_actions, "traj_pairs": traj_pairs, "traj_valid": traj_valid})
    if kernel == "numba":  # updated in place between episodes (row_tau, u_pred, CLEAR's tables)
        arrays = EpisodeArrays(
            drawn=drawn, starts=starts, speak=k.speak, correct=k.correct, row_accuracy=row_accuracy, next_state=next_state,
            reward_of_pair=reward_of_pair, teacher=verdict, agrees=agrees, truth=truth, goal=goal,
            end_at_goal=task.end_at_goal, n_states=S, n_actions=A, table=table, delta32=delta32,
            delta_offset=delta_offset, n_told=n_told, n_clear=n_clear, tau=row_tau, alpha=row_alpha,
            gamma=row_gamma, log_pc_lookup=told_lookup, lookup_base=told_base, by_state=by_state,
            by_action=by_action, clear_trained=clear_trained, keep_untrained=keep_untrained, add_scale=add_scale,
            add_by_division=add_by_division, logit_c=clear_logit_c, cached_in=cached_in, cached_sign=cached_sign,
            cached_log_pc0=cached_log_pc0, sampled=sampled, arrival=arrival, u_pred=u_pred,
            traj_states=traj_states, traj_actions=traj_actions, traj_pairs=traj_pairs, traj_valid=traj_valid,
            returns=returns, given=given, agreeing=agreeing, passed=passed, passed_agreeing=passed_agreeing,
            spoken=spoken, spoken_agreeing=spoken_agreeing, filter_code=filter_code, filter_params=filter_params,
            filter_state=filter_state, trust=trust)

    # The compiled kernel runs a block of episodes in one call (pipeline.kernel.run_episodes)
    # unless a row draws sampled predictions (their uniforms come from Python streams each
    # episode) or CLEAR's end of episode needs numpy (several groups, or sums not exact).
    clear_arrays = clear.compiled_arrays(task) if kernel == "numba" and clear is not None else None
    if kernel == "numba" and not pred_streams and (clear is None or clear_arrays is not None):
        from pipeline.kernel import run_episodes

        row_tau[:] = tau
        row_decay = np.broadcast_to(tau_decay, n_rows).astype(np.float64)
        has_clear = clear_arrays is not None
        if clear_arrays is None:  # typed placeholders: the kernel reads none of them
            clear_arrays = _no_clear_arrays()
        for first in range(0, episodes, block):
            count = min(block, episodes - first)
            for i, stream in enumerate(streams):
                stream.random(out=drawn[i, :count * draws_per_episode])
            run_episodes(first, count, episodes, row_decay, arrays, has_clear, clear_arrays)
            if progress is not None:
                progress(n_rows * count)
        episodes_left = range(0)
    else:
        episodes_left = range(episodes)
    for episode in episodes_left:
        b = episode % block
        if b == 0:
            count = min(block, episodes - episode)
            for i, stream in enumerate(streams):
                stream.random(out=drawn[i, :count * draws_per_episode])
        for i, stream in pred_streams:
            stream.random(out=u_pred[i])
        if kernel == "numba":
            if isinstance(tau, float):
                row_tau.fill(tau)
            else:
                row_tau[:] = tau
            run_episode(episode, b * draws_per_episode, arrays)
        else:
            numpy_step.run_episode(episode, drawn[:, b * draws_per_episode:(b + 1) * draws_per_episode], tau,
                                   u_pred if pred_streams else None)
        if isinstance(tau, float):
            tau *= tau_decay
        else:
            tau = tau * tau_decay
        if clear is not None:
            clear.end_episode(task, episode + 1, episodes, returns[:n_clear, episode],
                              traj_pairs[:, :n_clear].T, traj_valid[:, :n_clear].T)
        if progress is not None:
            progress(n_rows)

    n_agents = len(agents)
    position = {agent: pos for pos, agent in enumerate(order)}  # agent -> its block of rows
    agent_rows = [slice(position[i] * runs, (position[i] + 1) * runs) for i in range(n_agents)]
    classifiers: dict[int, BatchedMultinomialNB] = {}
    if clear is not None:
        for rows_g, _, model in clear.groups:
            for i, rows in enumerate(agent_rows):
                if rows_g.start <= rows.start < rows_g.stop:
                    lo = rows.start - rows_g.start
                    classifiers[i] = BatchedMultinomialNB.from_counts(
                        model.class_count_[lo:lo + runs], model.feature_count_[lo:lo + runs],
                        agents[i].clear.alpha, fit_prior=agents[i].clear.prior == "fitted")
    out_given = np.stack([given[rows] for rows in agent_rows])
    out_agreeing = np.stack([agreeing[rows] for rows in agent_rows])
    def by_agent(values: np.ndarray) -> np.ndarray:
        return np.stack([values[rows] for rows in agent_rows])
    return BatchResult(by_agent(returns), _p_star(out_given, out_agreeing), out_given, out_agreeing, by_agent(passed),
                       by_agent(passed_agreeing), by_agent(spoken), by_agent(spoken_agreeing), classifiers)
