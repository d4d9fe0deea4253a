"""The batched engine's compiled kernel (numba): one episode of every row of a batch.

:func:`pipeline.engine.run_batch` keeps all state in numpy arrays: the Q/V/Δ table, the
random draws, CLEAR's naive Bayes counts and likelihood tables. Every row of a pass
(a batch's consecutive runs whose tables fit the CPU cache) runs episode e before any
row starts episode e + 1, and CLEAR trains between episodes, as in the numpy step. Within an episode the rows are independent, so
:func:`run_episode` takes them one after the other, each through its T steps; there
is no per-step interpreter overhead. It computes, in the same order, what the numpy
step (:mod:`pipeline.numpy_step`, ``kernel="numpy"``) computes. Only ``exp``
and ``log1p`` come from the C library instead of numpy's vector routines, so a weight
may differ in its last bit.

CLEAR's per-step work is also less here. Its prediction for a state depends only on the
classifier, which changes between episodes, so it is computed once per visited state and
episode and kept (:func:`_clear_predict`). ADD's value, which needs the prediction's
probability, is computed only for actions with Δ = 0 (:func:`_clear_add_log_pc`).
:func:`clear_train` and :func:`clear_update_best` do CLEAR's end-of-episode labelling,
counting and traj_m update. The counts are integer sums, so they are exact in any order.
:func:`clear_tables` rebuilds the likelihood tables by the same sums as the numpy step, and
:func:`nb_log_probs` computes the log probabilities as the numpy step's function does, where
the counts are whole numbers (α whole: the sums are exact in any order; else numpy does it).
:func:`run_episodes` runs a block of episodes in one call: each episode, then the decay of
τ, then (for one group of CLEAR rows) CLEAR's end of episode. Called episode by episode from
Python, these calls spent about 13 % of a sweep chunk's time in their own overhead (BENCHMARKS.md).

Both kernels are tested against the plain reference (:mod:`pipeline.reference`): from
the same random numbers they give the same learning curves. They are also tested against
each other: the same curves, feedback counts and classifier counts.

No fast-math. numba keeps IEEE semantics by default: no reassociation, no fused
multiply-add. This module relies on that.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit

FALL, STAGNATE, RISE = 0, 1, 2  # pipeline.nb.CLEAR_CLASSES order


@njit(cache=True, nogil=True, inline="always")
def _log_expit(x: float) -> float:
    """log(1/(1+e^-x)), as scipy.special.log_expit computes it."""
    if x < 0:
        return x - math.log1p(math.exp(x))
    return -math.log1p(math.exp(-x))


#: Boltzmann weights exp(x) with x below this (e^-20 = 2.1e-9 of the largest weight, 1) are at
#: first taken as 0, without evaluating exp (:func:`choose`).
SKIP_BELOW = -20.0


@njit(cache=True, nogil=True)
def choice_margin(n_actions: int) -> float:  # pragma: no cover - compiled
    """:func:`choose`'s margin, as a share of the total weight: 4·A·(e^SKIP_BELOW + 2^-50)."""
    return 4.0 * n_actions * (math.exp(SKIP_BELOW) + 2.0 ** -50)


@njit(cache=True, nogil=True, inline="always")
def choose(log_w: np.ndarray, top: float, u: float, cumulative: np.ndarray, margin: float) -> int:  # pragma: no cover - compiled
    """The action :func:`pipeline.policy.sample_from_log_weights` draws with uniform ``u`` from
    the log weights ``log_w - top`` (``log_w`` (A,), ``top`` its maximum): the number of cumulative
    weights, the last excluded, that are <= u·total. ``cumulative`` (A,) is scratch; ``margin`` is
    :func:`choice_margin`'s.

    It first sums the weights with those below e^SKIP_BELOW taken as 0, which saves most of the
    step's exp calls once a learner prefers some actions strongly. Each cumulative weight then
    differs from the exact sum's by at most the skipped weights (< A·e^SKIP_BELOW) and the
    additions' rounding (< 2A·2^-53 of the total), u·total by as much again and its own
    rounding, all less than half the margin of the total (at least 1). So a choice whose
    threshold u·total lies farther than the margin from the cumulative weights on both sides
    is the exact one. The rest (any NaN, and at most 2(A-1) margins' worth of u: 1.2·10⁻⁶ of the
    steps for 9 actions; 65 of the default sweep's 94.5 M) are redone with every weight evaluated,
    in the reference's order: the same action, bit for bit, in every case.
    """
    action = _inverse_cdf(log_w, top, u, cumulative, SKIP_BELOW)
    total = cumulative[-1]
    threshold, tolerance = u * total, margin * total
    if ((action == 0 or threshold - cumulative[action - 1] > tolerance)
            and (action == log_w.shape[0] - 1 or cumulative[action] - threshold > tolerance)):
        return action
    return exact_choice(log_w, top, u, cumulative)


