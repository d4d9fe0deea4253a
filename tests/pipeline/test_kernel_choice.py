"""The compiled kernel's Boltzmann choice skips the exp of negligible weights and is still exact.

pipeline.kernel.choose takes weights below e^SKIP_BELOW as 0 and redoes the choice with every
weight evaluated when u·total falls within its margin of a cumulative weight. These tests put u
exactly on, and a few ulps around, every cumulative weight of random log weights, where the
shortcut alone would pick another action, and hold the choice to the reference's."""

import numpy as np

from pipeline.kernel import SKIP_BELOW, choice_margin, choose, exact_choice
from pipeline.policy import sample_from_log_weights


def _log_weights(rng: np.random.Generator) -> np.ndarray:
    n = int(rng.integers(2, 12))
    log_w = -rng.exponential(float(rng.choice([0.5, 5.0, 30.0, 300.0])), size=n)
    log_w[rng.random(n) < 0.1] = -np.inf  # Policy Shaping can rule an action out
    log_w[rng.integers(n)] = 0.0  # the largest weight is exp(0) = 1
    return log_w


def _shortcut_alone(log_w: np.ndarray, u: float) -> int:
    """The choice from the sums with the skipped weights as 0, never redone."""
    cumulative = np.cumsum(np.where(log_w < SKIP_BELOW, 0.0, np.exp(log_w)))
    return int((cumulative[:-1] <= u * cumulative[-1]).sum())


def test_the_choice_equals_the_reference_on_and_around_every_cumulative_weight():
    rng = np.random.default_rng(23)
    checked = differs = 0
    for _ in range(3000):
        # the kernel passes the weights unshifted with their maximum ``top``, subtracted inside
        top = float(rng.choice([0.0, 3.5, -700.25]))
        shifted = _log_weights(rng) + top
        log_w = shifted - top  # what the reference is given: these bits, maximum exactly 0
        cumulative = np.cumsum(np.exp(log_w))
        margin = choice_margin(log_w.size)
        us = [float(rng.random())]
        for boundary in cumulative[:-1]:
            u = boundary / cumulative[-1]
            for _ in range(3):  # u a few ulps below and above the boundary's own
                u = np.nextafter(u, 0.0)
            for _ in range(7):
                if 0.0 <= u < 1.0:
                    us.append(float(u))
                u = np.nextafter(u, 1.0)
        for u in us:
            expected = int(sample_from_log_weights(log_w, u))
            assert choose(shifted, top, u, np.empty(log_w.size), margin) == expected, (log_w, u)
            assert exact_choice(shifted, top, u, np.empty(log_w.size)) == expected
            checked += 1
            differs += _shortcut_alone(log_w, u) != expected
    # The redo is what makes it exact: without it, hundreds of these choices would differ.
    assert checked > 30_000 and differs > 100


def test_a_nan_weight_is_decided_as_the_reference_decides_it():
    log_w = np.array([0.0, np.nan, -50.0])
    for u in (0.0, 0.3, 0.999):
        assert choose(log_w, 0.0, u, np.empty(3), choice_margin(3)) == int(sample_from_log_weights(log_w, u))


def test_the_margin_covers_the_skipped_weights_many_times_over():
    # A·e^SKIP_BELOW bounds what the skipped weights can move a cumulative weight by; the margin
    # must exceed twice that (a cumulative weight and u·total each move) with room for rounding.
    for n in (2, 9, 25):
        assert choice_margin(n) >= 4 * n * np.exp(SKIP_BELOW) > 2 * n * np.exp(SKIP_BELOW) + 4 * n * 2.0**-53
