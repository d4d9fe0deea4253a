"""The filter benchmark's replay: every filter on the same labels, beside the crowd-truth baselines,
and how far each filter's output depends on the labels at all.

**Input.** By default the paper-sized synthetic replay of docs/science/replay.md ("Our figures
beside the paper's"): 10 synthetic participants of :mod:`pipeline.crowd` (accuracy 0.575 under
Manhattan, seed 0, the labels ``simulate-crowd --seed 0`` sends), 12 labels each. A real label
set (``--labels FILE`` or ``--db URL`` of the benchmark) replaces it; the replay's exclusion
rules apply as in ``clear-study replay`` (:func:`pipeline.replay.inputs.select_labels`).

**Classifiers.** Each filter replays through 100 classifiers pretrained *under that filter*
(:func:`pretrain_per_filter`: the paper's budget, 100 runs × 750 episodes, seed 0, the study's
task and simulated teacher, CLEAR's other options the paper's), because that is what a learner
using the filter would hold: the filter changes what the learner does during pretraining, so
what its classifier is trained on. Beside it, ``paper_classifiers`` gives the same filter on the
paper's classifiers (pretrained under ``clear``), so that the rule alone is compared on paired
probabilities. Both are cheap (a pretraining takes a few seconds). A stateful filter is at its
prior (docs/science/filters.md, "Protocol": a label is replayed on its own), the trust is the
reading's C (0.8), and nothing here was tuned on the labels: each filter runs at its defaults.

**Figures, per ground truth** (:data:`pipeline.study.GROUND_TRUTHS`): each filter's discard rate
and accuracy after filtering with their 95% CIs, exactly the figures ``clear-study replay
--filter NAME`` writes to replay.json (``rates.discard``, ``accuracy_after``, ``ci95``: the
bootstrap over whole classifiers, :func:`pipeline.replay.decisions.group_summaries`); and the
baselines raw, majority, Dawid–Skene, MACE (as the replay computes them) and GLAD (crowd-kit),
with their participant-bootstrap CIs.

**Label dependence** (:func:`label_dependence`): the share of a filter's outputs whose sign
(−, 0, +) changes when the teacher's answer is flipped (Δ → −Δ), over the answers the teacher
gave (Δ ≠ 0). Under Section III's rule the output takes the prediction's sign whatever Δ, so
the share is exactly 0 for ``clear``; for ``none`` it is 1 (the output is Δ); the others are in
between. It is measured twice: on the replay (every classifier × answered label; 95% CI over
classifiers) and on the filter function alone over :data:`FUNCTION_DISTRIBUTION` (95% Wilson CI).

Keys written into the benchmark's JSON (``replay`` and ``label_dependence``), by
:func:`replay_section` and :func:`label_dependence_section`::

    replay: {input: {source, participants, labels, ...}, classifiers: {rule, pretrain, runs},
             trust, filters: {name: params}, baseline_order: [raw, majority, dawid_skene, mace, glad],
             ground_truths: {gt: {filters: {name: {discard_rate, discard_rate_ci95, accuracy_after,
                                                   accuracy_after_ci95, kept_or_inverted, inverted,
                                                   instances, paper_classifiers: {discard_rate,
                                                   discard_rate_ci95, accuracy_after, accuracy_after_ci95}}},
                                  baselines: {method: {accuracy, ci95, unit, answers, method, ...}}}}}
    label_dependence: {definition, replay: {name: {share, ci95, instances}},
                       function: {name: {share, ci95, draws}}, distribution}
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.baselines import (BASELINE_NAMES, CROWD_RESAMPLES, crowd_kit_baselines, majority_baseline,
                                raw_baseline, vote_table)
from pipeline.filters import FILTERS, make_filter, new_state
from pipeline.replay.decisions import BOOTSTRAP_RESAMPLES, group_summaries, replay_counts, replay_decisions
from pipeline.stats import bootstrap_weights, nan_quantiles, ratio
from pipeline.study import GROUND_TRUTHS, StudyDefinition

if TYPE_CHECKING:
    from pipeline.nb import BatchedMultinomialNB
    from pipeline.pretrain import PretrainConfig
    from pipeline.replay.inputs import LabelSet

#: The baselines beside the filters, in table order (the replay's four and crowd-kit's GLAD).
BASELINE_ORDER: tuple[str, ...] = ("raw", "majority", "dawid_skene", "mace", "glad")

#: The benchmark's participant-bootstrap refits of each crowd-kit baseline (the replay's default is
#: :data:`pipeline.baselines.CROWD_RESAMPLES`, 100): one GLAD fit costs about 1 s of CPU at the paper's
#: size, so 100 refits of three methods would be most of the benchmark's replay part. Coarse intervals;
#: the point estimates are the replay's.
BENCH_CROWD_RESAMPLES = 20

#: The default input: the paper-sized synthetic replay (docs/science/replay.md).
SYNTHETIC_PARTICIPANTS = 10
SYNTHETIC_ACCURACY = 0.575
SYNTHETIC_SEED = 0

CLASSIFIERS_RULE = (
    "each filter replays through classifiers pretrained under that filter (what a learner using it would "
    "hold: the filter changes the trajectories its classifier is trained on); paper_classifiers is the same "
    "filter on the paper's classifiers (pretrained under clear), the rule alone on paired probabilities")

#: The input distribution of the function-level label dependence.
FUNCTION_DISTRIBUTION = (
    "classifier probabilities (fall, stagnate, rise) uniform on the simplex (Dirichlet(1, 1, 1)); pred_s their "
    "argmax; Δ uniform on {-3, -2, -1, 1, 2, 3}; trust C = 0.8, f scale 0.5, a fresh filter state")
#: Draws of :data:`FUNCTION_DISTRIBUTION`.
FUNCTION_DRAWS = 20_000

LABEL_DEPENDENCE_DEFINITION = (
    "share of the filter's outputs whose sign (-, 0, +) changes when the teacher's answer is flipped (Δ -> -Δ), "
    "over the answers given (Δ ≠ 0); 0: the answer never changes the sign of what the learner is told")


def synthetic_rows(study: StudyDefinition, participants: int = SYNTHETIC_PARTICIPANTS,
                   accuracy: float = SYNTHETIC_ACCURACY, seed: int = SYNTHETIC_SEED) -> list[dict[str, Any]]:
    """The default input's label-export rows: :func:`pipeline.crowd.draw_crowd` as ``simulate-crowd`` sends it."""
    from pipeline.crowd import crowd_export_rows, draw_crowd

    return crowd_export_rows(study, draw_crowd(study, participants, accuracy, seed))