@njit(cache=True, nogil=True)
def exact_choice(log_w: np.ndarray, top: float, u: float, cumulative: np.ndarray) -> int:  # pragma: no cover - compiled
    """:func:`choose` with every weight evaluated: the reference's sums, in its order."""
    return _inverse_cdf(log_w, top, u, cumulative, -math.inf)  # nothing is below -inf: every exp is taken


@njit(cache=True, nogil=True, inline="always")
def _inverse_cdf(log_w: np.ndarray, top: float, u: float, cumulative: np.ndarray,
                 skip_below: float) -> int:  # pragma: no cover - compiled
    """The number of cumulative weights exp(log_w - top), the last excluded, that are <= u·total,
    with the weights whose log is below ``skip_below`` taken as 0; ``cumulative`` gets the sums."""
    total = 0.0
    for a in range(log_w.shape[0]):
        x = log_w[a] - top
        if not x < skip_below:
            total += math.exp(x)
        cumulative[a] = total
    threshold = u * total
    action = 0
    for a in range(log_w.shape[0] - 1):
        action += cumulative[a] <= threshold
    return action


#: The arrays and settings of one batch that :func:`run_episode` reads and writes, by name
#: (a namedtuple: numba passes it as one typed struct, at the cost of positional arguments).
EpisodeArrays = namedtuple("EpisodeArrays", [
    # the task (by pair s·A + a) and the random draws
    "drawn", "starts", "next_state", "reward_of_pair", "teacher", "agrees", "truth", "goal",
    "end_at_goal", "n_states", "n_actions",
    # the teacher model (pipeline.teacher): by pair, P(speak) and P(right); per row, the run's accuracy factor
    "speak", "correct", "row_accuracy",
    # the rows: Q/V/Δ table, learning settings, Policy Shaping's log Pr_c lookup
    "table", "delta32", "delta_offset", "n_told", "n_clear", "tau", "alpha", "gamma", "log_pc_lookup", "lookup_base",
    # CLEAR's rows (pipeline.engine._ClearRows) and the per-episode prediction cache
    "by_state", "by_action", "clear_trained", "keep_untrained", "add_scale", "add_by_division", "logit_c",
    "cached_in", "cached_sign", "cached_log_pc0", "sampled", "arrival", "u_pred",
    # written: the trajectories (for CLEAR's training), the returns and the feedback counts
    "traj_states", "traj_actions", "traj_pairs", "traj_valid", "returns", "given", "agreeing", "passed",
    "passed_agreeing", "spoken", "spoken_agreeing",
    # CLEAR's rows' filters (pipeline.filters): code, parameter row, per-row state, trust C
    "filter_code", "filter_params", "filter_state", "trust",
])


