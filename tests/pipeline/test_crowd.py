"""The synthetic crowd's noise model: its parameters, its expected and realised accuracy."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.crowd import RESPONSE_MAX_MS, RESPONSE_MIN_MS, crowd_model, draw_crowd, expected_accuracy, told_agreement
from pipeline.study import load_study

STUDY = load_study()


def test_a_perfect_distractor_labeller_is_right_on_8_of_12():
    assert told_agreement(STUDY) == pytest.approx(8 / 12)
    actions = STUDY.labelled_actions()
    assert sum(a.told_good == a.oracle_good for a in actions) == 8 and len(actions) == 12


def test_paper_accuracy_means_everyone_follows_the_instruction_with_some_mistakes():
    model = crowd_model(STUDY, 0.575)
    assert model.told_fraction == 1.0
    assert model.flip_probability == pytest.approx((2 / 3 - 0.575) / (1 / 3))
    assert model.flip_probability == pytest.approx(0.275)


@pytest.mark.parametrize("target", [1 / 3, 0.4, 0.5, 0.575, 2 / 3, 0.7, 0.9, 1.0])
def test_expected_accuracy_equals_the_target(target):
    model = crowd_model(STUDY, target)
    assert 0 <= model.told_fraction <= 1 and 0 <= model.flip_probability <= 1
    assert model.expected_accuracy() == pytest.approx(target, abs=1e-12)
    assert expected_accuracy(model.told_agreement, model.told_fraction, model.flip_probability) == pytest.approx(target)


def test_above_the_told_agreement_some_participants_label_toward_the_true_goal():
    model = crowd_model(STUDY, 0.9)
    assert model.flip_probability == 0.0 and model.told_fraction == pytest.approx((1 - 0.9) / (1 - 2 / 3))


@pytest.mark.parametrize("target", [0.575, 0.9])
def test_realised_accuracy_matches_in_expectation(target):
    n = 20_000
    crowd = draw_crowd(STUDY, n, target, seed=4)
    # a participant's mean accuracy lies in [0, 1]: its variance is at most 1/4
    assert abs(crowd.realised_accuracy() - target) < 4 * np.sqrt(0.25 / n)
    assert crowd.good.shape == (n, 12) and crowd.response_ms.shape == (n, 12)


def test_a_told_follower_without_mistakes_is_the_distractor_oracle():
    crowd = draw_crowd(STUDY, 50, 2 / 3, seed=1)
    told = np.array([a.told_good for a in STUDY.labelled_actions()])
    assert crowd.follows_told.all() and (crowd.good == told).all()
    assert crowd.realised_accuracy() == pytest.approx(8 / 12)


def test_seeded_and_response_times_bounded():
    a, b = draw_crowd(STUDY, 30, 0.575, seed=9), draw_crowd(STUDY, 30, 0.575, seed=9)
    assert (a.good == b.good).all() and (a.response_ms == b.response_ms).all()
    assert not (draw_crowd(STUDY, 30, 0.575, seed=10).good == a.good).all()
    assert a.response_ms.min() >= RESPONSE_MIN_MS and a.response_ms.max() <= RESPONSE_MAX_MS


def test_unreachable_accuracy_is_a_one_line_error():
    with pytest.raises(ValueError, match="below 0.3333"):
        crowd_model(STUDY, 0.2)
    with pytest.raises(ValueError, match="must be in \\[0, 1\\]"):
        crowd_model(STUDY, 1.5)
    with pytest.raises(ValueError, match="--participants"):
        draw_crowd(STUDY, 0, 0.5, seed=0)
