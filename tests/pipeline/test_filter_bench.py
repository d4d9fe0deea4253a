"""The filter benchmark's replay, label dependence and teach counterfactual (pipeline.filter_bench, issue 23 §4)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.filter_bench.replay import (function_label_dependence, replay_label_dependence, replay_section,
                                          sign_changes, synthetic_rows)
from pipeline.filter_bench.teach import teach_png, teach_section
from pipeline.filters import FILTERS
from pipeline.pretrain import PretrainConfig, load_classifiers, pretrain, write_pretrained
from pipeline.replay.inputs import select_labels
from pipeline.study import load_study

STUDY = load_study()
TEACH_STUDY = load_study(Path(__file__).parents[2] / "pipeline" / "studies" / "paper-teach.toml")

probabilities = st.lists(st.floats(0.0, 1.0, allow_nan=False), min_size=3, max_size=3).filter(lambda p: sum(p) > 1e-9)
answers = st.integers(-5, 5).filter(lambda d: d != 0)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(probabilities, answers), min_size=1, max_size=20))
def test_label_dependence_is_exactly_0_for_clear_and_1_for_none(rows):
    """Section III's rule gives the output the prediction's sign whatever Δ: flipping every answer changes
    no sign under clear, and every sign under none (the output is Δ)."""
    probs = np.array([p for p, _ in rows]) / np.array([[sum(p)] for p, _ in rows])
    delta = np.array([d for _, d in rows], dtype=np.float64)
    assert not sign_changes("clear", delta, probs).any()
    assert sign_changes("none", delta, probs).all()


def test_label_dependence_on_the_documented_distribution_is_between_for_the_others():
    shares = function_label_dependence(draws=4000, seed=3)
    assert shares["clear"]["share"] == 0.0 and shares["clear"]["ci95"][0] == 0.0
    assert shares["none"]["share"] == 1.0 and shares["none"]["ci95"][1] == 1.0
    for name in ("clear-gated", "clear-bayes"):  # they weigh the answer against the classifier
        low, high = shares[name]["ci95"]
        assert 0.0 < low <= shares[name]["share"] <= high < 1.0, (name, shares[name])
    # rime flips an answer only where the classifier gives it a probability below 0.001, rare on this
    # distribution, and discards between: nearly every flip changes the sign (to 0)
    assert shares["rime"]["share"] > 0.99 and set(shares) == set(FILTERS)


@pytest.fixture(scope="module")
def gated_dir(tmp_path_factory):
    """Tiny classifiers pretrained under clear-gated (3 runs x 12 episodes)."""
    out = tmp_path_factory.mktemp("gated")
    config = PretrainConfig(runs=3, episodes=12, seed=4, ps_C=())
    import dataclasses

    config = dataclasses.replace(config, clear=dataclasses.replace(config.clear, filter="clear-gated"))
    write_pretrained(pretrain(STUDY, config), STUDY, out)
    return out


def test_the_replay_section_agrees_with_clear_study_replay_for_the_same_inputs(gated_dir, tmp_path, capsys):
    from app.cli import main
    from app.services.export import LABEL_FIELDS, rows_to_csv

    rows = synthetic_rows(STUDY, participants=4, seed=5)
    labels_csv = tmp_path / "labels.csv"
    labels_csv.write_text(rows_to_csv(rows, LABEL_FIELDS))
    loaded = load_classifiers(gated_dir)
    labels = select_labels(rows, STUDY)
    section = replay_section({"clear-gated": loaded.classifiers, "none": loaded.classifiers}, loaded.classifiers,
                             labels, STUDY, seed=2, n_resamples=200, crowd_resamples=0)
    for ground_truth in ("path",):
        out = tmp_path / ground_truth
        assert main(["replay", "--classifiers", str(gated_dir), "--labels", str(labels_csv), "--out", str(out),
                     "--ground-truth", ground_truth, "--seed", "2", "--bootstrap", "200", "--crowd-bootstrap", "0",
                     "--jobs", "1"]) == 0
        replayed = json.loads((out / "replay.json").read_text())
        assert replayed["config"]["filter"]["name"] == "clear-gated"  # the classifiers' own filter by default
        ours = section["ground_truths"][ground_truth]
        gated = ours["filters"]["clear-gated"]
        assert gated["accuracy_after"] == replayed["accuracy_after"]
        assert gated["accuracy_after_ci95"] == replayed["ci95"]["accuracy_after"]
        assert gated["discard_rate"] == replayed["rates"]["discard"]
        assert gated["discard_rate_ci95"] == replayed["ci95"]["discard"]
        for method in ("raw", "majority", "dawid_skene", "mace"):
            assert ours["baselines"][method]["accuracy"] == replayed["baselines"][method]["accuracy"], method
            assert ours["baselines"][method]["ci95"] == replayed["baselines"][method]["ci95"], method
        assert ours["baselines"]["glad"]["answers"] > 0
    capsys.readouterr()
    out = tmp_path / "none"
    assert main(["replay", "--classifiers", str(gated_dir), "--labels", str(labels_csv), "--out", str(out),
                 "--filter", "none", "--seed", "2", "--bootstrap", "200", "--crowd-bootstrap", "0", "--jobs", "1"]) == 0
    replayed = json.loads((out / "replay.json").read_text())
    assert section["ground_truths"]["manhattan"]["filters"]["none"]["accuracy_after"] == replayed["accuracy_after"]
    assert replayed["accuracy_after"] == pytest.approx(replayed["accuracy_before"])  # none keeps every label
    dependence = replay_label_dependence({"clear": loaded.classifiers, "none": loaded.classifiers}, labels, STUDY,
                                         n_resamples=200)
    assert dependence["clear"]["share"] == 0.0 and dependence["clear"]["ci95"] == [0.0, 0.0]
    assert dependence["none"]["share"] == 1.0 and dependence["none"]["instances"] == 4 * 12 * 3
    from pipeline.markdown import render_markdown

    md = render_markdown("filters_replay.md.j2", {"replay": section, "label_dependence": {
        "definition": "share", "distribution": "uniform", "replay": dependence,
        "function": function_label_dependence(tuple(dependence), draws=100)}})
    assert md.count("### Ground truth") == 3 and "| GLAD (crowd-kit) |" in md
    assert "| `clear` | 0.0% [0.0, 0.0] | 0.0%" in md and "## Teach" not in md


def test_reliability_section_before_and_after_calibration(gated_dir):
    from pipeline.filter_bench.replay import reliability_pngs, reliability_section

    section = reliability_section(load_classifiers(gated_dir).classifiers, STUDY,
                                  setup={"runs": 2, "episodes": 30, "grid": 6})
    t = section["temperature"]
    assert t > 0 and list(section["replay"]["reliability"]) == ["T = 1", f"T = {t:.3g}"]
    assert list(section["simulation"]["reliability"]) == list(section["replay"]["reliability"])
    from pipeline.pretrain import study_task

    task = study_task(STUDY)
    assert section["replay"]["reliability"]["T = 1"]["n"] == 3 * task.n_states * task.n_actions  # R x pairs
    assert all(png[:8] == b"\x89PNG\r\n\x1a\n" for png in reliability_pngs(section).values())


def test_teach_counterfactual_clear_is_not_told_the_inverted_answers_and_clear_gated_is():
    section = teach_section(TEACH_STUDY, filters=("clear", "clear-gated"), seeds=6, seed=1)
    assert section["rounds"] == list(range(1, 11)) and section["scenario"]["inverted_rounds"] == [7, 8, 9, 10]
    clear, gated = (section["filters"][n] for n in ("clear", "clear-gated"))
    for entry in (clear, gated):  # the same answers for six rounds on paired seeds: the same learner
        assert entry["honest"]["score"]["mean"][:6] == entry["newcomer"]["score"]["mean"][:6]
        assert entry["honest"]["told_accuracy"]["mean"][:6] == entry["newcomer"]["told_accuracy"]["mean"][:6]
    # under Section III's rule the learner is told the classifier's sign: the inverted answers change nothing
    assert clear["inverted_rounds"]["told_accuracy_difference"] == {"mean": 0.0, "ci95": [0.0, 0.0]}
    assert clear["inverted_rounds"]["score_difference"]["mean"] == 0.0 and clear["inverted_rounds"]["moved"] == 0.0
    # clear-gated keeps the teacher's sign unless the classifier is sure: it is told the inverted answers
    assert gated["inverted_rounds"]["told_accuracy_difference"]["ci95"][1] < 0
    assert teach_png(section)[:8] == b"\x89PNG\r\n\x1a\n"
    from pipeline.markdown import render_markdown

    md = render_markdown("filters_replay.md.j2", {"teach": section})
    assert "| `clear` |" in md and "| `clear-gated` |" in md and "rounds 7, 8, 9, 10 inverted" in md