@njit(cache=True, nogil=True)
def run_episode(episode: int, draw_offset: int, k: EpisodeArrays) -> None:  # pragma: no cover - compiled
    """Run episode ``episode`` (from 0) of every row; ``k`` an :class:`EpisodeArrays`
    (see :func:`pipeline.engine.run_batch`).

    Row i's draws for this episode are ``k.drawn[i, draw_offset:draw_offset + 1 + 2·T]``:
    the start cell, then per step the action uniform and the feedback uniform; the teacher
    answers from the feedback uniform as :func:`pipeline.teacher.teacher_answer` says.
    ``table`` ``(rows·S, width)``: line i·S + s holds Q(s, ·), then V(s) at column A;
    ``delta32`` is the same memory as int32, Δ(s, a) at column ``delta_offset + a``.
    Rows ``< n_told`` use Policy Shaping: rows ``< n_clear`` on CLEAR's filtered Δ, the
    others on the teacher's Δ; log Pr_c of an integer Δ is ``log_pc_lookup[lookup_base[i] + Δ]``.
    CLEAR row i with ``sampled[i]`` draws pred_s of (s_t, a) from ``u_pred[i, t·A + a]``
    (:func:`_clear_sample`) instead of the cached argmax; with ``arrival[i]`` its Δ column
    holds the sum of its filtered signals (a signal is filtered by this step's prediction).
    Written: the ``traj_*`` arrays (for CLEAR's training), ``returns[i, episode]``, and
    ``given``/``agreeing``/``passed``/``passed_agreeing`` are incremented (``truth``: the
    true-goal oracle's ±1 by pair). ``cached_*``: see :func:`_clear_predict`.
    """
    drawn, starts, speak, correct, row_accuracy = k.drawn, k.starts, k.speak, k.correct, k.row_accuracy
    next_state, reward_of_pair, teacher, agrees, truth = k.next_state, k.reward_of_pair, k.teacher, k.agrees, k.truth
    goal, end_at_goal, n_states, n_actions = k.goal, k.end_at_goal, k.n_states, k.n_actions
    table, delta32, delta_offset, n_told, n_clear = k.table, k.delta32, k.delta_offset, k.n_told, k.n_clear
    tau, alpha, gamma, log_pc_lookup, lookup_base = k.tau, k.alpha, k.gamma, k.log_pc_lookup, k.lookup_base
    by_state, by_action, clear_trained, keep_untrained = k.by_state, k.by_action, k.clear_trained, k.keep_untrained
    add_scale, add_by_division, logit_c = k.add_scale, k.add_by_division, k.logit_c
    cached_in, cached_sign, cached_log_pc0 = k.cached_in, k.cached_sign, k.cached_log_pc0
    sampled, arrival, u_pred = k.sampled, k.arrival, k.u_pred
    traj_states, traj_actions, traj_pairs, traj_valid = k.traj_states, k.traj_actions, k.traj_pairs, k.traj_valid
    returns, given, agreeing, passed, passed_agreeing = k.returns, k.given, k.agreeing, k.passed, k.passed_agreeing
    spoken, spoken_agreeing = k.spoken, k.spoken_agreeing
    filter_code, filter_params, filter_state, trust = k.filter_code, k.filter_params, k.filter_state, k.trust
    n_rows = table.shape[0] // n_states
    n_steps = traj_actions.shape[0]
    n_starts = starts.shape[0]
    log_w = np.empty(n_actions)
    cumulative = np.empty(n_actions)
    skip_margin = choice_margin(n_actions)
    lpc = np.empty(n_actions)
    value_sign = np.zeros(n_actions, dtype=np.int64)  # sign of the value the learner is told, per action
    step_sign = np.zeros(n_actions, dtype=np.int64)  # CLEAR: sign(pred_s) per action at this step
    for i in range(n_rows):
        s = starts[min(int(drawn[i, draw_offset] * n_starts), n_starts - 1)]
        traj_states[0, i] = s
        active = True
        row_tau = tau[i]
        told = i < n_told
        base = lookup_base[i] if told else 0
        ret = 0.0
        row_given = 0
        row_agreeing = 0
        row_passed = 0
        row_passed_agreeing = 0
        row_spoken = 0
        row_spoken_agreeing = 0
        for t in range(n_steps):
            line = i * n_states + s
            v = table[line, n_actions]
            for a in range(n_actions):
                log_w[a] = (table[line, a] - v) / row_tau
            if told:
                # Pr_p ∝ Pr_q·Pr_c in log space, each part shifted to a maximum of 0.
                if i >= n_clear:  # Policy Shaping: told Δ, and counted here (every Δ ≠ 0 was spoken)
                    for a in range(n_actions):
                        d = delta32[line, delta_offset + a]
                        lpc[a] = log_pc_lookup[base + d]
                        if d != 0 and active:
                            right = (1 if d > 0 else -1) == truth[s * n_actions + a]
                            row_passed += 1
                            row_passed_agreeing += right
                            row_spoken += 1
                            row_spoken_agreeing += right
                elif not clear_trained[i]:
                    for a in range(n_actions):
                        d = delta32[line, delta_offset + a] if keep_untrained[i] or arrival[i] else 0
                        lpc[a] = log_pc_lookup[base + d]
                        value_sign[a] = 1 if d > 0 else (-1 if d < 0 else 0)
                        step_sign[a] = 0
                elif filter_code[i] != 0:  # a filter beyond the paper's (pipeline.filters)
                    for a in range(n_actions):
                        d = delta32[line, delta_offset + a]
                        p_fall, p_stagnate, p_rise, pred = _clear_probabilities(i, s, a, n_states, by_state, by_action)
                        value = filter_value(filter_code[i], filter_params[i], float(d), p_fall, p_stagnate, p_rise,
                                             pred, add_scale[i], trust[i], filter_state[i, 0], filter_state[i, 1])
                        lpc[a] = _log_expit(value * logit_c[i]) if value != 0 else _log_expit(0.0)
                        value_sign[a] = 1 if value > 0 else (-1 if value < 0 else 0)
                elif sampled[i]:
                    for a in range(n_actions):
                        d = delta32[line, delta_offset + a]
                        sign, log_pc_add = _clear_sample(i, s, a, n_states, by_state, by_action,
                                                         u_pred[i, t * n_actions + a], add_scale[i], logit_c[i])
                        step_sign[a] = sign
                        if d != 0 and arrival[i]:  # already filtered, signal by signal
                            lpc[a] = log_pc_lookup[base + d]
                            value_sign[a] = 1 if d > 0 else (-1 if d < 0 else 0)
                        elif d != 0:
                            lpc[a] = log_pc_lookup[base + sign * abs(d)]
                            value_sign[a] = sign
                        else:
                            lpc[a] = log_pc_add
                            value_sign[a] = sign if add_scale[i] > 0 else 0
                else:
                    if cached_in[line] != episode:
                        _clear_predict(i, s, line, n_states, n_actions, by_state, by_action, cached_sign,
                                       cached_log_pc0)
                        cached_in[line] = episode
                    for a in range(n_actions):
                        d = delta32[line, delta_offset + a]
                        slot = line * n_actions + a
                        step_sign[a] = cached_sign[slot]
                        if d != 0 and arrival[i]:  # already filtered, signal by signal
                            lpc[a] = log_pc_lookup[base + d]
                            value_sign[a] = 1 if d > 0 else (-1 if d < 0 else 0)
                        elif d != 0:  # KEEP, INVERT or DISCARD: sign(pred)·|Δ|, an integer
                            lpc[a] = log_pc_lookup[base + cached_sign[slot] * abs(d)]
                            value_sign[a] = cached_sign[slot]
                        else:  # ADD (or DISCARD if pred is stagnate)
                            if math.isnan(cached_log_pc0[slot]):
                                cached_log_pc0[slot] = _clear_add_log_pc(
                                    i, s, a, n_states, by_state, by_action, cached_sign[slot], add_scale[i],
                                    add_by_division, logit_c[i])
                            lpc[a] = cached_log_pc0[slot]
                            value_sign[a] = cached_sign[slot] if add_scale[i] > 0 else 0
                if active and i < n_clear:
                    for a in range(n_actions):
                        if value_sign[a] != 0:
                            right = value_sign[a] == truth[s * n_actions + a]
                            row_passed += 1
                            row_passed_agreeing += right
                            if delta32[line, delta_offset + a] != 0:  # the teacher spoke about the pair
                                row_spoken += 1
                                row_spoken_agreeing += right
                lpc_max = lpc[0]
                for a in range(1, n_actions):
                    lpc_max = max(lpc_max, lpc[a])
                if lpc_max == -math.inf:  # Pr_c = 0 everywhere: fall back to Pr_q
                    for a in range(n_actions):
                        lpc[a] = 0.0
                    lpc_max = 0.0
                told_max = -math.inf
                for a in range(n_actions):
                    log_w[a] += lpc[a] - lpc_max
                    told_max = max(told_max, log_w[a])
            else:
                told_max = 0.0  # (Q - V)/τ has maximum 0 already; x - 0.0 is x
            action = choose(log_w, told_max, drawn[i, draw_offset + 1 + 2 * t], cumulative, skip_margin)

            pair = s * n_actions + action
            s_next = next_state[pair]
            r = reward_of_pair[pair]
            traj_actions[t, i] = action
            traj_pairs[t, i] = pair
            if active:
                ret += r
                u_feedback = drawn[i, draw_offset + 2 + 2 * t]
                if u_feedback < speak[pair]:  # pipeline.teacher.teacher_answer
                    flipped = u_feedback < speak[pair] * (1.0 - correct[pair] * row_accuracy[i])
                    row_given += 1
                    row_agreeing += agrees[pair] != flipped
                    if told:
                        f = -teacher[pair] if flipped else teacher[pair]
                        if i < n_clear and filter_code[i] != 0 and clear_trained[i]:
                            _filter_observe(i, s, action, n_states, by_state, by_action, filter_code[i],
                                            filter_params[i], f, filter_state)
                        if i < n_clear and arrival[i]:  # the signal, filtered as it arrives
                            if clear_trained[i]:
                                f = step_sign[action] * abs(f)
                            elif not keep_untrained[i]:
                                f = 0
                        delta32[line, delta_offset + action] += f
            bootstrap = table[i * n_states + s_next, n_actions]  # V(s') before V(s) changes
            terminal = end_at_goal and s_next == goal
            if terminal:
                target = r
            else:
                target = r + gamma[i] * bootstrap
            q_sa = table[line, action]
            if active:
                table[line, action] = q_sa + (target - q_sa) * alpha[i]
                v = table[line, 0]
                for a in range(1, n_actions):
                    v = max(v, table[line, a])
                table[line, n_actions] = v
            if end_at_goal:
                traj_valid[t, i] = active
                if not active:
                    s_next = s
                if terminal:
                    active = False
            traj_states[t + 1, i] = s_next
            s = s_next
        returns[i, episode] = ret
        given[i] += row_given
        agreeing[i] += row_agreeing
        passed[i] += row_passed
        passed_agreeing[i] += row_passed_agreeing
        spoken[i] += row_spoken
        spoken_agreeing[i] += row_spoken_agreeing


