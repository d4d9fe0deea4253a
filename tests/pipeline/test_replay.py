"""Replay: hand-computed decisions and accuracy figures, label validation, the bootstrap."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.clear import ADD, DISCARD, INVERT, KEEP, encode_features
from pipeline.nb import BatchedMultinomialNB
from pipeline.replay import (
    classifier_bootstrap_ci,
    read_label_file,
    replay_decisions,
    replay_report,
    select_labels,
)
from pipeline.stats import bootstrap_mean_ci
from pipeline.study import load_study

STUDY = load_study()
ACTIONS = STUDY.labelled_actions()


def tiny_classifiers() -> BatchedMultinomialNB:
    """Four models over the "raw" features (x, y, action), counts chosen by hand, alpha = 1.

    For the sample x = 1, y = 0, action 0, i.e. X = [1, 0, 0], P(k | X) ∝ prior_k · θ_k0 with
    θ_k0 = (feature_count[k, 0] + 1) / (Σ_f feature_count[k, f] + 3):
      model 0: prior (1/4, 1/4, 1/2), θ_·0 = (1/4, 1/4, 3/5) -> (1/16, 1/16, 3/10) / 0.425: rise
      model 1: prior (1/2, 0, 1/2), θ_·0 = (1/2, 1/3, 1/2) -> fall and rise tie at 1/2: fall
      model 2: prior (1/4, 1/2, 1/4), θ_·0 = (1/4, 1/2, 1/4) -> stagnate 2/3
      model 3: prior (0, 1/2, 1/2), θ_·0 = (1/3, 1/2, 1/2) -> stagnate and rise tie: stagnate
    """
    class_count = np.array([[1, 1, 2], [1, 0, 1], [1, 2, 1], [0, 1, 1]], dtype=float)
    feature_count = np.array(
        [
            [[0, 1, 0], [0, 0, 1], [2, 0, 0]],
            [[1, 0, 0], [0, 0, 0], [1, 0, 0]],
            [[0, 1, 0], [1, 0, 0], [0, 0, 1]],
            [[0, 0, 0], [1, 0, 0], [1, 0, 0]],
        ],
        dtype=float,
    )
    return BatchedMultinomialNB.from_counts(class_count, feature_count, alpha=1.0)


def test_tiny_classifier_probabilities_match_the_hand_computation():
    probs = tiny_classifiers().predict_proba(np.array([[1.0, 0.0, 0.0]]))[:, 0, :]
    np.testing.assert_allclose(probs[0], np.array([1 / 16, 1 / 16, 3 / 10]) / 0.425, rtol=1e-12)
    np.testing.assert_allclose(probs[1], [0.5, 0.0, 0.5], rtol=1e-12)
    np.testing.assert_allclose(probs[2], [1 / 6, 2 / 3, 1 / 6], rtol=1e-12)
    np.testing.assert_allclose(probs[3], [0.0, 0.5, 0.5], rtol=1e-12)


def test_decisions_for_good_bad_and_not_sure_including_ties():
    states = np.array([[1, 0]] * 3)
    actions = np.zeros(3, dtype=int)
    deltas = np.array([1, -1, 0])
    codes, feedback = replay_decisions(tiny_classifiers(), states, actions, deltas, grid=2, features="raw")
    assert codes.tolist() == [
        [KEEP, INVERT, ADD],  # rise
        [INVERT, KEEP, ADD],  # fall (fall/rise tie -> the lower index, fall)
        [DISCARD, DISCARD, DISCARD],  # stagnate
        [DISCARD, DISCARD, DISCARD],  # stagnate/rise tie -> stagnate
    ]
    p_rise = (3 / 10) / 0.425
    np.testing.assert_allclose(feedback[0], [1, 1, p_rise / 2], rtol=1e-12)
    np.testing.assert_allclose(feedback[1], [-1, -1, -0.25], rtol=1e-12)
    np.testing.assert_allclose(feedback[2:], 0.0)


def test_an_untrained_classifier_discards_everything():
    untrained = BatchedMultinomialNB.from_counts(np.zeros((1, 3)), np.zeros((1, 3, 3)))
    codes, feedback = replay_decisions(untrained, np.array([[1, 0]] * 3), np.zeros(3, int), np.array([1, -1, 0]), 2, "raw")
    assert codes.tolist() == [[DISCARD] * 3] and feedback.tolist() == [[0.0] * 3]


class ByActionClassifiers:
    """Stand-in classifiers whose prediction is chosen per (state, action) of the paper's study.

    ``predictions[r]`` maps (state, action) to 0 fall, 1 stagnate or 2 rise; the
    predicted class gets probability 0.9, the others 0.05.
    """

    def __init__(self, predictions: list[dict]):
        self.predictions = predictions

    def predict_proba(self, X):
        grid = STUDY.grid_size
        xs, ys, acts = X[:, :grid].argmax(1), X[:, grid : 2 * grid].argmax(1), X[:, 2 * grid :].argmax(1)
        out = np.full((len(self.predictions), len(X), 3), 0.05)
        for r, table in enumerate(self.predictions):
            for i, key in enumerate(zip(xs.tolist(), ys.tolist(), acts.tolist())):
                out[r, i, table[((key[0], key[1]), key[2])]] = 0.9
        return out


def export_rows(participant: str, goods: list[bool], **overrides) -> list[dict]:
    """Label-export rows (contract B) of one participant labelling every action."""
    rows = []
    for la, good in zip(ACTIONS, goods):
        row = {
            "participant": participant, "platform": "mturk", "status": "completed", "synthetic": False,
            "debug": False, "clip": la.clip, "path": la.path, "step": la.step, "state_x": la.state[0],
            "state_y": la.state[1], "action": la.action, "action_name": la.action_name,
            "label": "good" if good else "bad", "response_ms": 1000, "created_at": "", "updated_at": "",
            "revision": 1, "clip_order": "0-1-2-3", "clip_position": la.clip, "oracle_good": la.oracle_good,
        }  # fmt: skip
        row.update(overrides)
        rows.append(row)
    return rows


def fixed_dataset():
    """A follows the blue distractor perfectly (8/12 right), B says good to everything (10/12).

    Classifier 0 predicts the true oracle (rise where the move is good, fall where bad);
    classifier 1 predicts stagnate from the start cell (0, 2) and rise elsewhere.
    """
    rows = export_rows("A", [la.told_good for la in ACTIONS]) + export_rows("B", [True] * 12)
    oracle = {(la.state, la.action): 2 if la.oracle_good else 0 for la in ACTIONS}
    second = {(la.state, la.action): 1 if la.state == (0, 2) else 2 for la in ACTIONS}
    return rows, ByActionClassifiers([oracle, second])


def test_accuracy_figures_on_a_small_fixed_dataset():
    rows, classifiers = fixed_dataset()
    labels = select_labels(rows, STUDY)
    report = replay_report(classifiers, labels, STUDY, STUDY.grid_size, "onehot", seed=1, n_resamples=200)
    # Classifier 0 keeps agreeing labels and inverts the rest: 24 correct of 24 (A: 8 keep 4 invert; B: 10, 2).
    # Classifier 1 discards the 4 start-cell labels of each participant and passes 8 as "good":
    # 7 of 8 right (only (2,2) N is bad); A keeps 7 and inverts its one "bad", (2,2) S; B keeps 8.
    assert report["instances"] == 48
    assert report["counts"] == {"keep": 33, "invert": 7, "discard": 8, "add": 0}
    assert report["rates"]["discard"] == pytest.approx(8 / 48)
    assert report["rates"]["kept_or_inverted"] == pytest.approx(40 / 48)
    assert report["accuracy_before"] == pytest.approx(18 / 24)
    assert report["accuracy_after"] == pytest.approx(38 / 40)
    assert report["accuracy_added"] is None
    # Per-classifier accuracies 1 and 7/8: numpy's linear 2.5 and 97.5 percentiles of the two.
    low, high = report["classifier_range95"]["accuracy_after"]
    assert low == pytest.approx(0.875 + 0.025 * 0.125) and high == pytest.approx(0.875 + 0.975 * 0.125)

    a, b = report["per_participant"]
    assert (a["participant"], a["accuracy_before"], a["accuracy_after"]) == ("A", pytest.approx(8 / 12), pytest.approx(19 / 20))
    assert a["counts"] == {"keep": 15, "invert": 5, "discard": 4, "add": 0}
    assert (b["accuracy_before"], b["accuracy_after"]) == (pytest.approx(10 / 12), pytest.approx(19 / 20))
    assert b["counts"] == {"keep": 18, "invert": 2, "discard": 4, "add": 0}

    last = report["per_action"][-1]  # clip 3 step 2: (2,2) N toward the distractor, oracle bad
    assert (last["state"], last["action_name"], last["oracle_good"]) == ([2, 2], "N", False)
    assert last["accuracy_before"] == 0.0 and last["accuracy_after"] == pytest.approx(2 / 4)
    start = next(c for c in report["per_cell"] if c["cell"] == [0, 2])
    assert start["labels"] == 8 and start["accuracy_before"] == pytest.approx(5 / 8)
    assert start["accuracy_after"] == 1.0 and start["counts"]["discard"] == 8
    assert report["exclusions"]["participants_included"] == 2


def test_not_sure_is_added_by_rise_or_fall_and_discarded_by_stagnate():
    rows, classifiers = fixed_dataset()
    rows = [dict(r, label="not_sure") for r in rows[:12]]
    report = replay_report(classifiers, select_labels(rows, STUDY), STUDY, STUDY.grid_size, "onehot", n_resamples=50)
    # classifier 0: 12 ADD (sign = oracle, all right); classifier 1: 4 DISCARD at (0, 2), 8 ADD "good" (7 right)
    assert report["counts"] == {"keep": 0, "invert": 0, "discard": 4, "add": 20}
    assert report["accuracy_before"] is None and report["accuracy_after"] is None
    assert report["accuracy_added"] == pytest.approx(19 / 20)


def test_exclusion_rules_debug_incomplete_and_synthetic():
    rows = (
        export_rows("A", [True] * 12)
        + export_rows("D", [True] * 12, platform="debug", debug=True)
        + export_rows("I", [True] * 12, status="started")[:5]
        + export_rows("S", [False] * 12, platform="synthetic", synthetic="true")
    )
    labels = select_labels(rows, STUDY)
    assert labels.participants == ("A", "S") and labels.synthetic == (False, True)
    assert labels.exclusions["participants_excluded"] == {"debug": 1, "incomplete": 1, "synthetic": 0}
    assert labels.exclusions["synthetic_included"] == 1
    assert any("debug" in rule and "excluded" in rule for rule in labels.exclusions["rules"])
    everyone = select_labels(rows, STUDY, include_debug=True, include_incomplete=True, exclude_synthetic=True)
    assert everyone.participants == ("A", "D", "I")
    assert everyone.delta.size == 12 + 12 + 5


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"label": "maybe"}, "label must be good, bad or not_sure"),
        ({"clip": 7}, "not a labelled action"),
        ({"state_x": 5}, "labels from another study"),
        ({"oracle_good": "false"}, "labels from another study"),
        ({"step": "x"}, "column 'step' must be an integer"),
    ],
)
def test_bad_rows_are_one_line_errors(change, message):
    rows = export_rows("A", [True] * 12)
    rows[0] = dict(rows[0], **change)
    with pytest.raises(ValueError, match=message) as err:
        select_labels(rows, STUDY, source="f.csv")
    assert "\n" not in str(err.value) and "f.csv row 1" in str(err.value)


def test_missing_column_and_duplicate_label():
    rows = [{k: v for k, v in r.items() if k != "oracle_good"} for r in export_rows("A", [True] * 12)]
    with pytest.raises(ValueError, match="missing column\\(s\\) oracle_good"):
        select_labels(rows, STUDY)
    rows = export_rows("A", [True] * 12)
    with pytest.raises(ValueError, match="labels clip 0 step 0 twice"):
        select_labels(rows + rows[:1], STUDY)


def test_csv_and_jsonl_files_read_the_same(tmp_path):
    from app.export import LABEL_FIELDS, rows_to_csv, rows_to_jsonl

    rows = export_rows("A", [la.told_good for la in ACTIONS])
    (tmp_path / "labels.csv").write_text(rows_to_csv(rows, LABEL_FIELDS))
    (tmp_path / "labels.jsonl").write_text(rows_to_jsonl(rows))
    (tmp_path / "noext").write_text(rows_to_jsonl(rows))
    sets = [select_labels(read_label_file(tmp_path / name)[0], STUDY) for name in ("labels.csv", "labels.jsonl", "noext")]
    for s in sets[1:]:
        assert s.participants == sets[0].participants
        np.testing.assert_array_equal(s.delta, sets[0].delta)
        np.testing.assert_array_equal(s.action_index, sets[0].action_index)
    with pytest.raises(ValueError, match="line 2 is not JSON"):
        (tmp_path / "bad.jsonl").write_text('{"a": 1}\n{oops\n')
        read_label_file(tmp_path / "bad.jsonl")
    with pytest.raises(ValueError, match="labels file not found"):
        read_label_file(tmp_path / "missing.csv")


def test_classifier_bootstrap_agrees_with_scipy_bootstrap_of_the_mean():
    """With equal instances per classifier a pooled rate is the mean of per-classifier rates."""
    rng = np.random.default_rng(0)
    R = 60
    keep = rng.integers(0, 13, size=R)
    after = np.zeros((1, R, 6), dtype=np.int64)
    after[0, :, 0] = keep
    after[0, :, 3] = 12 - keep
    low, high = classifier_bootstrap_ci(after, seed=3, n_resamples=4000)
    ref_low, ref_high = bootstrap_mean_ci(keep / 12, seed=3)
    assert low[0, 0] == pytest.approx(ref_low, abs=0.01) and high[0, 0] == pytest.approx(ref_high, abs=0.01)
    assert low[0, 0] < (keep / 12).mean() < high[0, 0]
    assert math.isnan(low[0, 6])  # accuracy_added is undefined: nothing was added


def test_encoding_of_the_study_actions_is_what_the_engine_trains_on():
    """Replay's features for a labelled action are the engine's encode_features of its state and action."""
    la = ACTIONS[0]
    X = encode_features(np.array([la.state]), np.array([la.action]), STUDY.grid_size, "onehot")
    assert X.shape == (1, 2 * STUDY.grid_size + 9) and X.sum() == 3


def test_ground_truth_table_says_8_of_12_for_the_paper():
    from pipeline.replay import ground_truth_markdown

    table = ground_truth_markdown(STUDY)
    assert "right on 8 of 12" in table
    assert table.count("**no**") == 4 and table.count("\n| ") == 12  # the 12 action rows