def pretrain_per_filter(study: StudyDefinition, config: PretrainConfig,
                        filters: tuple[str, ...] = tuple(FILTERS)) -> dict[str, BatchedMultinomialNB]:
    """Filter name -> ``config.runs`` classifiers pretrained on ``study`` under that filter (at its defaults),
    ``config``'s CLEAR options otherwise; the same seed for every filter (paired)."""
    from pipeline.pretrain import pretrain

    out = {}
    for name in filters:
        clear = dataclasses.replace(config.clear, filter=name, filter_params=())
        out[name] = pretrain(study, dataclasses.replace(config, clear=clear, ps_C=())).classifiers
    return out


def _labelled(study: StudyDefinition, labels: LabelSet, ground_truth: str) -> tuple[np.ndarray, ...]:
    """``(states (n, 2), actions (n,), oracle (n,) bool, oracle per labelled action (A,))`` of the labels."""
    actions = study.labelled_actions(ground_truth)
    states = np.array([la.state for la in actions], dtype=np.int64)[labels.action_index]
    action_ids = np.array([la.action for la in actions], dtype=np.int64)[labels.action_index]
    per_action = np.array([la.oracle_good for la in actions], dtype=bool)
    return states, action_ids, per_action[labels.action_index], per_action


def _filter_figures(classifiers: BatchedMultinomialNB, name: str, labels: LabelSet, states: np.ndarray,
                    action_ids: np.ndarray, oracle: np.ndarray, grid: int, features: str, trust: float, seed: int,
                    n_resamples: int) -> dict[str, Any]:
    """One filter's overall replay figures: replay.json's ``rates``, ``accuracy_after`` and ``ci95``."""
    counts = replay_counts(classifiers, states, action_ids, labels.delta, oracle,
                           {"overall": (np.zeros_like(labels.delta), 1)}, grid, features,
                           filter_=make_filter(name), trust=trust)["overall"]
    (summary,) = group_summaries(counts, seed, n_resamples)
    return {
        "discard_rate": summary["rates"]["discard"], "discard_rate_ci95": summary["ci95"]["discard"],
        "accuracy_after": summary["accuracy_after"], "accuracy_after_ci95": summary["ci95"]["accuracy_after"],
        "kept_or_inverted": summary["rates"]["kept_or_inverted"], "inverted": summary["rates"]["invert"],
        "instances": summary["instances"],
    }