@njit(cache=True, nogil=True, inline="always")
def _clear_jll(state_line: int, i: int, a: int, by_state: np.ndarray, by_action: np.ndarray,
              k: int) -> float:  # pragma: no cover - compiled
    """Row i's joint log likelihood of class k for its pair (s, a), line i·S + s of ``by_state``
    (pipeline.engine._ClearRows)."""
    jll: float = by_state[k, state_line] + by_action[k, a, i]
    return jll


@njit(cache=True, nogil=True)
def _clear_probabilities(i: int, s: int, a: int, n_states: int, by_state: np.ndarray,
                         by_action: np.ndarray) -> tuple[float, float, float, int]:  # pragma: no cover - compiled
    """Row i's predict_proba of (s, a), as pipeline.clear.probabilities_from_jll, and its argmax
    (ties to the lowest class)."""
    state_line = i * n_states + s
    j0 = _clear_jll(state_line, i, a, by_state, by_action, FALL)
    j1 = _clear_jll(state_line, i, a, by_state, by_action, STAGNATE)
    j2 = _clear_jll(state_line, i, a, by_state, by_action, RISE)
    top = max(max(j0, j1), j2)
    w0, w1, w2 = math.exp(j0 - top), math.exp(j1 - top), math.exp(j2 - top)
    total = w0 + w1 + w2
    pred = FALL if j0 == top else (STAGNATE if j1 == top else RISE)
    return w0 / total, w1 / total, w2 / total, pred


