import numpy as np
import pytest
from scipy.special import logit

from pipeline.policy import (boltzmann_probs, feedback_log_weights, policy_shaping_probs,
                             sample_from_log_weights)

RNG = np.random.default_rng(7)
Q = RNG.normal(size=(5, 9))
DELTA = RNG.integers(-4, 5, size=(5, 9)).astype(float)


def naive_policy_shaping(q, tau, delta, c):
    pq = np.exp(q / tau) / np.exp(q / tau).sum(axis=-1, keepdims=True)
    pc = c ** delta / (c ** delta + (1 - c) ** delta)
    return pq * pc / (pq * pc).sum(axis=-1, keepdims=True)


def test_boltzmann_matches_the_formula():
    expected = np.exp(Q / 0.9) / np.exp(Q / 0.9).sum(axis=1, keepdims=True)
    np.testing.assert_allclose(boltzmann_probs(Q, 0.9), expected, rtol=1e-12)


def test_boltzmann_is_stable_for_huge_q_over_tau():
    probs = boltzmann_probs(np.array([[1e6, 1e6 - 1, -1e6] + [0.0] * 6]), 1e-300)
    assert np.all(np.isfinite(probs))
    np.testing.assert_array_equal(probs[0, :3], [1.0, 0.0, 0.0])
    probs = boltzmann_probs(Q * 1e300, 1e-10)
    assert np.all(np.isfinite(probs)) and np.allclose(probs.sum(axis=1), 1.0)


def test_per_row_temperatures():
    tau = np.array([0.1, 0.5, 1.0, 2.0, 9.0])
    np.testing.assert_allclose(boltzmann_probs(Q, tau), [boltzmann_probs(Q[i], tau[i]) for i in range(5)],
                               rtol=1e-15)


@pytest.mark.parametrize("c", [0.1, 0.25, 0.75, 0.9, 0.596])
def test_policy_shaping_matches_the_formula(c):
    np.testing.assert_allclose(policy_shaping_probs(Q, 0.9, DELTA, c),
                               naive_policy_shaping(Q, 0.9, DELTA, c), rtol=1e-10)


def test_c_one_half_is_exactly_boltzmann():
    for scale in (1.0, 1e3, 1e9):
        np.testing.assert_array_equal(policy_shaping_probs(Q, 0.9, DELTA * scale, 0.5),
                                      boltzmann_probs(Q, 0.9))


def test_huge_delta_is_stable():
    delta = np.array([[5000.0, -5000.0, 3000.0, 0.0, -1.0, 1.0, 2500.0, -2500.0, 4000.0]])
    probs = policy_shaping_probs(Q[:1], 0.9, delta, 0.75)
    assert np.all(np.isfinite(probs))
    assert probs[0, 1] == 0 and probs[0, 7] == 0 and np.all(probs[0, [0, 2, 3, 5, 6, 8]] > 0)
    np.testing.assert_allclose(probs.sum(), 1.0)


def test_c_zero_and_one():
    delta = np.array([[1.0, -1.0, 0.0, 2.0, -3.0, 0.0, 0.0, 0.0, 0.0]])
    full_trust = policy_shaping_probs(Q[:1], 0.9, delta, 1.0)
    no_trust = policy_shaping_probs(Q[:1], 0.9, delta, 0.0)
    assert np.all(np.isfinite(full_trust)) and np.all(np.isfinite(no_trust))
    # C = 1: Pr_c is 1 for Δ > 0, 1/2 for Δ = 0, 0 for Δ < 0 (and the reverse for C = 0).
    np.testing.assert_allclose(full_trust[0], naive_policy_shaping(Q[:1], 0.9, delta, 1.0 - 1e-15)[0],
                               atol=1e-12)
    assert full_trust[0, 1] == 0 and full_trust[0, 4] == 0
    assert no_trust[0, 0] == 0 and no_trust[0, 3] == 0 and no_trust[0, 1] > 0


def test_everything_ruled_out_falls_back_to_boltzmann():
    delta = -np.ones((5, 9))
    np.testing.assert_array_equal(policy_shaping_probs(Q, 0.9, delta, 1.0), boltzmann_probs(Q, 0.9))
    np.testing.assert_array_equal(feedback_log_weights(-delta, logit(0.0)), np.zeros((5, 9)))


def test_c_outside_the_unit_interval_is_refused():
    with pytest.raises(ValueError, match="C must be in"):
        policy_shaping_probs(Q, 0.9, DELTA, 1.2)


def test_inverse_cdf_sampling():
    log_w = np.array([[-np.inf, np.log(0.25), -np.inf, np.log(0.75)]]).repeat(4, axis=0)
    u = np.array([0.0, 0.2499, 0.25, np.nextafter(1.0, 0.0)])
    assert sample_from_log_weights(log_w, u).tolist() == [1, 1, 3, 3]


def test_weight_zero_actions_are_never_sampled_even_at_u_near_one():
    last_u = np.nextafter(1.0, 0.0)
    rng = np.random.default_rng(4)
    for _ in range(200):
        log_w = rng.normal(scale=3.0, size=9)
        log_w[(rng.random(9) < 0.5) & (np.arange(9) != rng.integers(9))] = -np.inf
        log_w -= log_w.max()
        chosen = sample_from_log_weights(np.stack([log_w, log_w]), np.array([last_u, 0.0]))
        assert np.all(np.isfinite(log_w[chosen]))
        assert chosen[0] == np.flatnonzero(np.isfinite(log_w))[-1]


def test_sampling_frequencies_follow_the_probabilities():
    probs = policy_shaping_probs(Q[0], 0.5, DELTA[0], 0.8)
    u = np.random.default_rng(3).random(200_000)
    counts = np.bincount(sample_from_log_weights(np.broadcast_to(np.log(probs), (u.size, 9)), u),
                         minlength=9)
    np.testing.assert_allclose(counts / u.size, probs, atol=0.005)
