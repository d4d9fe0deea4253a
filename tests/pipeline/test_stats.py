"""Exact tests of pipeline.stats on tiny hand-computed arrays."""

import math

import numpy as np
import pytest
import scipy.stats

from pipeline.stats import (
    anova_p,
    auc,
    bootstrap_mean_ci,
    bootstrap_weights,
    distinct_rows,
    joint_bootstrap_draws,
    joint_bootstrap_sums,
    mean_curve_band,
    tukey_pairs,
    welch_p,
)


def test_auc_is_the_composite_trapezoid():
    # (1+2)/2 + (2+3)/2 = 4 ; (0+10)/2 = 5 ; 2+2 halves = 2
    assert auc(np.array([[1.0, 2.0, 3.0]])).tolist() == [4.0]
    assert auc(np.array([[0.0, 10.0], [2.0, 2.0]])).tolist() == [5.0, 2.0]


def test_auc_equals_sum_minus_half_the_end_points():
    returns = np.random.default_rng(0).normal(size=(4, 30))
    expected = returns.sum(axis=1) - (returns[:, 0] + returns[:, -1]) / 2
    np.testing.assert_allclose(auc(returns), expected, rtol=0, atol=1e-12)


def test_auc_needs_two_episodes():
    with pytest.raises(ValueError, match="2 episodes"):
        auc(np.ones((3, 1)))


def test_bootstrap_of_two_values_spans_both():
    # resampled means of [0, 1] are 0, 0.5, 1 with probabilities 1/4, 1/2, 1/4,
    # so the 2.5% and 97.5% percentiles are exactly 0 and 1
    assert bootstrap_mean_ci(np.array([0.0, 1.0]), seed=3) == (0.0, 1.0)


def test_bootstrap_of_constant_values_is_degenerate():
    assert bootstrap_mean_ci(np.full(5, 7.0), seed=0) == (7.0, 7.0)
    assert bootstrap_mean_ci(np.array([2.5]), seed=0) == (2.5, 2.5)


def test_bootstrap_is_seeded_and_brackets_the_mean():
    values = np.random.default_rng(1).normal(100, 10, size=50)
    lo, hi = bootstrap_mean_ci(values, seed=11)
    assert (lo, hi) == bootstrap_mean_ci(values, seed=11)
    assert (lo, hi) != bootstrap_mean_ci(values, seed=12)
    assert lo < values.mean() < hi
    # close to the normal-theory interval 1.96 * s / sqrt(n)
    half = 1.96 * values.std(ddof=1) / math.sqrt(values.size)
    assert abs((hi - lo) / 2 - half) < 0.2 * half


def test_mean_curve_band_by_hand():
    mean, low, high = mean_curve_band(np.array([[0.0, 2.0], [2.0, 4.0]]))
    assert mean.tolist() == [1.0, 3.0]
    # s = sqrt(2), n = 2: half width = t(0.975, 1) * sqrt(2) / sqrt(2) = 12.7062...
    half = scipy.stats.t.ppf(0.975, 1)
    np.testing.assert_allclose(low, [1 - half, 3 - half])
    np.testing.assert_allclose(high, [1 + half, 3 + half])
    assert abs(half - 12.7062047) < 1e-6


def test_mean_curve_band_of_one_run_is_the_curve():
    mean, low, high = mean_curve_band(np.array([[1.0, 5.0]]))
    assert mean.tolist() == low.tolist() == high.tolist() == [1.0, 5.0]


def test_anova_by_hand():
    # means 2 and 5, grand mean 3.5: SSB = 2*3*1.5^2 = 13.5 on 1 df; SSW = 2 + 2 = 4 on 4 df; F = 13.5
    p = anova_p([np.array([1.0, 2.0, 3.0]), np.array([4.0, 5.0, 6.0])])
    assert p == pytest.approx(scipy.stats.f.sf(13.5, 1, 4), rel=1e-12)


def test_anova_undefined_cases_are_none():
    assert anova_p([np.full(3, 1.0), np.full(3, 2.0)]) is None  # no within-group spread
    assert anova_p([np.array([1.0]), np.array([2.0])]) is None  # one run each
    assert anova_p([np.array([1.0, 2.0])]) is None  # one group


def test_tukey_of_two_groups_is_the_pooled_t_test():
    # t = -3 / sqrt(1/3 + 1/3) on 4 df
    p = tukey_pairs({"q": np.array([1.0, 2.0, 3.0]), "clear": np.array([4.0, 5.0, 6.0])})
    assert list(p) == ["q vs clear"]
    t = -3 / math.sqrt(2 / 3)
    assert p["q vs clear"] == pytest.approx(2 * scipy.stats.t.sf(abs(t), 4), rel=1e-6)


def test_tukey_names_every_pair_in_order():
    rng = np.random.default_rng(0)
    p = tukey_pairs({n: rng.normal(size=5) for n in ["q", "clear", "ps-0.1"]})
    assert list(p) == ["q vs clear", "q vs ps-0.1", "clear vs ps-0.1"]
    assert all(0 <= v <= 1 for v in p.values())
    assert tukey_pairs({"a": np.ones(3), "b": np.ones(3)}) == {"a vs b": None}


