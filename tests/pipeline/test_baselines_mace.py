"""MACE in the replay's baselines: crowd-kit's model with a log-space E-step (pipeline.baselines.log_space_mace)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pipeline.baselines import (
    MACE_RESTARTS,
    crowd_kit_answers,
    crowd_kit_baseline,
    log_space_mace,
    majority_answers,
    vote_table,
)


def spammer_crowd(n_workers: int, n_tasks: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Votes ``(W, T)`` (+1 good, -1 bad) of a crowd with known truth ``(T,)`` bool, and who spams ``(W,)`` bool.

    Half the workers are spammers who answer "good" with probability 0.8 whatever the
    task; the others answer the truth and flip it with probability 0.2. A task whose
    truth is "bad" then gets 0.5 * 0.8 + 0.5 * 0.2 = 50% "good" answers, so the
    majority vote is a coin toss on it, while MACE can learn who spams.
    """
    rng = np.random.default_rng(seed)
    truth = rng.random(n_tasks) < 0.5
    spammer = rng.random(n_workers) < 0.5
    good = np.where(spammer[:, None], rng.random((n_workers, n_tasks)) < 0.8,
                    truth[None, :] ^ (rng.random((n_workers, n_tasks)) < 0.2))
    return np.where(good, 1, -1), truth, spammer


def tidy(votes: np.ndarray, workers: list[str]) -> pd.DataFrame:
    """crowd-kit's table ``task, worker, label`` of ``votes`` ``(W, T)``, worker-major."""
    w, t = np.nonzero(votes)
    return pd.DataFrame({"task": [f"t{j:03d}" for j in t], "worker": [workers[i] for i in w],
                         "label": np.where(votes[w, t] > 0, "good", "bad")})


def test_log_space_mace_equals_crowd_kits_mace_where_crowd_kits_is_sound():
    """Few workers, workers and labels first seen in sorted order: the same fit to rounding."""
    from crowdkit.aggregation import MACE

    votes, _, _ = spammer_crowd(8, 12, seed=3)
    votes[0, 0] = -1  # "bad" first: crowd-kit's label order is then its sorted order
    table = tidy(votes, [f"w{i}" for i in range(8)])
    theirs = MACE(n_restarts=1, random_state=5).fit(table)
    ours = log_space_mace()(n_restarts=1, random_state=5).fit(table)
    np.testing.assert_allclose(ours.probas_.to_numpy(), theirs.probas_.loc[ours.probas_.index].to_numpy(), atol=1e-12)
    np.testing.assert_allclose(ours.thetas_, theirs.thetas_, atol=1e-12)
    np.testing.assert_allclose(ours.spamming_, theirs.spamming_, atol=1e-12)
    assert ours.labels_.to_dict() == theirs.labels_.to_dict()


def test_crowd_kits_restarts_all_start_alike_so_one_restart_is_its_default():
    """MACE_RESTARTS = 1 gives what crowd-kit's default of 10 gives (each restart reseeds with random_state)."""
    from crowdkit.aggregation import MACE

    votes, _, _ = spammer_crowd(8, 12, seed=4)
    table = tidy(votes, [f"w{i}" for i in range(8)])
    ten = MACE(random_state=2).fit(table)
    assert ten.n_restarts == 10 and MACE_RESTARTS == 1
    one = MACE(n_restarts=MACE_RESTARTS, random_state=2).fit(table)
    np.testing.assert_array_equal(one.probas_.to_numpy(), ten.probas_.to_numpy())


def test_mace_recovers_the_truth_of_a_large_spammer_crowd_where_crowd_kits_underflows():
    from crowdkit.aggregation import MACE

    votes, truth, spammers = spammer_crowd(2000, 30, seed=0)
    workers = [f"w{i:04d}" for i in range(2000)]
    # crowd-kit's own MACE multiplies 2,000 probabilities per task: 0/0 and a failed fit
    with np.errstate(all="ignore"), pytest.raises(ValueError, match="NA"):
        MACE(n_restarts=1).fit(tidy(votes, workers))
    tasks = [f"t{j:03d}" for j in range(30)]
    answers = crowd_kit_answers("mace", votes, tasks, workers, seed=0)
    assert ((answers > 0) == truth).all()  # every task right
    majority = majority_answers(votes)
    assert ((majority > 0) == truth).mean() < 0.8  # while the majority is fooled by the spammers
    # P(spamming): near 1 for the spammers; near 0.4 for the others, whose 20% flips MACE
    # reads as spamming 40% of the time with a uniform strategy
    model = log_space_mace()(n_restarts=1, random_state=0).fit(tidy(votes, workers))
    assert model.spamming_[spammers, 0].mean() > 0.8
    assert 0.25 < model.spamming_[~spammers, 0].mean() < 0.55


def test_mace_does_not_depend_on_how_workers_are_named():
    """Names that sort in the opposite order to their first appearance give the same fit."""
    votes, _, _ = spammer_crowd(9, 12, seed=6)
    tasks = [f"t{j:03d}" for j in range(12)]
    forward = log_space_mace()(n_restarts=1).fit(tidy(votes, [f"w{i}" for i in range(9)]))
    backward = log_space_mace()(n_restarts=1).fit(tidy(votes, [f"w{9 - i}" for i in range(9)]))
    np.testing.assert_array_equal(forward.probas_.to_numpy(), backward.probas_.to_numpy())
    assert len(tasks) == forward.probas_.shape[0]


def test_crowd_kit_bootstrap_does_not_depend_on_jobs():
    votes, truth, _ = spammer_crowd(10, 12, seed=7)
    tasks = [f"t{j:03d}" for j in range(12)]
    workers = [f"p{i}" for i in range(10)]
    for method in ("dawid_skene", "mace"):
        one = crowd_kit_baseline(method, votes, truth, tasks, workers, seed=1, n_resamples=6, jobs=1)
        two = crowd_kit_baseline(method, votes, truth, tasks, workers, seed=1, n_resamples=6, jobs=2)
        assert one == two and one["ci95"][0] is not None and one["resamples"] == 6


def test_vote_table_feeds_the_same_votes():
    votes, _, _ = spammer_crowd(3, 4, seed=8)
    p, a = np.nonzero(votes)
    np.testing.assert_array_equal(vote_table(p, a, votes[p, a], 3, 4), votes)
