"""Action selection: Boltzmann exploration (Section II-A) and Policy Shaping (Section II-B).

All functions work on the last axis (actions) of arrays of any leading shape and are
numerically stable: Boltzmann subtracts the row maximum before dividing by τ, and
Policy Shaping works in log space, using ``Pr_c = C^Δ / (C^Δ + (1-C)^Δ) = expit(Δ·logit C)``
so that Δ of any size and C = 0 or 1 give no overflow and no NaN.

Conventions where the formulas are undefined:

- Δ = 0 gives Pr_c = 1/2 for every C (C^0 = 1), also for C = 0 and C = 1.
- C = 1 and Δ < 0 (or C = 0 and Δ > 0) gives Pr_c = 0: that action is never taken.
- If Pr_c = 0 for every action of a state, the product policy is 0/0; it then falls back
  to the Boltzmann policy Pr_q (the feedback rules everything out, so it says nothing).
- C = 0.5 gives logit C = 0, the same Pr_c for every action, and exactly Pr_q.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.special import log_expit, logit


def _per_row(value: npt.ArrayLike, ndim: int) -> np.ndarray:
    """Broadcast a scalar or a ``(...,)`` per-row value against ``(..., A)`` arrays."""
    value = np.asarray(value, dtype=np.float64)
    return value.reshape(value.shape + (1,) * (ndim - value.ndim)) if value.ndim else value


def boltzmann_log_weights(q: npt.ArrayLike, tau: npt.ArrayLike) -> np.ndarray:
    """``(..., A)``: log of unnormalised Pr_q, shifted so each row's maximum is 0.

    ``q``: ``(..., A)`` Q-values; ``tau``: temperature, scalar or ``(...,)``, > 0.
    """
    q = np.asarray(q, dtype=np.float64)
    with np.errstate(over="ignore"):  # a gap over a tiny τ is -inf: probability 0, as it should be
        shifted: np.ndarray = (q - q.max(axis=-1, keepdims=True)) / _per_row(tau, q.ndim)
    return shifted


def feedback_log_probs(delta: npt.ArrayLike, logit_c: npt.ArrayLike) -> np.ndarray:
    """log Pr_c = log expit(Δ·logit C) elementwise (broadcasting), with Δ = 0 giving log 1/2
    for every C, C = 0 and C = 1 (logit ±inf) included."""
    delta = np.asarray(delta, dtype=np.float64)
    logit_c = np.asarray(logit_c, dtype=np.float64)
    scaled = np.zeros(np.broadcast_shapes(delta.shape, logit_c.shape))
    np.multiply(delta, logit_c, out=scaled, where=delta != 0)  # never forms 0·inf
    log_pc: np.ndarray = log_expit(scaled)  # scipy is untyped
    return log_pc


def feedback_log_weights(delta: npt.ArrayLike, logit_c: npt.ArrayLike) -> np.ndarray:
    """``(..., A)``: log Pr_c for each action, shifted so each row's maximum is 0.

    ``delta``: ``(..., A)`` feedback sums Δ (any real values); ``logit_c``: log(C/(1-C)),
    scalar or ``(...,)``, ±inf allowed (C = 1 / C = 0). A row where every action has
    Pr_c = 0 becomes all zeros (the Boltzmann fallback, see the module docstring).
    """
    delta = np.asarray(delta, dtype=np.float64)
    log_pc = feedback_log_probs(delta, _per_row(logit_c, delta.ndim))
    row_max = log_pc.max(axis=-1, keepdims=True)
    ruled_out = row_max == -np.inf
    log_pc -= np.where(ruled_out, 0.0, row_max)
    if ruled_out.any():
        log_pc[np.broadcast_to(ruled_out, log_pc.shape)] = 0.0
    return log_pc


def policy_shaping_log_weights(q: npt.ArrayLike, tau: npt.ArrayLike, delta: npt.ArrayLike, logit_c: npt.ArrayLike) -> np.ndarray:
    """``(..., A)``: log of unnormalised Pr_p = Pr_q·Pr_c, each row's maximum 0."""
    log_w: np.ndarray = boltzmann_log_weights(q, tau) + feedback_log_weights(delta, logit_c)
    log_w -= log_w.max(axis=-1, keepdims=True)
    return log_w


def normalise_log_weights(log_w: np.ndarray) -> np.ndarray:
    """``(..., A)`` probabilities from log weights whose row maximum is 0."""
    w = np.exp(log_w)
    probs: np.ndarray = w / w.sum(axis=-1, keepdims=True)
    return probs


def boltzmann_probs(q: npt.ArrayLike, tau: npt.ArrayLike) -> np.ndarray:
    """``(..., A)`` Pr_q(a|s) = exp(Q/τ) / Σ exp(Q/τ)."""
    return normalise_log_weights(boltzmann_log_weights(q, tau))


def policy_shaping_probs(q: npt.ArrayLike, tau: npt.ArrayLike, delta: npt.ArrayLike, c: npt.ArrayLike) -> np.ndarray:
    """``(..., A)`` Pr_p(a|s) ∝ Pr_q(a|s)·Pr_c(a|s) for trust ``c`` in [0, 1] (scalar or ``(...,)``)."""
    c = np.asarray(c, dtype=np.float64)
    if np.any((c < 0) | (c > 1)) or np.any(np.isnan(c)):
        raise ValueError(f"C must be in [0, 1], got {c}")
    return normalise_log_weights(policy_shaping_log_weights(q, tau, delta, logit(c)))


def sample_from_log_weights(log_w: np.ndarray, u: npt.ArrayLike) -> np.ndarray:
    """``(...,)`` int64 action indices drawn by inverse-CDF sampling.

    ``log_w``: ``(..., A)`` log weights with row maximum 0; ``u``: ``(...,)`` uniforms in [0, 1).
    The chosen action is the first whose cumulative weight exceeds ``u·total``, i.e. the
    number of cumulative weights ``<= u·total``. Because the largest weight is exp(0) = 1,
    the total is at least 1 and ``u·total < total`` in round-to-nearest (u <= 1 - 2⁻⁵³), so
    the index is always valid, and an action of weight 0 is never chosen. The cumulative
    sum is sequential, so the batched engine's column-wise additions give the same bits.
    """
    cumulative = np.cumsum(np.exp(log_w), axis=-1)
    threshold = np.asarray(u) * cumulative[..., -1]
    chosen: np.ndarray = (cumulative <= threshold[..., None]).sum(axis=-1)
    return chosen