def replay_section(classifiers: Mapping[str, BatchedMultinomialNB], paper_classifiers: BatchedMultinomialNB,
                   labels: LabelSet, study: StudyDefinition, features: str = "onehot", trust: float = 0.8,
                   seed: int = 0, n_resamples: int = BOOTSTRAP_RESAMPLES, crowd_resamples: int = CROWD_RESAMPLES,
                   jobs: int = 1, inputs: Mapping[str, Any] | None = None,
                   pretrain: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The benchmark JSON's ``replay`` (module docstring): per ground truth, each filter of ``classifiers``
    (name -> its classifiers) and the baselines on ``labels``.

    ``paper_classifiers`` are the paper's (pretrained under ``clear``); ``seed`` and ``n_resamples`` the
    classifier bootstrap's, as ``clear-study replay``'s ``--seed`` and ``--bootstrap``; ``crowd_resamples``
    the crowd-kit refits (``--crowd-bootstrap``), in ``jobs`` processes (the result does not depend on it).
    ``inputs`` and ``pretrain`` describe where the labels and the classifiers came from.
    """
    if labels.delta.size == 0:
        raise ValueError("no labels left to replay after the exclusion rules: " + "; ".join(labels.exclusions["rules"]))
    grid = study.grid_size
    tasks = [f"{la.clip}.{la.step}" for la in study.labelled_actions()]
    n_actions = len(tasks)
    votes = vote_table(labels.participant, labels.action_index, labels.delta, len(labels.participants), n_actions)
    oracles = np.stack([_labelled(study, labels, gt)[3] for gt in GROUND_TRUTHS])  # (G, A)
    # the crowd-kit fits do not depend on the ground truth: each is fitted once and scored against all three
    crowd = {method: dict(zip(GROUND_TRUTHS, crowd_kit_baselines(method, votes, oracles, tasks, labels.participants,
                                                                 seed, crowd_resamples, jobs)))
             for method in ("dawid_skene", "mace", "glad")}
    by_truth: dict[str, Any] = {}
    for ground_truth in GROUND_TRUTHS:
        states, action_ids, oracle, per_action = _labelled(study, labels, ground_truth)
        filters = {}
        for name, own in classifiers.items():
            figures = _filter_figures(own, name, labels, states, action_ids, oracle, grid, features, trust, seed,
                                      n_resamples)
            paired = _filter_figures(paper_classifiers, name, labels, states, action_ids, oracle, grid, features,
                                     trust, seed, n_resamples)
            figures["paper_classifiers"] = {k: paired[k] for k in ("discard_rate", "discard_rate_ci95",
                                                                   "accuracy_after", "accuracy_after_ci95")}
            filters[name] = figures
        # the replay's own draws (pipeline.baselines.baselines), so raw and majority equal replay.json's
        weights = bootstrap_weights(votes.shape[0], n_resamples, np.random.default_rng(seed))
        compared = {"raw": raw_baseline(votes, per_action, weights), "majority": majority_baseline(votes, per_action, weights)}
        compared.update({method: dict(by_gt[ground_truth]) for method, by_gt in crowd.items()})
        for method, entry in compared.items():
            entry["method"] = BASELINE_NAMES[method]
        by_truth[ground_truth] = {"filters": filters, "baselines": compared}
    return {
        "input": {**(inputs or {}), "participants": len(labels.participants), "labels": int(labels.delta.size),
                  "exclusions": labels.exclusions},
        "classifiers": {"rule": CLASSIFIERS_RULE, "pretrain": dict(pretrain or {}),
                        "runs": int(paper_classifiers.class_count_.shape[0])},
        "trust": trust,
        "filters": {name: make_filter(name).params for name in classifiers},
        "baseline_order": list(BASELINE_ORDER),
        "crowd_bootstrap_resamples": crowd_resamples,
        "ground_truths": by_truth,
    }


def sign_changes(filter_name: str, delta: np.ndarray, probs: np.ndarray, trust: float = 0.8,
                 add_scale: float = 0.5) -> np.ndarray:
    """``(...,)`` bool: whether the filter's output changes sign (−, 0, +) when ``delta`` ``(...,)`` is flipped.

    ``probs`` ``(..., 3)`` the classifier's probabilities (fall, stagnate, rise); pred_s is their argmax;
    a fresh filter state (a stateful filter at its prior).
    """
    filter_ = make_filter(filter_name)
    delta = np.asarray(delta, dtype=np.float64)
    probs = np.asarray(probs, dtype=np.float64)
    pred = np.argmax(probs, axis=-1)
    confidence = np.take_along_axis(probs, pred[..., None], axis=-1)[..., 0]
    given = None if not filter_.uses_probabilities else probs
    _, value = filter_.decide(delta, given, pred, confidence, trust, add_scale, new_state())
    _, flipped = filter_.decide(-delta, given, pred, confidence, trust, add_scale, new_state())
    out: np.ndarray = np.sign(value) != np.sign(flipped)
    return out


def function_label_dependence(filters: tuple[str, ...] = tuple(FILTERS), draws: int = FUNCTION_DRAWS,
                              seed: int = 0) -> dict[str, dict[str, Any]]:
    """Per filter, :func:`sign_changes`' share over ``draws`` inputs of :data:`FUNCTION_DISTRIBUTION`
    (seeded), with its 95% Wilson interval."""
    from scipy.stats import binomtest

    rng = np.random.default_rng(seed)
    probs = rng.dirichlet(np.ones(3), size=draws)
    delta = rng.choice(np.array([-3, -2, -1, 1, 2, 3]), size=draws)
    out = {}
    for name in filters:
        changed = int(sign_changes(name, delta, probs).sum())
        ci = binomtest(changed, draws).proportion_ci(0.95, method="wilson")
        out[name] = {"share": changed / draws, "ci95": [float(ci.low), float(ci.high)], "draws": draws}
    return out


def replay_label_dependence(classifiers: Mapping[str, BatchedMultinomialNB], labels: LabelSet,
                            study: StudyDefinition, features: str = "onehot", trust: float = 0.8, seed: int = 0,
                            n_resamples: int = BOOTSTRAP_RESAMPLES) -> dict[str, dict[str, Any]]:
    """Per filter (name -> its classifiers), the share of classifier × answered-label instances whose
    output changes sign when the label is flipped, with the 95% percentile bootstrap over whole classifiers."""
    answered = labels.delta != 0
    actions = study.labelled_actions()
    states = np.array([la.state for la in actions], dtype=np.int64)[labels.action_index[answered]]
    action_ids = np.array([la.action for la in actions], dtype=np.int64)[labels.action_index[answered]]
    delta = labels.delta[answered]
    out = {}
    for name, model in classifiers.items():
        filter_ = make_filter(name)
        _, value = replay_decisions(model, states, action_ids, delta, study.grid_size, features, filter_=filter_,
                                    trust=trust)
        _, flipped = replay_decisions(model, states, action_ids, -delta, study.grid_size, features,
                                      filter_=filter_, trust=trust)
        changed = (np.sign(value) != np.sign(flipped)).sum(axis=1).astype(np.float64)  # (R,)
        per = np.full_like(changed, float(delta.size))
        weights = bootstrap_weights(changed.size, n_resamples, np.random.default_rng(seed))
        low, high = nan_quantiles(ratio(changed @ weights, per @ weights)[None, :], [0.025, 0.975])[:, 0]
        share = ratio(changed.sum(), per.sum())
        out[name] = {"share": None if share != share else float(share),
                     "ci95": [None if low != low else float(low), None if high != high else float(high)],
                     "instances": int(per.sum())}
    return out


def label_dependence_section(classifiers: Mapping[str, BatchedMultinomialNB], labels: LabelSet,
                             study: StudyDefinition, features: str = "onehot", trust: float = 0.8, seed: int = 0,
                             n_resamples: int = BOOTSTRAP_RESAMPLES) -> dict[str, Any]:
    """The benchmark JSON's ``label_dependence`` (module docstring): on the replay and on the function."""
    return {
        "definition": LABEL_DEPENDENCE_DEFINITION,
        "replay": replay_label_dependence(classifiers, labels, study, features, trust, seed, n_resamples),
        "function": function_label_dependence(tuple(classifiers), seed=seed),
        "distribution": FUNCTION_DISTRIBUTION,
    }


#: The simulation the calibration step runs (docs/science/filters.md, "Calibration"): the protocol's seeds.
CALIBRATION_SETUP: dict[str, int] = {"grid": 15, "runs": 10, "episodes": 300, "seed": 1000}


def reliability_section(paper_classifiers: BatchedMultinomialNB, study: StudyDefinition, features: str = "onehot",
                        n_bins: int = 10, setup: Mapping[str, int] | None = None) -> dict[str, Any]:
    """The benchmark JSON's ``reliability``: the classifier's P(good) against the true goal, before and after
    calibration (:mod:`pipeline.calibration`).

    ``simulation``: :func:`pipeline.calibration.simulated_calibration` at :data:`CALIBRATION_SETUP` (the
    protocol's step: T fitted on simulation, reliability at T = 1 and at the fitted T). ``replay``: the
    replay's (paper's) classifiers on every pair of the study's task, at T = 1 and at that same T (not
    refitted: the replay only evaluates). Each diagram is :func:`pipeline.calibration.reliability`'s data.
    """
    from pipeline.calibration import classifier_good_probabilities, reliability, simulated_calibration
    from pipeline.pretrain import study_task

    chosen = {**CALIBRATION_SETUP, **(setup or {})}
    simulation = simulated_calibration(grid=chosen["grid"], runs=chosen["runs"], episodes=chosen["episodes"],
                                       seed=chosen["seed"], n_bins=n_bins)
    temperature = simulation["temperature"]
    task = study_task(study)
    diagrams = {}
    for label, t in (("T = 1", 1.0), (f"T = {temperature:.3g}", temperature)):
        good, truth = classifier_good_probabilities(paper_classifiers, task, features, temperature=t)
        diagrams[label] = reliability(good, truth, n_bins)
    return {"temperature": temperature, "simulation": simulation,
            "replay": {"task": study.id, "reliability": diagrams}}


def reliability_pngs(section: Mapping[str, Any]) -> dict[str, bytes]:
    """File name -> PNG of :func:`reliability_section`'s two diagrams (:func:`pipeline.plots.reliability_png`)."""
    from pipeline.plots import reliability_png

    sim = section["simulation"]["setup"]
    return {
        "reliability_simulation.png": reliability_png(
            section["simulation"]["reliability"],
            f"Calibration on simulation ({sim['grid']}x{sim['grid']}, seed {sim['seed']})"),
        "reliability_replay.png": reliability_png(
            section["replay"]["reliability"], f"Replay classifiers on {section['replay']['task']}"),
    }


def replay_part(study: StudyDefinition, rows: list[dict[str, Any]] | None = None, inputs: Mapping[str, Any] | None = None,
                pretrain_config: PretrainConfig | None = None, seed: int = 0, n_resamples: int = BOOTSTRAP_RESAMPLES,
                crowd_resamples: int = BENCH_CROWD_RESAMPLES, jobs: int = 1,
                filters: tuple[str, ...] = tuple(FILTERS),
                calibration: Mapping[str, int] | None = None) -> tuple[dict[str, Any], dict[str, bytes]]:
    """The benchmark's replay part: ``({"replay", "label_dependence", "reliability"}, {file name: PNG})``.

    ``rows``: label-export rows (``--labels`` / ``--db``), default :func:`synthetic_rows` (the paper-sized
    synthetic replay); selected by the replay's default exclusion rules. ``pretrain_config`` (default the
    paper's budget, 100 runs × 750 episodes, seed 0) pretrains the classifiers of every filter
    (:func:`pretrain_per_filter`); CLEAR's trust C and feature encoding are its. ``calibration``: the
    calibration simulation's setup (default :data:`CALIBRATION_SETUP`).
    """
    from pipeline.pretrain import PretrainConfig as Config
    from pipeline.replay.inputs import select_labels

    config = Config(runs=100, episodes=750, seed=0, ps_C=()) if pretrain_config is None else pretrain_config
    if rows is None:
        rows = synthetic_rows(study)
        inputs = {"source": "synthetic", "participants": SYNTHETIC_PARTICIPANTS, "accuracy": SYNTHETIC_ACCURACY,
                  "seed": SYNTHETIC_SEED, **(inputs or {})}
    labels = select_labels(rows, study)
    classifiers = pretrain_per_filter(study, config, filters)
    paper = classifiers["clear"] if "clear" in classifiers else pretrain_per_filter(study, config, ("clear",))["clear"]
    features, trust = config.clear.features, float(config.clear.C)
    sections = {
        "replay": replay_section(classifiers, paper, labels, study, features, trust, seed, n_resamples,
                                 crowd_resamples, jobs, inputs, config.to_dict()),
        "label_dependence": label_dependence_section(classifiers, labels, study, features, trust, seed, n_resamples),
        "reliability": reliability_section(paper, study, features, setup=calibration),
    }
    return sections, reliability_pngs(sections["reliability"])
