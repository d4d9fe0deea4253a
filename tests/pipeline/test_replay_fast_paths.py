"""The replay's vectorised helpers equal the plain forms they replaced (pipeline.stats)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.stats import bootstrap_weights


def plain_bootstrap_weights(n: int, n_resamples: int, rng: np.random.Generator) -> np.ndarray:
    draws = rng.integers(0, n, size=(n_resamples, n))
    weights = np.zeros((n, n_resamples))
    np.add.at(weights, (draws, np.arange(n_resamples)[:, None]), 1.0)
    return weights


@given(st.integers(1, 40), st.integers(1, 30), st.integers(0, 2**32 - 1))
@settings(max_examples=40, deadline=None)
def test_bootstrap_weights_equal_the_add_at_form(n, n_resamples, seed):
    fast = bootstrap_weights(n, n_resamples, np.random.default_rng(seed))
    assert np.array_equal(fast, plain_bootstrap_weights(n, n_resamples, np.random.default_rng(seed)))
    assert (fast.sum(axis=0) == n).all()
