"""Statistics of learning curves: AUC, bootstrap CIs, ANOVA with Tukey HSD, mirror tests.

Pure functions over arrays, in the style of rliable: a learning-curve array has
shape ``(n_runs, n_episodes)`` and holds episode returns (sum of rewards).
Everything random takes a seed. Statistics that are undefined for the data
(one run, or every value equal) are returned as ``None`` rather than NaN so
that they serialise to JSON ``null``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence

import numpy as np
import numpy.typing as npt
import scipy.integrate
import scipy.stats

#: Bootstrap resamples used for every AUC confidence interval.
BOOTSTRAP_RESAMPLES = 10_000


def auc(returns: np.ndarray) -> np.ndarray:
    """Area under each learning curve by the composite trapezoidal rule (Section V-A).

    ``returns`` has shape ``(..., n_episodes)``; episodes are 1 apart, so the
    result (shape ``(...)``) is in reward units × episodes.
    """
    returns = np.asarray(returns, dtype=np.float64)
    if returns.shape[-1] < 2:
        raise ValueError("the AUC needs at least 2 episodes")
    area: np.ndarray = scipy.integrate.trapezoid(returns, dx=1.0, axis=-1)  # scipy is untyped
    return area


def bootstrap_mean_ci(values: np.ndarray, seed: int, confidence: float = 0.95) -> tuple[float, float]:
    """Percentile-bootstrap CI of the mean of ``values`` (shape ``(n,)``).

    The percentile method is used because BCa is undefined when all values are
    equal (as they are for a learner that never reaches the goal). One value
    gives the degenerate interval ``(v, v)``.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 1 or values.size == 0:
        raise ValueError("bootstrap_mean_ci needs a non-empty 1-D array")
    if values.size == 1 or np.all(values == values[0]):
        return float(values[0]), float(values[0])
    result = scipy.stats.bootstrap(
        (values,),
        np.mean,
        n_resamples=BOOTSTRAP_RESAMPLES,
        confidence_level=confidence,
        method="percentile",
        vectorized=True,
        rng=np.random.default_rng(seed),
    )
    return float(result.confidence_interval.low), float(result.confidence_interval.high)


def mean_curve_band(returns: np.ndarray, confidence: float = 0.95) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-episode mean and Student-t CI of the mean, for Fig. 4-style plots.

    ``returns`` has shape ``(n_runs, n_episodes)``; returns ``(mean, low, high)``
    each of shape ``(n_episodes,)``. With one run the band collapses onto the mean.
    """
    returns = np.asarray(returns, dtype=np.float64)
    mean = returns.mean(axis=0)
    n = returns.shape[0]
    if n < 2:
        return mean, mean.copy(), mean.copy()
    half = scipy.stats.t.ppf(0.5 + confidence / 2, df=n - 1) * returns.std(axis=0, ddof=1) / math.sqrt(n)
    return mean, mean - half, mean + half


def _finite_or_none(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def _testable(groups: Sequence[np.ndarray]) -> bool:
    """ANOVA and Tukey need ≥2 groups, ≥2 values each, and some within-group spread."""
    return len(groups) >= 2 and all(len(g) >= 2 for g in groups) and any(np.ptp(g) > 0 for g in groups)


def anova_p(groups: Sequence[np.ndarray]) -> float | None:
    """One-way ANOVA p-value (scipy.stats.f_oneway) across ``groups`` of AUCs, or None if undefined."""
    groups = [np.asarray(g, dtype=np.float64) for g in groups]
    if not _testable(groups):
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return _finite_or_none(scipy.stats.f_oneway(*groups).pvalue)


def tukey_pairs(groups: Mapping[str, np.ndarray],
                pairs: Sequence[tuple[str, str]] | None = None) -> dict[str, float | None]:
    """Tukey HSD p-value of every pair of named groups, as scipy.stats.tukey_hsd gives it.

    Keys are ``"A vs B"`` with A before B in the mapping's order; values are
    None when the test is undefined for the data. ``pairs`` (names ``(A, B)``) asks for
    those pairs only, keyed ``"A vs B"`` as given: the test is still over all the groups
    (their pooled variance and number), so each p is the one of the full table. The statistic is scipy's
    (Tukey-Kramer standard error, pooled variance, ``df = N - k``), and the p-value
    is scipy's ``studentized_range.sf`` of it, evaluated on the k(k-1)/2 pairs
    only: ``tukey_hsd`` evaluates the whole k×k matrix, and each value is a
    numerical double integral (~3 ms), so this halves the sweep summary's cost
    with the same numbers (tested equal to ``tukey_hsd``).
    """
    names = list(groups)
    arrays = [np.asarray(groups[n], dtype=np.float64) for n in names]
    if pairs is None:
        index = [(i, j) for i in range(len(names)) for j in range(i + 1, len(names))]
    else:
        index = [(names.index(a), names.index(b)) for a, b in pairs]
    if not _testable(arrays):
        return {f"{names[i]} vs {names[j]}": None for i, j in index}
    means = np.asarray([np.mean(a) for a in arrays])
    sizes = np.asarray([a.size for a in arrays])
    variances = np.asarray([np.var(a, ddof=1) for a in arrays])
    df = int(sizes.sum()) - len(arrays)
    mse = np.sum(variances * (sizes - 1)) / df
    normalize = 2 / sizes[0] if np.unique(sizes).size == 1 else 1 / sizes + 1 / sizes[None].T
    stand_err = np.broadcast_to(np.sqrt(normalize * mse / 2), (len(arrays), len(arrays)))
    rows, cols = np.asarray(index, dtype=np.intp).reshape(-1, 2).T
    statistic = np.abs(means[rows] - means[cols]) / stand_err[rows, cols]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        pvalues = scipy.stats.studentized_range.sf(statistic, len(arrays), df)
    return {f"{names[i]} vs {names[j]}": _finite_or_none(p) for (i, j), p in zip(index, pvalues)}


def welch_p(a: np.ndarray, b: np.ndarray) -> float | None:
    """Two-sided Welch t-test p-value (unequal variances) of two AUC samples, or None if undefined."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if len(a) < 2 or len(b) < 2:
        return None
    if np.ptp(a) == 0 and np.ptp(b) == 0:
        return 1.0 if a[0] == b[0] else 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return _finite_or_none(scipy.stats.ttest_ind(a, b, equal_var=False).pvalue)