@njit(cache=True, nogil=True)
def _calibrated(p_fall: float, p_stagnate: float, p_rise: float,
                temperature: float) -> tuple[float, float, float]:  # pragma: no cover - compiled
    """pipeline.filters.calibrated for one pair."""
    if temperature == 1.0:
        return p_fall, p_stagnate, p_rise
    power = 1.0 / temperature
    q0, q1, q2 = p_fall ** power, p_stagnate ** power, p_rise ** power
    total = q0 + q1 + q2
    return q0 / total, q1 / total, q2 / total


@njit(cache=True, nogil=True)
def _good_log_odds(p_fall: float, p_stagnate: float, p_rise: float) -> float:  # pragma: no cover - compiled
    """pipeline.filters.good_log_odds for one pair (bounded by ±20, MAX_LOG_ODDS)."""
    half = 0.5 * p_stagnate
    good, bad = p_rise + half, p_fall + half
    odds = (math.log(good) if good > 0 else -math.inf) - (math.log(bad) if bad > 0 else -math.inf)
    return min(max(odds, -20.0), 20.0)


@njit(cache=True, nogil=True)
def filter_value(code: int, params: np.ndarray, d: float, p_fall: float, p_stagnate: float, p_rise: float, pred: int,
                 add_scale: float, trust: float, compared: float, agreed: float) -> float:  # pragma: no cover - compiled
    """The value a filter beyond the paper's gives Policy Shaping for one pair: the twin of
    ``pipeline.filters.FILTERS[...].decide`` for codes 1 (none), 2 (clear-gated), 3 (clear-bayes),
    4 (rime), with ``params`` its parameter_array and (compared, agreed) its state."""
    if code == 1:
        return d
    if code == 2:
        threshold, temperature = params[0], params[1]
        q0, q1, q2 = _calibrated(p_fall, p_stagnate, p_rise, temperature)
        if d != 0:
            against = q0 if d > 0 else q2
            return -d if against > threshold else d
        if pred == STAGNATE:
            return 0.0
        confidence = q0 if pred == FALL else q2
        return add_scale * confidence * (-1.0 if pred == FALL else 1.0)
    if code == 4:  # rime: keep_above, flip_below, temperature
        q0, q1, q2 = _calibrated(p_fall, p_stagnate, p_rise, params[2])
        if d != 0:
            good = 1.0 / (1.0 + math.exp(-_good_log_odds(q0, q1, q2)))
            of_label = good if d > 0 else 1.0 - good
            if of_label >= params[0]:
                return d
            return -d if of_label < params[1] else 0.0
        if pred == STAGNATE:
            return 0.0
        confidence = q0 if pred == FALL else q2
        return add_scale * confidence * (-1.0 if pred == FALL else 1.0)
    # code 3, clear-bayes: online, prior_strength, temperature
    online, strength, temperature = params[0], params[1], params[2]
    a = (strength * trust + agreed) / (strength + compared) if online == 1.0 else trust
    a = min(max(a, 1e-6), 1.0 - 1e-6)  # ACCURACY_EPSILON
    q0, q1, q2 = _calibrated(p_fall, p_stagnate, p_rise, temperature)
    log_odds = _good_log_odds(q0, q1, q2) + d * (math.log(a) - math.log1p(-a))
    scale = (math.log(trust) if trust > 0 else -math.inf) - (math.log1p(-trust) if trust < 1 else -math.inf)
    if not (math.isfinite(scale) and scale != 0):
        scale = -1.0 if trust < 0.5 else 1.0
    return log_odds / scale


