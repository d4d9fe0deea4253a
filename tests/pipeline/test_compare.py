"""pipeline.compare and pipeline.compare_crowd: the clips follow the task's dynamics, the Bradley-Terry fit
is the library's optimum, pairs are a function of their inputs, and the comparers do what B-Pref says."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize

from pipeline.compare import Clip, Comparison, features, fit_bradley_terry, plan_for, true_return
from pipeline.compare_crowd import (COMPARERS, BoltzmannComparer, EqualComparer, MistakeComparer, MyopicComparer,
                                    SkipComparer, beta_for_accuracy, clip_of_key, reward_scores, simulate_selection)
from pipeline.study import load_study

STUDY = load_study("pipeline/studies/paper-compare.toml")


@pytest.fixture(scope="module")
def plan():
    return plan_for(STUDY)


def test_the_pool_is_the_paths_windows_random_and_the_learner_s_clips(plan):
    sources = [c.source for c in plan.fixed]
    assert sources[:4] == ["path:goal-left", "path:goal-ahead", "path:distractor-right", "path:distractor-ahead"]
    assert sources.count("random") <= 6 and all(len(c.actions) == 3 for c in plan.fixed)
    goal_left = plan.fixed[0]
    assert goal_left.cells(plan.task) == [(0, 2), (0, 1), (1, 1), (2, 1)]  # the task's own dynamics
    assert true_return(plan.task, goal_left) == pytest.approx(-0.2 + 10.0)
    assert features(plan.task, goal_left).sum() == 3
    learner = plan.learner_clips([])
    assert len(learner) == 4 and all(c.source == "learner" and c.start == (0, 2) for c in learner)
    assert clip_of_key(goal_left.key).key == goal_left.key
    better, worse = plan.catch[0]
    assert (better.source, worse.source) == ("catch:catch-toward", "catch:catch-away")


def test_the_schedule_puts_practice_first_and_spreads_the_catch_pairs(plan):
    roles = [plan.role(i) for i in range(plan.trials)]
    assert roles[0] == "practice" and roles.count("catch") == 1 and roles.count("main") == 12
    assert roles.index("catch") not in (1, plan.trials - 1)


def test_the_bradley_terry_fit_is_the_optimum_of_its_likelihood():
    rng = np.random.default_rng(0)
    d = rng.integers(-2, 3, size=(60, 7)).astype(float)
    y = rng.choice([0.0, 0.5, 1.0], size=60)
    weights = rng.integers(0, 3, size=60).astype(float)

    def loss(w):
        z = d @ w
        return weights @ (y * np.logaddexp(0, -z) + (1 - y) * np.logaddexp(0, z)) + 0.5 * 0.7 * w @ w

    ours = fit_bradley_terry(d, y, weights, 0.7)
    library = scipy.optimize.minimize(loss, np.zeros(7), method="BFGS", options={"gtol": 1e-10}).x
    assert np.allclose(ours, library, atol=1e-5)
    assert not fit_bradley_terry(np.zeros((0, 7)), np.zeros(0), np.zeros(0), 1.0).any()


def test_a_pair_is_a_function_of_its_inputs_and_active_picks_the_most_disputed(plan):
    a, b, c = plan.fixed[:3]
    answers = [Comparison(a, b, "left"), Comparison(b, c, "right"), Comparison(a, c, "equal")] * 4
    first = plan.choose(7, 3, answers)
    assert plan.choose(7, 3, answers) == first and plan_for(STUDY).choose(7, 3, answers) == first
    models = plan.ensemble(answers)
    assert models.shape == (5, 36) and len({m.tobytes() for m in models}) > 1  # bootstrap resamples differ
    from pipeline.compare import preference

    pool = plan.pool(answers)
    spread = {frozenset((x.key, y.key)): preference(models, features(plan.task, x)[None], features(plan.task, y)[None])
              .var() for i, x in enumerate(pool) for y in pool[i + 1:]}
    assert spread[frozenset((first.left.key, first.right.key))] == pytest.approx(max(spread.values()))
    shown = [(first.left.key, first.right.key)]
    assert {first.left.key, first.right.key} != {plan.choose(7, 3, answers, shown).left.key,
                                                  plan.choose(7, 3, answers, shown).right.key}


def test_the_comparers_follow_b_pref(plan):
    task = plan.task
    to_goal, away = Clip("t", (0, 2), (5, 3, 3)), Clip("t", (0, 2), (1, 1, 1))
    rng = np.random.default_rng(0)
    assert set(COMPARERS) == {"boltzmann", "myopic", "skip", "equal", "mistake"}
    assert MistakeComparer(task, 0.0).choose(to_goal, away, rng) == "left"
    flips = [MistakeComparer(task, 0.3).choose(to_goal, away, rng) for _ in range(2000)]
    assert flips.count("right") / 2000 == pytest.approx(0.3, abs=0.04)
    assert SkipComparer(task, threshold=0.0).choose(away, Clip("t", (0, 2), (7, 7, 7)), rng) == "cant_tell"
    assert EqualComparer(task, 0.5).choose(away, Clip("t", (0, 2), (0, 0, 0)), rng) == "equal"
    early, late = Clip("t", (1, 1), (3, 1, 1)), Clip("t", (0, 1), (3, 0, 3))  # the goal entered first / last
    assert true_return(task, early) > true_return(task, late)
    assert MyopicComparer(task, 0.5).choose(early, late, rng) == "right"  # the later goal weighs more
    beta = beta_for_accuracy(task, [(a, b) for i, a in enumerate(plan.fixed) for b in plan.fixed[i + 1:]], 0.8)
    choices = [BoltzmannComparer(task, beta).choose(to_goal, away, rng) for _ in range(200)]
    assert 0 < beta and choices.count("left") > 150


def test_a_simulated_crowd_recovers_the_goal(plan):
    answers = simulate_selection(plan, lambda task: BoltzmannComparer(task, 3.0), 80, seed=0)
    assert len(answers) == 80 and answers == simulate_selection(plan, lambda task: BoltzmannComparer(task, 3.0), 80, 0)
    scores = reward_scores(plan, answers)
    assert scores["goal_best"] and scores["pair_accuracy"] > 0.8


def test_the_report_of_seeded_crowds_ranks_the_clips_and_its_reward_teaches(plan):
    """compare-report on 160 answers of 20 comparers at 80 % accuracy, crowds of seeds 0-5 (the e2e test's size).

    At this size the ranking is noisy and a learned reward can still mislead a 60-episode learner although
    the goal is its best cell (seed 5: AUC -13 against 47.8 with no reward), so the claim is over the seeds.
    """
    from pipeline.compare_crowd import boltzmann_crowd
    from pipeline.compare_report import compare_report

    beta = boltzmann_crowd(plan, 1, 0.8, 0)[0].beta
    rhos, taught = [], 0
    for seed in range(6):
        answers = simulate_selection(plan, lambda task: BoltzmannComparer(task, beta), 160, seed=seed)
        trials = [{"role": "main", "choice": a.choice, "answer_id": i, "left": a.left.to_dict(),
                   "right": a.right.to_dict(), "pseudonym": f"p{i % 20}", "expected": None}
                  for i, a in enumerate(answers)]
        report, _ = compare_report(plan, trials, steps=STUDY.steps_per_episode, episodes=60, runs=4, bootstrap=40)
        assert report["reward"]["goal_above_every_other_cell"] and report["summary"]["comparisons"] == 160
        rhos.append(report["ranking"]["spearman_bt_true"])
        learning = report["learning"]["conditions"]
        taught += learning["learned reward"]["auc_mean"] > learning["no reward"]["auc_mean"]
    assert min(rhos) > 0 and np.mean(rhos) > 0.4 and taught >= 5