# --- helpers of the replay's bootstrap (pipeline.replay, pipeline.baselines) -------------------


def ratio(numerator: npt.ArrayLike, denominator: npt.ArrayLike) -> np.ndarray:
    """``numerator / denominator`` elementwise, NaN where the denominator is 0."""
    numerator, denominator = np.broadcast_arrays(np.asarray(numerator, dtype=np.float64), np.asarray(denominator, dtype=np.float64))
    out = np.full(numerator.shape, np.nan)
    np.divide(numerator, denominator, out=out, where=denominator > 0)
    return out


def nan_quantiles(values: np.ndarray, probabilities: Sequence[float]) -> np.ndarray:
    """``np.nanquantile`` along the last axis, taking numpy's fast path for the slices without NaN."""
    flat = values.reshape(-1, values.shape[-1])
    has_nan = np.isnan(flat).any(axis=1)
    out = np.empty((len(probabilities), flat.shape[0]))
    if (~has_nan).any():
        out[:, ~has_nan] = np.quantile(flat[~has_nan], probabilities, axis=1)
    if has_nan.any():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN slice: undefined -> NaN
            out[:, has_nan] = np.nanquantile(flat[has_nan], probabilities, axis=1)
    return out.reshape((len(probabilities),) + values.shape[:-1])


def bootstrap_weights(n: int, n_resamples: int, rng: np.random.Generator) -> np.ndarray:
    """``(n, n_resamples)`` float64: how often each of ``n`` units is drawn in each resample.

    Each resample draws ``n`` units with replacement, so a pooled statistic of resample
    ``b`` is ``values.T @ weights[:, b]``.
    """
    draws = rng.integers(0, n, size=(n_resamples, n))
    return _draw_counts(draws, np.arange(n), n).T


def distinct_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index of the first occurrence of each distinct row of ``rows`` ``(n, ...)``, and each row's distinct-row number ``(n,)``."""
    seen: dict[bytes, int] = {}
    which = np.array([seen.setdefault(row.tobytes(), len(seen)) for row in np.ascontiguousarray(rows)], dtype=np.int64)
    first = np.zeros(len(seen), dtype=np.int64)
    first[which[::-1]] = np.arange(len(which))[::-1]
    return first, which


def joint_bootstrap_draws(n_participants: int, n_classifiers: int, n_resamples: int,
                          seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The draws of a joint bootstrap: participants ``(B, P)`` and classifiers ``(B, R)``, indices drawn with replacement."""
    rng = np.random.default_rng(seed)
    participants = rng.integers(0, n_participants, size=(n_resamples, n_participants))
    classifiers = rng.integers(0, n_classifiers, size=(n_resamples, n_classifiers))
    return participants, classifiers


def _draw_counts(draws: np.ndarray, which: np.ndarray, n_distinct: int) -> np.ndarray:
    """``(B, U)`` float64: how often resample ``b`` of ``draws`` ``(B, n)`` drew a unit of each distinct kind ``which`` ``(n,)``."""
    counts = np.empty((draws.shape[0], n_distinct))
    block = max(1, 2**22 // max(1, draws.shape[1]))  # bounds the index array's memory
    for start in range(0, draws.shape[0], block):
        chunk = draws[start:start + block]
        kinds = which[chunk] + n_distinct * np.arange(chunk.shape[0])[:, None]
        counts[start:start + chunk.shape[0]] = np.bincount(
            kinds.ravel(), minlength=chunk.shape[0] * n_distinct).reshape(chunk.shape[0], n_distinct)
    return counts


def joint_bootstrap_sums(values: np.ndarray, seed: int, n_resamples: int) -> np.ndarray:
    """``(B, S)`` sums of ``values`` ``(P, R, S)`` over participants and classifiers resampled jointly.

    Resample ``b`` draws ``P`` participants and ``R`` classifiers with replacement
    (:func:`joint_bootstrap_draws`) and sums ``values[p, r]`` over every drawn pair,
    ``sum_i sum_j values[p_bi, r_bj]``. Participants whose rows are identical (most
    are, in a crowd that labels the same actions) and classifiers whose columns are
    identical contribute the same, so the draws are counted per distinct row ``(B, U)``
    and per distinct column ``(B, V)`` and the sum is two matrix products over the
    ``U x V`` distinct values: ``U V S`` per resample instead of ``P R S``.
    """
    values = np.asarray(values, dtype=np.float64)
    n_participants, n_classifiers, n_stats = values.shape
    participants, classifiers = joint_bootstrap_draws(n_participants, n_classifiers, n_resamples, seed)
    row_first, row_kind = distinct_rows(values)
    column_first, column_kind = distinct_rows(values.transpose(1, 0, 2))
    distinct = values[np.ix_(row_first, column_first)]  # (U, V, S)
    by_row = _draw_counts(participants, row_kind, row_first.size)  # (B, U)
    by_column = _draw_counts(classifiers, column_kind, column_first.size)  # (B, V)
    over_rows = (by_row @ distinct.reshape(row_first.size, -1)).reshape(n_resamples, column_first.size, n_stats)
    stats: np.ndarray = np.einsum("bvs,bv->bs", over_rows, by_column)
    return stats
