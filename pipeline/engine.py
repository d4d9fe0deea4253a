"""The batched engine: many runs of many learners on one task, advanced in lockstep.

Every (agent, run) pair is one row of a batch of R = n_agents × runs rows. Each row
owns a Q table, a feedback table Δ and (for CLEAR) a naive Bayes model; one numpy
operation per step advances all rows, so there is no Python loop over runs. State is
O(R × S × A) (about 20 bytes per row, state and action); callers bound memory by passing fewer runs per call and
``first_run`` to continue the same random streams.

Random stream (shared with :mod:`pipeline.reference`): row (agent, run) draws from
``numpy.random.Generator(PCG64(SeedSequence(seed, spawn_key=(run, agent.stream_key))))``,
so a row's numbers depend only on the seed, the run number and the agent's settings,
never on the other rows of the batch. Per episode it draws ``1 + 2·T`` uniforms in this
order: the start cell (``floor(u·n_starts)``), then per step t the action uniform
(inverse-CDF over the policy) and the feedback uniform (feedback iff ``u < feedback_rate``).
All of them are drawn even when an episode ends early at the goal.
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.special import log_expit, logit

from pipeline.clear import (CLEARConfig, encode_sparse, episode_label, filtered_feedback, log_likelihood_tables,
                            n_features, prediction_from_jll)
from pipeline.nb import STAGNATE, BatchedMultinomialNB
from pipeline.policy import feedback_log_probs
from pipeline.task import ReachTask
from pipeline.teacher import FEEDBACK_RATE, teacher_feedback, true_feedback

AGENT_KINDS = ("q", "ps", "clear")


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
        if self.kind != "ps":
            settings.pop("C")
        return zlib.crc32(json.dumps(settings, sort_keys=True).encode())


def agent_stream(seed: int, run: int, agent: AgentSpec) -> np.random.Generator:
    """The random stream of one (agent, run) row; see the module docstring."""
    return np.random.Generator(np.random.PCG64(
        np.random.SeedSequence(int(seed), spawn_key=(int(run), agent.stream_key))))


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
    classifiers: dict[int, BatchedMultinomialNB]
    """Agent index -> its runs' final classifiers (one model per run), CLEAR agents only."""