@njit(cache=True, nogil=True)
def _filter_observe(i: int, s: int, a: int, n_states: int, by_state: np.ndarray, by_action: np.ndarray, code: int,
                    params: np.ndarray, f: int, filter_state: np.ndarray) -> None:  # pragma: no cover - compiled
    """A stateful filter's update for row i's signal f on (s, a) (pipeline.filters.BayesFilter.observe)."""
    if code != 3 or params[0] != 1.0 or f == 0:
        return
    p_fall, p_stagnate, p_rise, _ = _clear_probabilities(i, s, a, n_states, by_state, by_action)
    q0, q1, q2 = _calibrated(p_fall, p_stagnate, p_rise, params[2])
    lean = _good_log_odds(q0, q1, q2)
    if lean != 0:
        filter_state[i, 0] += 1.0
        if (f > 0) == (lean > 0):
            filter_state[i, 1] += 1.0


@njit(cache=True, nogil=True)
def _clear_predict(i: int, s: int, line: int, n_states: int, n_actions: int, by_state: np.ndarray,
                   by_action: np.ndarray, cached_sign: np.ndarray,
                   cached_log_pc0: np.ndarray) -> None:  # pragma: no cover - compiled
    """pred_s of trained row i for every action in state s, stored for this episode.

    ``cached_sign[line·A + a]``: -1, 0 or 1 for pred_s fall, stagnate or rise (ties go to
    the lowest class), so that a non-zero Δ is filtered to sign·|Δ| (KEEP, INVERT or
    DISCARD). ``cached_log_pc0`` is reset to NaN: log Pr_c of ADD for Δ = 0, computed when
    first needed (:func:`_clear_add_log_pc`). The classifier changes only between
    episodes, so one computation per visited state and episode serves every step in it.
    """
    n_classes = by_state.shape[0]
    state_line = i * n_states + s
    for a in range(n_actions):
        fall = _clear_jll(state_line, i, a, by_state, by_action, FALL)
        stagnate = _clear_jll(state_line, i, a, by_state, by_action, STAGNATE)
        top = max(fall, stagnate)
        for k in range(STAGNATE + 1, n_classes):
            top = max(top, _clear_jll(state_line, i, a, by_state, by_action, k))
        if fall == top:
            sign = -1
        elif stagnate == top:
            sign = 0
        else:
            sign = 1
        cached_sign[line * n_actions + a] = sign
        cached_log_pc0[line * n_actions + a] = math.nan


@njit(cache=True, nogil=True)
def _clear_sample(i: int, s: int, a: int, n_states: int, by_state: np.ndarray, by_action: np.ndarray, u: float,
                  add_scale: float, logit_c: float) -> tuple[int, float]:  # pragma: no cover - compiled
    """``prediction="sample"``: (sign(pred_s), log Pr_c of ADD's value) for row i's pair (s, a).

    pred_s is drawn by :func:`pipeline.clear.sample_prediction`'s rule from the uniform
    ``u``: the number of cumulative weights ``w_k = exp(jll_k - max)``, the last excluded,
    that are ``<= u·Σw``; ADD's value is ``±add_scale·(w_pred / Σw)``.
    """
    n_classes = by_state.shape[0]
    state_line = i * n_states + s
    top = _clear_jll(state_line, i, a, by_state, by_action, 0)
    for k in range(1, n_classes):
        top = max(top, _clear_jll(state_line, i, a, by_state, by_action, k))
    total = 0.0
    for k in range(n_classes):
        jll = _clear_jll(state_line, i, a, by_state, by_action, k)
        total += 1.0 if jll == top else math.exp(jll - top)
    threshold = u * total
    cumulative = 0.0
    pred = 0
    chosen = 0.0
    for k in range(n_classes):
        jll = _clear_jll(state_line, i, a, by_state, by_action, k)
        w = 1.0 if jll == top else math.exp(jll - top)
        cumulative += w
        if k == pred:
            chosen = w
        if k < n_classes - 1 and cumulative <= threshold:
            pred = k + 1
    sign = pred - 1  # fall -1, stagnate 0, rise +1 (pipeline.nb.CLEAR_CLASSES order)
    if sign == 0:
        return 0, _log_expit(0.0)
    value = add_scale * (chosen / total)
    if sign < 0:
        value = -value
    return sign, _log_expit(value * logit_c) if value != 0 else _log_expit(0.0)