def test_welch_by_hand():
    t = -3 / math.sqrt(1 / 3 + 1 / 3)  # equal variances: Welch df = 4
    assert welch_p(np.array([1.0, 2.0, 3.0]), np.array([4.0, 5.0, 6.0])) == pytest.approx(
        2 * scipy.stats.t.sf(abs(t), 4), rel=1e-9
    )
    assert welch_p(np.ones(3), np.ones(4)) == 1.0
    assert welch_p(np.ones(3), np.full(3, 2.0)) == 0.0
    assert welch_p(np.ones(1), np.ones(3)) is None


def _tiny_joint_values() -> np.ndarray:
    """(P=5, R=4, S=2) counts with repeated participant rows (0 = 3, 1 = 4) and classifier columns (0 = 2)."""
    a = np.array([[1, 0, 1, 2], [0, 3, 0, 1], [2, 2, 2, 0], [1, 0, 1, 2], [0, 3, 0, 1]], dtype=float)
    b = np.array([[2, 1, 2, 2], [1, 3, 1, 1], [2, 2, 2, 1], [2, 1, 2, 2], [1, 3, 1, 1]], dtype=float)
    return np.stack([a, b], axis=2)


def test_distinct_rows_numbers_rows_by_first_occurrence():
    first, which = distinct_rows(np.array([[1, 2], [3, 4], [1, 2], [5, 6], [3, 4]]))
    assert first.tolist() == [0, 1, 3]
    assert which.tolist() == [0, 1, 0, 2, 1]


def test_joint_bootstrap_sums_equal_the_plain_bootstrap_with_the_same_draws():
    values = _tiny_joint_values()
    sums = joint_bootstrap_sums(values, seed=3, n_resamples=50)
    participants, classifiers = joint_bootstrap_draws(5, 4, 50, seed=3)
    for b in range(50):
        plain = [sum(values[p, r, s] for p in participants[b] for r in classifiers[b]) for s in range(2)]
        assert sums[b].tolist() == plain


def test_joint_bootstrap_sums_equal_the_weight_matrix_form():
    """The form it replaced: pooled = sum over participants of (x @ classifier weights) * participant weights."""
    values = _tiny_joint_values()
    rng = np.random.default_rng(11)
    participants, classifiers = bootstrap_weights(5, 30, rng), bootstrap_weights(4, 30, rng)
    for s in range(2):
        weighted = ((values[..., s] @ classifiers) * participants).sum(axis=0)
        assert joint_bootstrap_sums(values, seed=11, n_resamples=30)[:, s].tolist() == weighted.tolist()


def test_joint_bootstrap_sums_are_seeded():
    values = _tiny_joint_values()
    assert np.array_equal(joint_bootstrap_sums(values, 5, 20), joint_bootstrap_sums(values, 5, 20))
    assert not np.array_equal(joint_bootstrap_sums(values, 5, 20), joint_bootstrap_sums(values, 6, 20))


def test_joint_bootstrap_sums_have_the_exact_distribution_of_a_small_case():
    """Two participants (1 and 0), one classifier: a resample's sum is 0, 1 or 2 with chances 1/4, 1/2, 1/4."""
    sums = joint_bootstrap_sums(np.array([[[1.0]], [[0.0]]]), seed=0, n_resamples=40_000)[:, 0]
    shares = np.bincount(sums.astype(int), minlength=3) / sums.size
    assert shares == pytest.approx([0.25, 0.5, 0.25], abs=0.01)


@pytest.mark.parametrize("sizes", [(40, 40, 40, 40), (30, 45, 12)])
def test_tukey_pairs_equals_scipys_tukey_hsd_exactly(sizes):
    # tukey_pairs evaluates scipy's studentized range on the unique pairs only; the numbers
    # must be scipy's own, equal and unequal group sizes alike
    rng = np.random.default_rng(3)
    groups = {f"g{i}": rng.normal(loc=0.3 * i, size=n) for i, n in enumerate(sizes)}
    expected = scipy.stats.tukey_hsd(*groups.values()).pvalue
    got = tukey_pairs(groups)
    names = list(groups)
    assert got == {f"{names[i]} vs {names[j]}": float(expected[i, j])
                   for i in range(len(names)) for j in range(i + 1, len(names))}


def test_tukey_pairs_asked_for_are_those_of_the_full_table():
    rng = np.random.default_rng(3)
    groups = {n: rng.normal(loc=i, size=6) for i, n in enumerate(["q", "ps", "a", "b"])}
    full = tukey_pairs(groups)
    some = tukey_pairs(groups, [("a", "q"), ("b", "ps"), ("q", "ps")])
    assert some == {"a vs q": full["q vs a"], "b vs ps": full["ps vs b"], "q vs ps": full["q vs ps"]}
    assert tukey_pairs({"a": np.ones(3), "b": np.ones(3)}, [("b", "a")]) == {"b vs a": None}