class _ClearRows:
    """CLEAR's state for a contiguous slice of rows that share one feature encoding."""

    def __init__(self, rows: slice, configs: list[CLEARConfig], task: ReachTask,
                 logit_c: np.ndarray) -> None:
        self.rows = rows
        n = rows.stop - rows.start
        self.features = configs[0].features
        self.model = BatchedMultinomialNB(
            n, n_features(task.grid, task.n_actions, self.features), np.array([c.alpha for c in configs]))
        self.keep_untrained = np.array([c.before_training == "keep" for c in configs])
        self.skip_first = np.array([c.first_episode_label == "skip" for c in configs])
        self.add_scale = np.array([c.add_scale for c in configs])
        self.logit_c = logit_c
        self.finite_c = bool(np.isfinite(logit_c).all())
        observed = np.array([c.initial_r == "observed" for c in configs])
        self.r_max = np.where(observed, -np.inf, 0.0)
        self.r_min = np.where(observed, np.inf, 0.0)
        self.best_pairs = np.zeros((n, task.n_states * task.n_actions), dtype=bool)
        self._refresh(task)

    def _refresh(self, task: ReachTask) -> None:
        self.trained = self.model.trained_
        self.any_trained = bool(self.trained.any())
        self.all_trained = bool(self.trained.all())
        by_x, by_y, by_action = log_likelihood_tables(self.model, task.grid, task.n_actions, self.features)
        by_state = by_x[:, task.cells[:, 0], :] + by_y[:, task.cells[:, 1], :]  # (n, S, K)
        # Class-major layouts: (K, n·S) gathered by line i·S + s, and (K, A, n).
        self.by_state = np.ascontiguousarray(by_state.reshape(-1, by_state.shape[2]).T)
        self.by_action = np.ascontiguousarray(by_action.transpose(2, 1, 0))

    def log_feedback_weights(self, lines: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """``(A, n)`` log Pr_c of CLEAR's filtered Δ for every action in each row's state.

        ``lines``: ``(n,)`` i·S + s for row i of the group in state s; ``delta``: ``(A, n)``
        the teacher's Δ for those state-action pairs.
        """
        if not self.any_trained:
            value = np.where(self.keep_untrained, delta, 0.0)
        else:
            jll = np.take(self.by_state, lines, axis=1)[:, None, :] + self.by_action  # (K, A, n)
            pred, confidence = prediction_from_jll(jll, axis=0)
            value = filtered_feedback(delta, pred, confidence, self.add_scale)
            if not self.all_trained:
                value = np.where(self.trained, value, np.where(self.keep_untrained, delta, 0.0))
        if self.finite_c:  # no 0·inf to guard against: feedback_log_probs in one step
            return log_expit(value * self.logit_c)
        return feedback_log_probs(value, self.logit_c)

    def end_episode(self, task: ReachTask, episode: int, episodes: int, returns: np.ndarray,
                    traj_states: np.ndarray, traj_actions: np.ndarray, traj_valid: np.ndarray) -> None:
        """Label this episode's pairs, train, then update R_max, R_min and traj_m.

        ``episode`` counts from 1; ``traj_*`` are ``(n, T)``.
        """
        label = episode_label(returns, self.r_max, self.r_min, episode, episodes)
        n = returns.shape[0]
        pair = traj_states * task.n_actions + traj_actions
        in_best = np.take_along_axis(self.best_pairs, pair, axis=1)
        include = traj_valid & ~((label == STAGNATE)[:, None] & in_best)
        if episode == 1:
            include &= ~self.skip_first[:, None]
        index, value = encode_sparse(task.cells[traj_states], traj_actions, task.grid, self.features)
        self.model.partial_fit_sparse(index, value, np.broadcast_to(label[:, None], pair.shape),
                                      np.where(include, float(episode * episode), 0.0))
        new_best = returns > self.r_max
        if new_best.any():
            self.best_pairs[new_best] = False
            rows = np.broadcast_to(np.arange(n)[:, None], pair.shape)
            chosen = new_best[:, None] & traj_valid
            self.best_pairs[rows[chosen], pair[chosen]] = True
        self.r_max = np.where(new_best, returns, self.r_max)
        self.r_min = np.minimum(self.r_min, returns)
        self._refresh(task)


def run_batch(task: ReachTask, agents: Sequence[AgentSpec], runs: int, episodes: int, seed: int,
              feedback_rate: float = FEEDBACK_RATE, first_run: int = 0,
              progress: Callable[[int], None] | None = None) -> BatchResult:
    """Run ``runs`` runs (numbered ``first_run`` ...) of every agent on ``task``, in lockstep.

    ``progress``, if given, is called with 1 after every episode. Deterministic given the
    arguments; no global random state is used.

    Each step does, for all rows at once, what :mod:`pipeline.reference` does for one:
    Pr_p from Q and log Pr_c (the formulas of :mod:`pipeline.policy`, with the same
    floating-point operations), inverse-CDF sampling, the transition, the teacher's
    feedback and the Q update. Tables make a step cheap: log Pr_c(Δ[s, a]) is kept per
    pair (Policy Shaping rows) and looked up for the new integer Δ where feedback arrived;
    V[s] = max_a Q[s, a] is kept per state so the bootstrap is one gather, not A; and
    CLEAR's log likelihood is split into per-state and per-action tables, rebuilt once
    per episode after training.
    """
    agents = list(agents)
    if not agents:
        raise ValueError("no agents to run")
    if runs < 1 or episodes < 1:
        raise ValueError(f"runs and episodes must be at least 1, got {runs} and {episodes}")
    if not 0.0 <= feedback_rate <= 1.0:
        raise ValueError(f"feedback_rate must be in [0, 1], got {feedback_rate}")

    # Rows are grouped by agent: CLEAR agents first (grouped by feature encoding, so each
    # CLEAR group is one contiguous slice), then Policy Shaping, then Q-learning. Only the
    # first two need Δ, and only Policy Shaping rows need the log Pr_c table.
    def group(i: int) -> int:
        spec = agents[i]
        if spec.kind == "clear":
            return -1 - ("onehot", "raw").index(spec.clear.features)
        return {"ps": 0, "q": 1}[spec.kind]
    order = sorted(range(len(agents)), key=group)
    n_rows = len(agents) * runs
    row_spec = [agents[i] for i in np.repeat(np.array(order), runs)]
    n_clear = sum(spec.kind == "clear" for spec in row_spec)
    n_told = n_clear + sum(spec.kind == "ps" for spec in row_spec)  # rows that use feedback
    ps_rows = slice(n_clear, n_told)

    S, A, T = task.n_states, task.n_actions, task.n_steps
    next_state = task.next_state.ravel()
    reward = task.reward
    teacher = teacher_feedback(task).ravel().astype(np.int32)
    agrees = (teacher_feedback(task) == true_feedback(task)).ravel()
    starts = task.start_states
    goal = task.state_index(task.goal_cell)

    alpha = np.array([a.alpha for a in row_spec])
    gamma = np.array([a.gamma for a in row_spec])
    tau = np.array([a.tau for a in row_spec])
    tau_decay = np.array([a.tau_decay for a in row_spec])
    logit_c = logit(np.array([a.trust for a in row_spec]))

    # Per-row tables of shape (rows·S, A): row r's state s is line r·S + s, so one state's
    # actions are adjacent in memory (few cache misses per gather). The gathered (rows, A)
    # slices are transposed to (A, rows) so that reductions over actions run across A
    # contiguous lines, which numpy does several times faster than many short rows.
    q = np.zeros((n_rows * S, A))
    delta = np.zeros((n_told * S, A), dtype=np.int32)
    log_pc = np.full(((n_told - n_clear) * S, A), float(log_expit(0.0)))
    v = np.zeros(n_rows * S)
    q_flat, delta_flat, log_pc_flat = q.reshape(-1), delta.reshape(-1), log_pc.reshape(-1)
    # log Pr_c relative to its row maximum; Q-learning's columns stay 0 (C = 0.5).
    lpc_s = np.zeros((A, n_rows))
    state_base = np.arange(n_rows) * S
    all_rows = np.arange(n_rows)
    can_rule_out = bool(np.isinf(logit_c).any())  # only C = 0 or 1 gives Pr_c = 0
    # log Pr_c(Δ) for every integer Δ a run can reach, per distinct C: a lookup gives the
    # same bits as evaluating log_expit(Δ·logit C) and is much cheaper.
    trusts, trust_index = np.unique(logit_c, return_inverse=True)
    max_delta = episodes * T
    log_pc_lookup = feedback_log_probs(np.arange(-max_delta, max_delta + 1.0)[None, :], trusts[:, None]).ravel()
    lookup_base = (trust_index * (2 * max_delta + 1) + max_delta)[ps_rows]

    clear_groups: list[_ClearRows] = []
    start = 0
    while start < n_clear:
        stop = start
        while stop < n_clear and row_spec[stop].clear.features == row_spec[start].clear.features:
            stop += 1
        clear_groups.append(_ClearRows(slice(start, stop), [r.clear for r in row_spec[start:stop]],
                                       task, logit_c[start:stop]))
        start = stop

    # Row i of the batch is run first_run + i % runs of its agent.
    streams = [agent_stream(seed, first_run + i % runs, spec) for i, spec in enumerate(row_spec)]
    draws_per_episode = 1 + 2 * T
    block = max(1, min(episodes, (1 << 22) // (n_rows * draws_per_episode)))
    uniforms = np.empty((block, draws_per_episode, n_rows))

    returns = np.zeros((n_rows, episodes))
    given = np.zeros(n_rows, dtype=np.int64)
    agreeing = np.zeros(n_rows, dtype=np.int64)
    traj_states = np.zeros((T, n_rows), dtype=np.int64)
    traj_actions = np.zeros((T, n_rows), dtype=np.int64)
    traj_valid = np.ones((T, n_rows), dtype=bool)
    log_w = np.empty((A, n_rows))
    column_max = np.empty(n_rows)

    for episode in range(episodes):
        b = episode % block
        if b == 0:
            count = min(block, episodes - episode)
            for i, stream in enumerate(streams):
                uniforms[:count, :, i] = stream.random((count, draws_per_episode))
        u = uniforms[b]
        s = starts[np.minimum((u[0] * starts.size).astype(np.int64), starts.size - 1)]
        active = np.ones(n_rows, dtype=bool)
        episode_return = np.zeros(n_rows)
        for t in range(T):
            row_state = state_base + s
            q_s = np.take(q, row_state, axis=0).T.copy()
            lpc_s[:, ps_rows] = np.take(log_pc, row_state[ps_rows] - n_clear * S, axis=0).T
            for g in clear_groups:
                lines = row_state[g.rows] - g.rows.start * S
                lpc_s[:, g.rows] = g.log_feedback_weights(
                    lines, np.take(delta, row_state[g.rows], axis=0).T.copy())
            # Pr_p ∝ Pr_q·Pr_c in log space, each part shifted to a maximum of 0
            # (policy.policy_shaping_log_weights, operation for operation).
            np.max(q_s, axis=0, out=column_max)
            np.subtract(q_s, column_max, out=log_w)
            log_w /= tau
            lpc_max = lpc_s.max(axis=0)
            if can_rule_out and np.isneginf(lpc_max).any():
                ruled_out = np.isneginf(lpc_max)
                lpc_s[:, ruled_out] = 0.0
                lpc_max[ruled_out] = 0.0
            lpc_s -= lpc_max
            log_w += lpc_s
            np.max(log_w, axis=0, out=column_max)
            log_w -= column_max
            # Inverse-CDF sampling (policy.sample_from_log_weights).
            cumulative = np.exp(log_w, out=log_w)
            for k in range(1, A):  # = np.cumsum(axis=0), same additions, several times faster
                np.add(cumulative[k - 1], cumulative[k], out=cumulative[k])
            threshold = u[1 + 2 * t] * cumulative[-1]
            a = (cumulative <= threshold).sum(axis=0)

            task_sa = s * A + a
            s_next = next_state[task_sa]
            r = reward[s_next]
            cell = row_state * A + a  # flat index of (row, s, a) in the tables
            # The teacher speaks with probability feedback_rate; Δ and log Pr_c follow.
            # Rows without feedback add 0 and rewrite the same log Pr_c, which avoids
            # compressing the batch to the rows that got feedback.
            give = u[2 + 2 * t] < feedback_rate
            if task.end_at_goal:
                give &= active
            told_cell = cell[:n_told]
            new_delta = delta_flat[told_cell] + teacher[task_sa[:n_told]] * give[:n_told]
            delta_flat[told_cell] = new_delta
            log_pc_flat[told_cell[n_clear:] - n_clear * S * A] = log_pc_lookup[
                lookup_base + new_delta[n_clear:]]
            given += give
            agreeing += give & agrees[task_sa]
            # Q-learning; V[s'] is read before V[s] is rewritten (s' may equal s).
            bootstrap = v[state_base + s_next]
            if task.end_at_goal:
                terminal = s_next == goal
                target = np.where(terminal, r, r + gamma * bootstrap)
            else:
                target = r + gamma * bootstrap
            q_sa = q_s[a, all_rows]
            updated = q_sa + alpha * (target - q_sa)
            if task.end_at_goal:
                updated = np.where(active, updated, q_sa)
            q_flat[cell] = updated
            q_s[a, all_rows] = updated
            v[row_state] = q_s.max(axis=0)

            traj_states[t] = s
            traj_actions[t] = a
            if task.end_at_goal:
                episode_return += np.where(active, r, 0.0)
                traj_valid[t] = active
                s = np.where(active, s_next, s)
                active &= ~terminal
            else:
                episode_return += r
                s = s_next
        returns[:, episode] = episode_return
        tau *= tau_decay
        for g in clear_groups:
            g.end_episode(task, episode + 1, episodes, episode_return[g.rows], traj_states[:, g.rows].T,
                          traj_actions[:, g.rows].T, traj_valid[:, g.rows].T)
        if progress is not None:
            progress(1)

    n_agents = len(agents)
    position = {agent: pos for pos, agent in enumerate(order)}  # agent -> its block of rows
    agent_rows = [slice(position[i] * runs, (position[i] + 1) * runs) for i in range(n_agents)]
    classifiers: dict[int, BatchedMultinomialNB] = {}
    for g in clear_groups:
        for i, rows in enumerate(agent_rows):
            if g.rows.start <= rows.start < g.rows.stop:
                lo = rows.start - g.rows.start
                classifiers[i] = BatchedMultinomialNB.from_counts(
                    g.model.class_count_[lo:lo + runs], g.model.feature_count_[lo:lo + runs],
                    agents[i].clear.alpha)
    out_given = np.stack([given[rows] for rows in agent_rows])
    out_agreeing = np.stack([agreeing[rows] for rows in agent_rows])
    with np.errstate(invalid="ignore", divide="ignore"):
        p_star = out_agreeing.sum(axis=1) / out_given.sum(axis=1)
    return BatchResult(np.stack([returns[rows] for rows in agent_rows]), p_star,
                       out_given, out_agreeing, classifiers)