@njit(cache=True, nogil=True)
def _clear_add_log_pc(i: int, s: int, a: int, n_states: int, by_state: np.ndarray, by_action: np.ndarray, sign: int,
                      add_scale: float, add_by_division: bool, logit_c: float) -> float:  # pragma: no cover - compiled
    """log Pr_c of CLEAR's value for Δ = 0: ±add_scale·probs[pred] (ADD), or 0 for stagnate."""
    if sign == 0:
        return _log_expit(0.0)
    n_classes = by_state.shape[0]
    state_line = i * n_states + s
    top = _clear_jll(state_line, i, a, by_state, by_action, 0)
    for k in range(1, n_classes):
        top = max(top, _clear_jll(state_line, i, a, by_state, by_action, k))
    evidence = 0.0  # Σ_k exp(jll_k - top); 1/evidence = predict_proba of pred_s
    for k in range(n_classes):
        jll = _clear_jll(state_line, i, a, by_state, by_action, k)
        evidence += 1.0 if jll == top else math.exp(jll - top)  # exp(0) = 1 exactly
    if add_by_division:
        added = add_scale / evidence
    else:
        added = add_scale * (1.0 / evidence)
    value = added if sign > 0 else -added
    return _log_expit(value * logit_c) if value != 0 else _log_expit(0.0)


@njit(cache=True, nogil=True)
def clear_train(episode: int, episodes: int, first_row: int, returns: np.ndarray, r_max: np.ndarray, r_min: np.ndarray,
                best_pairs: np.ndarray, skip_first: np.ndarray, pairs: np.ndarray, valid: np.ndarray,
                sample_feature: np.ndarray, sample_value: np.ndarray, feature_count: np.ndarray,
                class_count: np.ndarray) -> None:  # pragma: no cover - compiled
    """Label episode ``episode`` (from 1) of CLEAR rows ``first_row`` ... and add its samples.

    What pipeline.engine._ClearRows.end_episode does in numpy for one group of rows
    sharing a model: the label by pipeline.clear.episode_label; every step taken, except
    pairs of traj_m in a stagnate episode (and all of episode 1 with
    first_episode_label "skip"), adds weight e² to its label's class count and e² times
    each of its three feature values (``sample_feature``/``sample_value`` by pair) to
    the feature counts. All are integers, so the sums are exact in any order.
    """
    n_steps = pairs.shape[1]
    weight = float(episode * episode)
    share = episode / episodes
    for g in range(feature_count.shape[0]):
        i = first_row + g
        episode_return = returns[i]
        if episode_return > r_max[i]:
            label = RISE
        elif episode_return <= r_max[i] - share * (r_max[i] - r_min[i]):
            label = FALL
        else:
            label = STAGNATE
        if episode == 1 and skip_first[i]:
            continue
        for t in range(n_steps):
            pair = pairs[i, t]
            if not valid[i, t] or (label == STAGNATE and best_pairs[i, pair]):
                continue
            class_count[g, label] += weight
            for p in range(sample_feature.shape[1]):
                feature_count[g, label, sample_feature[pair, p]] += weight * sample_value[pair, p]


@njit(cache=True, nogil=True)
def clear_update_best(returns: np.ndarray, r_max: np.ndarray, r_min: np.ndarray, best_pairs: np.ndarray, pairs: np.ndarray,
                      valid: np.ndarray) -> None:  # pragma: no cover - compiled
    """After training: a new best return replaces R_max and traj_m; R_min follows the minimum."""
    for i in range(best_pairs.shape[0]):
        if returns[i] > r_max[i]:
            best_pairs[i, :] = False
            for t in range(pairs.shape[1]):
                if valid[i, t]:
                    best_pairs[i, pairs[i, t]] = True
            r_max[i] = returns[i]
        r_min[i] = min(r_min[i], returns[i])


@njit(cache=True, nogil=True)
def clear_tables(first_row: int, one_hot: bool, feature_log_prob: np.ndarray, class_log_prior: np.ndarray,
                 class_count: np.ndarray, grid: int, n_actions: int, by_state: np.ndarray, by_action: np.ndarray,
                 trained: np.ndarray) -> None:  # pragma: no cover - compiled
    """Rebuild CLEAR rows ``first_row`` ...'s likelihood tables from one group's model.

    The same sums, in the same order, as pipeline.clear.log_likelihood_tables followed by
    pipeline.engine._ClearRows._refresh: ``by_state[k, i·S + x·N + y] = (by_x[x] + prior)
    + by_y[y]`` and ``by_action[k, a, i]``, where a prior of NaN (untrained) is 0 and
    -inf (a class never seen) is the most negative float, as np.nan_to_num maps them.
    """
    n_states = grid * grid
    lowest = -np.finfo(np.float64).max
    for g in range(feature_log_prob.shape[0]):
        i = first_row + g
        total = 0.0
        for k in range(class_count.shape[1]):
            total += class_count[g, k]
        trained[i] = total > 0
        for k in range(feature_log_prob.shape[1]):
            prior = class_log_prior[g, k]
            prior = 0.0 if math.isnan(prior) else max(prior, lowest)
            for x in range(grid):
                if one_hot:
                    by_x = feature_log_prob[g, k, x] + prior
                else:
                    by_x = x * feature_log_prob[g, k, 0] + prior
                for y in range(grid):
                    by_y = feature_log_prob[g, k, grid + y] if one_hot else y * feature_log_prob[g, k, 1]
                    by_state[k, i * n_states + x * grid + y] = by_x + by_y
            for a in range(n_actions):
                if one_hot:
                    by_action[k, a, i] = feature_log_prob[g, k, 2 * grid + a]
                else:
                    by_action[k, a, i] = a * feature_log_prob[g, k, 2]


@njit(cache=True, nogil=True)
def nb_log_probs(feature_count: np.ndarray, class_count: np.ndarray, alpha: np.ndarray, fit_prior: np.ndarray,
                 feature_log_prob: np.ndarray, class_log_prior: np.ndarray) -> None:  # pragma: no cover - compiled
    """:meth:`pipeline.nb.BatchedMultinomialNB.update_log_probs`, written into ``feature_log_prob``
    ``(R, K, F)`` and ``class_log_prior`` ``(R, K)``, for counts and ``alpha`` ``(R,)`` that are
    whole numbers (below 2^53): their sums are then exact in any order, so this gives numpy's
    values wherever numpy's ``log`` is the C library's (it is on x86-64 without AVX-512).
    ``fit_prior`` ``(R,)``: False gives every class -log K, as sklearn's uniform prior."""
    n_models, n_classes, n_features = feature_count.shape
    uniform = -math.log(n_classes)
    for r in range(n_models):
        a = alpha[r]
        total = 0.0
        for k in range(n_classes):
            total += class_count[r, k]
        log_total = math.log(total)  # log 0 = -inf: an untrained model's prior is NaN, as numpy's
        for k in range(n_classes):
            smoothed = 0.0
            for f in range(n_features):
                smoothed += feature_count[r, k, f] + a
            log_smoothed = math.log(smoothed)
            for f in range(n_features):
                feature_log_prob[r, k, f] = math.log(feature_count[r, k, f] + a) - log_smoothed
            class_log_prior[r, k] = (math.log(class_count[r, k]) - log_total) if fit_prior[r] else uniform


#: CLEAR's end-of-episode state for :func:`run_episodes` when the batch's CLEAR rows form one
#: group (one feature encoding): :class:`pipeline.engine._ClearRows`' arrays and its model's.
ClearArrays = namedtuple("ClearArrays", [
    "r_max", "r_min", "best_pairs", "skip_first", "sample_feature", "sample_value", "feature_count",
    "class_count", "alpha", "fit_prior", "feature_log_prob", "class_log_prior", "one_hot", "grid",
])


@njit(cache=True, nogil=True)
def run_episodes(first: int, count: int, episodes: int, tau_decay: np.ndarray, k: EpisodeArrays,
                 has_clear: bool, c: ClearArrays) -> None:  # pragma: no cover - compiled
    """Episodes ``first`` ... ``first + count - 1`` (from 0) of every row, one compiled call for
    what :func:`pipeline.engine.run_batch` otherwise does episode by episode: :func:`run_episode`
    on this block of draws (``k.drawn`` from column 0), the decay of each row's ``k.tau`` after it
    (``tau_decay`` per row: the same product, so the same bits), and with ``has_clear`` CLEAR's
    end of episode for its one group of rows: :func:`clear_train`, :func:`clear_update_best`,
    :func:`nb_log_probs` and :func:`clear_tables`, in that order, as
    :meth:`pipeline.engine._ClearRows.end_episode` calls them."""
    draws = 1 + 2 * k.traj_actions.shape[0]
    n_clear = k.n_clear
    for b in range(count):
        episode = first + b
        run_episode(episode, b * draws, k)
        for i in range(k.tau.shape[0]):
            k.tau[i] = k.tau[i] * tau_decay[i]
        if has_clear:
            returns = k.returns[:n_clear, episode]
            pairs = k.traj_pairs[:, :n_clear].T
            valid = k.traj_valid[:, :n_clear].T
            clear_train(episode + 1, episodes, 0, returns, c.r_max, c.r_min, c.best_pairs, c.skip_first, pairs, valid,
                        c.sample_feature, c.sample_value, c.feature_count, c.class_count)
            clear_update_best(returns, c.r_max, c.r_min, c.best_pairs, pairs, valid)
            nb_log_probs(c.feature_count, c.class_count, c.alpha, c.fit_prior, c.feature_log_prob, c.class_log_prior)
            clear_tables(0, c.one_hot, c.feature_log_prob, c.class_log_prior, c.class_count, c.grid, k.n_actions,
                         k.by_state, k.by_action, k.clear_trained)
