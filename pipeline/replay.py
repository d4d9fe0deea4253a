"""Replay collected labels through pretrained CLEAR classifiers (paper Section V-B).

Every included label passes through every classifier. A label is the teacher's
feedback on one labelled action: ``delta = +1`` for "good", ``-1`` for "bad",
``0`` for "not sure". CLEAR's filter (:func:`pipeline.clear.clear_filter`) turns
the classifier's ``predict_proba`` of the action's features and ``delta`` into
KEEP, INVERT, DISCARD or ADD (ADD only when ``delta == 0``).

Ground truth: a label is correct iff it agrees with the true-goal oracle
(``good`` iff the move brings the gripper closer to the true goal in Manhattan
distance, :attr:`pipeline.study.LabelledAction.oracle_good`).

* accuracy before = correct labels / labels that are not "not sure";
* accuracy after = correct feedback / (classifier × label) instances that were
  kept or inverted, an inverted label counting as its opposite;
* rates = instances of each decision / all instances.

Speed: the decision depends only on the label's (state, action, delta) and the
classifier, and a study has few distinct ones (12 labelled actions, 10
distinct state-action pairs in the paper's). So probabilities are computed once
per distinct (state, action, delta, oracle) combination and classifier, and the
per-group counts are a matrix product of "how many labels of each group have
each combination" with "what each classifier decides for each combination".

Confidence intervals are over the classifiers: the percentile bootstrap of the
pooled statistic when whole classifiers are resampled (``ci95``), and the 2.5-97.5
percentiles of the per-classifier values (``classifier_range95``, what one
pretrained classifier would give).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.baselines import (
    BASELINE_NAMES,
    BASELINES,
    CROWD_RESAMPLES,
    LABEL_KINDS,
    baselines,
    corrections,
    label_kind,
    vote_table,
)
from pipeline.quality import FLAGS, ParticipantChecks, build_table, quality_flags
from pipeline.stats import bootstrap_weights, distinct_rows, nan_quantiles, ratio
from pipeline.study import GROUND_TRUTH_TEXT, GROUND_TRUTHS, LabelledAction, StudyDefinition

#: Label text -> teacher feedback ``delta``.
DELTA_OF_LABEL: dict[str, int] = {"good": 1, "bad": -1, "not_sure": 0}

#: Columns of the server's label export that replay reads (the export has more).
REQUIRED_COLUMNS: tuple[str, ...] = (
    "participant", "platform", "synthetic", "debug", "clip", "step",
    "state_x", "state_y", "action", "label", "oracle_good",
)  # fmt: skip

#: Per group and classifier, in this order (last axis of :attr:`GroupCounts.after`).
COUNT_FIELDS: tuple[str, ...] = ("keep", "invert", "add", "discard", "correct_after", "correct_added")

#: The paper's figures for its 10 MTurk participants (Section V-B).
PAPER_FIGURES: dict[str, float | int] = {
    "participants": 10,
    "labels": 120,
    "classifiers": 100,
    "instances": 12_000,
    "kept": 8_580,
    "discarded": 3_420,
    "accuracy_before": 0.575,
    "accuracy_after": 0.65,
}

#: Bootstrap resamples of the classifiers for every ``ci95``.
BOOTSTRAP_RESAMPLES = 2_000


# --- decisions ------------------------------------------------------------------------------


def replay_decisions(
    classifiers, states: np.ndarray, actions: np.ndarray, deltas: np.ndarray, grid: int, features: str,
    prediction: str = "argmax", seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """CLEAR's decision and returned feedback for every classifier and label.

    ``classifiers`` has ``predict_proba(X (m, F)) -> (R, m, 3)`` (a
    :class:`pipeline.nb.BatchedMultinomialNB`); ``states`` is ``(n, 2)`` cells,
    ``actions`` and ``deltas`` ``(n,)``. ``prediction`` and ``seed`` as in
    :func:`replay_counts`. Returns decision codes ``(R, n)`` int
    (:data:`pipeline.clear.DECISIONS`) and feedback values ``(R, n)`` float.
    """
    combos, inverse = _combinations(states, actions, deltas)
    if prediction == "sample":
        combos, inverse = combos[inverse], np.arange(inverse.size)
    codes, feedback = _combination_decisions(classifiers, combos, grid, features, prediction, seed)
    return codes[:, inverse], feedback[:, inverse]


def _combinations(states, actions, deltas, *extra) -> tuple[np.ndarray, np.ndarray]:
    """Distinct rows of ``(x, y, action, delta, *extra)`` (m, 4+) and each label's row index (n,).

    The rows are packed into one integer key (mixed radix over each column's range), so
    finding the distinct ones is a 1-D ``np.unique``.
    """
    states = np.asarray(states, dtype=np.int64).reshape(-1, 2)
    columns = [states[:, 0], states[:, 1], np.asarray(actions, dtype=np.int64), np.asarray(deltas, dtype=np.int64)]
    columns += [np.asarray(e, dtype=np.int64) for e in extra]
    table = np.column_stack(columns)
    if table.shape[0] == 0:
        return table, np.zeros(0, dtype=np.int64)
    low = table.min(axis=0)
    key = np.ravel_multi_index(tuple((table - low).T), tuple(table.max(axis=0) - low + 1))
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    return table[first], inverse.reshape(-1)


def _combination_decisions(classifiers, combos: np.ndarray, grid: int, features: str,
                           prediction: str = "argmax", seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Decision codes and feedback ``(R, m)`` of each classifier for each row of ``combos``.

    ``prediction`` is CLEARConfig.prediction: "argmax", or "sample", where pred_s is
    drawn per (classifier, row) by :func:`pipeline.clear.sample_prediction` from
    uniforms of ``numpy.random.default_rng(seed)`` (one row per label instance then).
    """
    from pipeline.clear import DISCARD, clear_filter, encode_features, sample_prediction

    X = encode_features(combos[:, :2], combos[:, 2], grid, features)
    probs = np.asarray(classifiers.predict_proba(X))  # (R, m, 3)
    # A classifier that never received a sample has NaN probabilities and no prediction:
    # it withholds the feedback (CLEARConfig.before_training's default, "discard").
    untrained = ~np.isfinite(probs).all(axis=-1)
    pred = None
    if prediction == "sample":
        u = np.random.default_rng(seed).random(probs.shape[:2])
        with np.errstate(divide="ignore"):  # a class of probability 0 has log -inf and is never drawn
            pred, _ = sample_prediction(np.log(np.where(untrained[..., None], 1.0, probs)), u)
    delta = np.broadcast_to(combos[:, 3].astype(np.float64), probs.shape[:2])
    codes, feedback = clear_filter(delta, probs, pred=pred)
    codes, feedback = np.array(codes), np.array(feedback, dtype=np.float64)
    codes[untrained], feedback[untrained] = DISCARD, 0.0
    return codes, feedback


@dataclass(frozen=True)
class GroupCounts:
    """Replay counts of the labels of each group (e.g. one group per participant).

    ``after[g, r]`` holds :data:`COUNT_FIELDS` for group ``g`` and classifier
    ``r``: shape ``(G, R, 6)``. ``before[g] = (labels that are not "not sure",
    correct ones)``: shape ``(G, 2)``; ``labels[g]`` is the group's label count.
    """

    after: np.ndarray
    before: np.ndarray
    labels: np.ndarray


def replay_counts(
    classifiers,
    states: np.ndarray,
    actions: np.ndarray,
    deltas: np.ndarray,
    oracle_good: np.ndarray,
    groupings: Mapping[str, tuple[np.ndarray, int]],
    grid: int,
    features: str,
    prediction: str = "argmax",
    seed: int = 0,
) -> dict[str, GroupCounts]:
    """Replay ``n`` labels through ``R`` classifiers and count decisions per group.

    ``groupings`` maps a name to ``(group index of each label (n,), number of
    groups G)``. Shapes as in :func:`replay_decisions`; ``oracle_good`` is ``(n,)``
    bool. ``prediction`` is the pretrained reading's CLEARConfig.prediction; under
    "sample" every (classifier, label) instance draws its own pred_s, seeded by
    ``seed``, so labels are not pooled by combination (memory grows as G × n).
    Returns a :class:`GroupCounts` per grouping.
    """
    from pipeline.clear import DECISIONS

    deltas = np.asarray(deltas, dtype=np.int64)
    oracle_good = np.asarray(oracle_good, dtype=bool)
    combos, inverse = _combinations(states, actions, deltas, oracle_good)
    if prediction == "sample":
        combos, inverse = combos[inverse], np.arange(inverse.size)
    codes, feedback = _combination_decisions(classifiers, combos, grid, features, prediction, seed)
    keep, invert, add, discard = (DECISIONS.index(name) for name in ("KEEP", "INVERT", "ADD", "DISCARD"))

    combo_delta, combo_oracle = combos[:, 3], combos[:, 4].astype(bool)
    label_correct = (combo_delta > 0) == combo_oracle  # meaningful where delta != 0
    per_combo = np.stack(
        [
            codes == keep,
            codes == invert,
            codes == add,
            codes == discard,
            ((codes == keep) & label_correct) | ((codes == invert) & ~label_correct & (combo_delta != 0)),
            (codes == add) & ((feedback > 0) == combo_oracle),
        ],
        axis=-1,
    ).astype(np.float64)  # (R, m, 6)

    labelled = (deltas != 0).astype(np.float64)
    correct_before = (labelled > 0) & ((deltas > 0) == oracle_good)
    m = combos.shape[0]
    out = {}
    for name, (group, n_groups) in groupings.items():
        group = np.asarray(group, dtype=np.int64)
        labels_per_combo = np.bincount(group * m + inverse, minlength=n_groups * m).reshape(n_groups, m)
        after = np.einsum("gm,rmf->grf", labels_per_combo.astype(np.float64), per_combo, optimize=True)
        before = np.stack(
            [np.bincount(group, labelled, n_groups), np.bincount(group, correct_before.astype(np.float64), n_groups)],
            axis=-1,
        )
        out[name] = GroupCounts(
            after=np.rint(after).astype(np.int64),
            before=np.rint(before).astype(np.int64),
            labels=np.bincount(group, minlength=n_groups),
        )
    return out


# --- statistics -----------------------------------------------------------------------------


def _statistics(counts: np.ndarray) -> np.ndarray:
    """Rates and accuracies from counts ``(6, ...)`` (:data:`COUNT_FIELDS`) -> ``(7, ...)`` (:data:`STATISTICS`)."""
    keep, invert, add, discard, correct_after, correct_added = counts
    instances = keep + invert + add + discard
    passed = keep + invert
    return np.stack(
        [
            ratio(keep, instances),
            ratio(invert, instances),
            ratio(add, instances),
            ratio(discard, instances),
            ratio(passed, instances),
            ratio(correct_after, passed),
            ratio(correct_added, add),
        ]
    )


#: Names of the first axis of :func:`_statistics`.
STATISTICS: tuple[str, ...] = ("keep", "invert", "add", "discard", "kept_or_inverted", "accuracy_after", "accuracy_added")


def classifier_bootstrap_ci(
    after: np.ndarray, seed: int, n_resamples: int = BOOTSTRAP_RESAMPLES, confidence: float = 0.95
) -> tuple[np.ndarray, np.ndarray]:
    """Percentile-bootstrap CI of each pooled statistic when classifiers are resampled.

    ``after`` is ``(G, R, 6)`` counts. Each resample draws ``R`` classifiers with
    replacement (the same draws for every group) and pools their counts. Returns
    ``(low, high)``, each ``(G, 7)`` in :data:`STATISTICS` order; NaN where a
    statistic is undefined in more than half of the resamples.
    """
    G, R, _ = after.shape
    rng = np.random.default_rng(seed)
    weights = bootstrap_weights(R, n_resamples, rng)
    alpha = (1.0 - confidence) / 2.0
    low = np.full((G, len(STATISTICS)), np.nan)
    high = np.full((G, len(STATISTICS)), np.nan)
    chunk = max(1, 2_000_000 // (len(STATISTICS) * n_resamples))
    for start in range(0, G, chunk):
        block = np.moveaxis(after[start : start + chunk].astype(np.float64), -1, 0)  # (6, g, R)
        pooled = block @ weights  # (6, g, B): counts of each resample
        stats = _statistics(pooled)  # (7, g, B)
        defined = np.isfinite(stats).mean(axis=-1) > 0.5
        q = nan_quantiles(stats, [alpha, 1.0 - alpha])  # (2, 7, g)
        low[start : start + chunk] = np.where(defined, q[0], np.nan).T
        high[start : start + chunk] = np.where(defined, q[1], np.nan).T
    return low, high


def classifier_range(after: np.ndarray, confidence: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """Central ``confidence`` range of the per-classifier statistics: ``(low, high)`` each ``(G, 7)``."""
    stats = _statistics(np.moveaxis(after.astype(np.float64), -1, 0))  # (7, G, R)
    alpha = (1.0 - confidence) / 2.0
    q = nan_quantiles(stats, [alpha, 1.0 - alpha])  # (2, 7, G)
    return q[0].T, q[1].T


def group_summaries(counts: GroupCounts, seed: int, n_resamples: int = BOOTSTRAP_RESAMPLES) -> list[dict]:
    """JSON-ready summary of every group: counts, rates, accuracies and their intervals."""
    pooled = counts.after.sum(axis=1)  # (G, 6)
    stats = _statistics(pooled.T.astype(np.float64)).T  # (G, 7)
    # Groups with identical per-classifier counts (common: 12 binary labels allow at most
    # 4,096 patterns) have identical intervals, so each distinct one is computed once.
    first, which = distinct_rows(counts.after.reshape(counts.after.shape[0], -1))
    ci_low, ci_high = (a[which] for a in classifier_bootstrap_ci(counts.after[first], seed, n_resamples))
    range_low, range_high = (a[which] for a in classifier_range(counts.after[first]))
    before = _json_rows(ratio(counts.before[:, 1], counts.before[:, 0])[:, None])
    stats, ci_low, ci_high, range_low, range_high = map(_json_rows, (stats, ci_low, ci_high, range_low, range_high))
    rate_index = {k: STATISTICS.index(k) for k in ("keep", "invert", "discard", "add", "kept_or_inverted")}
    after_index, added_index = STATISTICS.index("accuracy_after"), STATISTICS.index("accuracy_added")
    out = []
    for g, (keep, invert, add, discard, _, _) in enumerate(pooled.tolist()):
        out.append({
            "labels": int(counts.labels[g]),
            "instances": keep + invert + add + discard,
            "counts": {"keep": keep, "invert": invert, "discard": discard, "add": add},
            "rates": {k: stats[g][i] for k, i in rate_index.items()},
            "accuracy_before": before[g][0],
            "accuracy_after": stats[g][after_index],
            "accuracy_added": stats[g][added_index],
            "ci95": {name: [ci_low[g][i], ci_high[g][i]] for i, name in enumerate(STATISTICS)},
            "classifier_range95": {name: [range_low[g][i], range_high[g][i]] for i, name in enumerate(STATISTICS)},
        })  # fmt: skip
    return out


def _json_rows(values: np.ndarray) -> list[list[float | None]]:
    """A 2-D float array as lists of Python floats, NaN as None (JSON null)."""
    return [[v if v == v else None for v in row] for row in np.asarray(values, dtype=np.float64).tolist()]


# --- label records --------------------------------------------------------------------------


@dataclass(frozen=True)
class LabelSet:
    """The included labels, one per participant × labelled action (shapes ``(n,)``)."""

    participants: tuple[str, ...]
    """pseudonyms, in first-seen order"""
    platforms: tuple[str, ...]
    synthetic: tuple[bool, ...]
    participant: np.ndarray
    """index into ``participants`` of each label"""
    action_index: np.ndarray
    """index into ``study.labelled_actions()`` of each label"""
    delta: np.ndarray
    """+1 good, -1 bad, 0 not sure"""
    exclusions: dict
    """the rules applied and how many participants each removed"""


def _as_bool(value, column: str, where: str) -> bool:
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower()
    if text in ("true", "1", "yes", "t"):
        return True
    if text in ("false", "0", "no", "f", ""):
        return False
    raise ValueError(f"{where}: column {column!r} must be true or false, got {value!r}")


def _as_int(value, column: str, where: str) -> int:
    if isinstance(value, bool):
        raise ValueError(f"{where}: column {column!r} must be an integer, got {value!r}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: column {column!r} must be an integer, got {value!r}") from None
    if not number.is_integer():
        raise ValueError(f"{where}: column {column!r} must be an integer, got {value!r}")
    return int(number)


def exclusion_rules(include_debug: bool, include_incomplete: bool, exclude_synthetic: bool, n_actions: int,
                    quality_exclude: Sequence[str] = (), include_flagged: bool = False,
                    has_checks: bool = True) -> list[str]:
    """The exclusion rules in words, as stated in replay.json and replay.md."""
    if not has_checks:
        quality = ("quality flags are not applied: the file has no check columns (exported before the "
                   "study's checks existed)")
    elif include_flagged:
        quality = "participants with excluding quality flags are included (--include-flagged)"
    else:
        quality = ("participants with a quality flag the study excludes on (checks.quality.exclude: "
                   + (", ".join(quality_exclude) or "none")
                   + "; the same rule as the dashboard and the export) are excluded (use --include-flagged to keep them)")
    return [
        "practice and catch actions are never replayed (their labels only feed the quality flags)",
        quality,
        "debug participants (platform debug or debug=true) are "
        + ("included (--include-debug)" if include_debug else "excluded (use --include-debug to keep them)"),
        f"incomplete sessions (fewer than the study's {n_actions} labels) are "
        + ("included (--include-incomplete)" if include_incomplete else "excluded (use --include-incomplete to keep them)"),
        "synthetic participants (platform synthetic, from simulate-crowd) are "
        + ("excluded (--exclude-synthetic)" if exclude_synthetic else "included and counted separately (use --exclude-synthetic to drop them)"),
    ]


def select_labels(
    rows: Iterable[Mapping],
    study: StudyDefinition,
    *,
    include_debug: bool = False,
    include_incomplete: bool = False,
    exclude_synthetic: bool = False,
    include_flagged: bool = False,
    source: str = "labels",
) -> LabelSet:
    """Validate export rows against ``study`` and apply the exclusion rules.

    ``rows`` are the server's label-export rows (CSV strings, JSON values or
    :func:`app.services.export.export_label_rows` dicts). Raises ValueError (one line,
    naming ``source`` and the row) on a missing column, a bad value, a duplicate
    or a row that does not match the study's labelled actions. Practice and catch
    rows are not replayed; with the checks' columns (exports since issue #12) the
    study's quality rules exclude participants as the server's export does.
    """
    actions = study.labelled_actions()
    by_clip_step = {(la.clip, la.step): i for i, la in enumerate(actions)}
    shown = {(la.clip, la.step): la for la in study.shown_actions()}
    per_participant: dict[str, dict] = {}
    has_checks = False
    for number, row in enumerate(rows, start=1):
        where = f"{source} row {number}"
        if number == 1:
            has_checks = row.get("role") not in (None, "")
            missing = [c for c in REQUIRED_COLUMNS if c not in row]
            if missing:
                raise ValueError(f"{source}: missing column(s) {', '.join(missing)} (is this a label export?)")
        missing = [c for c in REQUIRED_COLUMNS if c not in row]
        if missing:
            raise ValueError(f"{where}: missing {', '.join(missing)}")
        clip, step = _as_int(row["clip"], "clip", where), _as_int(row["step"], "step", where)
        la = shown.get((clip, step))
        if la is None:
            raise ValueError(f"{where}: clip {clip} step {step} is not a labelled action of study {study.id!r}")
        index = by_clip_step.get((clip, step))
        state = (_as_int(row["state_x"], "state_x", where), _as_int(row["state_y"], "state_y", where))
        action = _as_int(row["action"], "action", where)
        oracle = _as_bool(row["oracle_good"], "oracle_good", where)
        if state != la.state or action != la.action or oracle != la.oracle_good:
            raise ValueError(
                f"{where}: clip {clip} step {step} is state {state} action {action} oracle_good {oracle}, "
                f"but study {study.id!r} has {la.state} {la.action} {la.oracle_good} (labels from another study?)"
            )
        label = str(row["label"]).strip()
        if label not in DELTA_OF_LABEL:
            raise ValueError(f"{where}: label must be good, bad or not_sure, got {row['label']!r}")
        name = str(row["participant"])
        p = per_participant.setdefault(
            name,
            {
                "platform": str(row["platform"]),
                "synthetic": False,
                "debug": False,
                "labels": {},
                "answers": [],
                "checks": _row_checks(row, where) if has_checks else None,
            },
        )
        p["synthetic"] |= _as_bool(row["synthetic"], "synthetic", where) or row["platform"] == "synthetic"
        p["debug"] |= _as_bool(row["debug"], "debug", where) or row["platform"] == "debug"
        if any(a[:2] == (clip, step) for a in p["answers"]):
            raise ValueError(f"{where}: participant {name!r} labels clip {clip} step {step} twice")
        p["answers"].append((clip, step, label, _response_ms(row, where)))
        if index is not None:  # practice and catch answers only feed the quality flags
            p["labels"][index] = DELTA_OF_LABEL[label]

    # The quality flags of every participant the debug rule keeps, with the study's rules: the
    # same crowd and the same function as the server's dashboard and export.
    crowd = [name for name, p in per_participant.items() if has_checks and (include_debug or not p["debug"])]
    table = build_table(study, [per_participant[name]["checks"] for name in crowd],
                        [(i, *answer) for i, name in enumerate(crowd) for answer in per_participant[name]["answers"]])
    report = quality_flags(table, study.checks.quality)
    quality_excluded = {name: report.reasons[i] for i, name in enumerate(crowd)
                        if report.excluded[i] and not include_flagged}

    excluded = {"debug": 0, "incomplete": 0, "synthetic": 0}
    excluded_for_quality = 0
    excluded_by_flag = dict.fromkeys(study.checks.quality.exclude, 0)
    kept: list[tuple[str, dict]] = []
    for name, p in per_participant.items():
        if p["debug"] and not include_debug:
            excluded["debug"] += 1
        elif name in quality_excluded:
            excluded_for_quality += 1
            for flag in quality_excluded[name]:
                excluded_by_flag[flag] += 1
        elif len(p["labels"]) < len(actions) and not include_incomplete:
            excluded["incomplete"] += 1
        elif p["synthetic"] and exclude_synthetic:
            excluded["synthetic"] += 1
        else:
            kept.append((name, p))
    participant, action_index, delta = [], [], []
    for i, (_, p) in enumerate(kept):
        for index in sorted(p["labels"]):
            participant.append(i)
            action_index.append(index)
            delta.append(p["labels"][index])
    exclusions = {
        "rules": exclusion_rules(include_debug, include_incomplete, exclude_synthetic, len(actions),
                                 study.checks.quality.exclude, include_flagged, has_checks),
        "include_flagged": include_flagged,
        "quality_applied": has_checks,
        "include_debug": include_debug,
        "include_incomplete": include_incomplete,
        "exclude_synthetic": exclude_synthetic,
        "participants_seen": len(per_participant),
        "participants_excluded": excluded,
        "quality_excluded": excluded_for_quality,
        "quality_excluded_by_flag": excluded_by_flag,
        "quality_flagged": {flag: int(report.flags[flag].sum()) for flag in FLAGS},
        "participants_included": len(kept),
        "synthetic_included": sum(p["synthetic"] for _, p in kept),
        "debug_included": sum(p["debug"] for _, p in kept),
    }
    return LabelSet(
        participants=tuple(name for name, _ in kept),
        platforms=tuple(p["platform"] for _, p in kept),
        synthetic=tuple(bool(p["synthetic"]) for _, p in kept),
        participant=np.array(participant, dtype=np.int64),
        action_index=np.array(action_index, dtype=np.int64),
        delta=np.array(delta, dtype=np.int64),
        exclusions=exclusions,
    )


def _row_checks(row: Mapping, where: str) -> ParticipantChecks:
    """The check columns of an export row (comprehension attempts and pass, time on task)."""
    seconds = row.get("time_on_task_s")
    return ParticipantChecks(_as_int(row["comprehension_attempts"], "comprehension_attempts", where),
                             _as_bool(row["comprehension_passed"], "comprehension_passed", where),
                             float("nan") if seconds in (None, "") else float(seconds))


def _response_ms(row: Mapping, where: str) -> float:
    """The row's response time; NaN without the column (speeding is then not raised)."""
    return float("nan") if row.get("response_ms") in (None, "") else _as_int(row["response_ms"], "response_ms", where)


def read_label_file(path: str | Path) -> tuple[list[dict], str]:
    """Rows of a label export file (CSV or JSON Lines) and the file's SHA-256.

    The format is chosen by extension (``.csv``, ``.jsonl``/``.ndjson``/``.json``),
    else by content (a first character ``{`` means JSON Lines). Raises ValueError
    (one line) on a missing, unreadable or malformed file.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ValueError(f"labels file not found: {path}") from None
    except OSError as e:
        raise ValueError(f"cannot read labels file {path}: {e.strerror or e}") from None
    digest = hashlib.sha256(data).hexdigest()
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise ValueError(f"labels file {path} is not UTF-8 text") from None
    suffix = path.suffix.lower()
    is_jsonl = suffix in (".jsonl", ".ndjson", ".json") or (suffix != ".csv" and text.lstrip().startswith("{"))
    rows: list[dict] = []
    if is_jsonl:
        for number, line in enumerate(text.splitlines(), start=1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as e:
                raise ValueError(f"labels file {path} line {number} is not JSON: {e.msg}") from None
            if not isinstance(row, dict):
                raise ValueError(f"labels file {path} line {number} is not a JSON object")
            rows.append(row)
    else:
        reader = csv.DictReader(io.StringIO(text))
        if not reader.fieldnames:
            raise ValueError(f"labels file {path} is empty (no CSV header)")
        rows = [dict(r) for r in reader]
    if not rows:
        raise ValueError(f"labels file {path} has no label rows")
    return rows, digest


def rows_digest(rows: Sequence[Mapping]) -> str:
    """SHA-256 of the rows' canonical JSON (keys sorted, values as text), independent of row order."""
    canonical = sorted(json.dumps({k: str(v) for k, v in r.items()}, sort_keys=True) for r in rows)
    return hashlib.sha256("\n".join(canonical).encode()).hexdigest()


# --- the whole replay ------------------------------------------------------------------------


def replay_report(
    classifiers,
    labels: LabelSet,
    study: StudyDefinition,
    grid: int,
    features: str,
    seed: int = 0,
    n_resamples: int = BOOTSTRAP_RESAMPLES,
    ground_truth: str = "manhattan",
    crowd_resamples: int = CROWD_RESAMPLES,
    prediction: str = "argmax",
    jobs: int = 1,
) -> dict:
    """The content of replay.json without inputs/config/versions (added by the writer).

    Overall, per participant, per labelled action (clip × step; the paper's 12)
    and per grid cell (the state the action starts from), scored against
    ``ground_truth`` (:data:`pipeline.study.GROUND_TRUTHS`); then the ``baselines``
    (:mod:`pipeline.baselines`, ``crowd_resamples`` bootstrap resamples for the
    crowd-kit methods) and CLEAR's ``corrections``. ``prediction`` is the
    classifiers' CLEARConfig.prediction (draws seeded by ``seed``). ``jobs`` worker
    processes refit the crowd-kit baselines; the report does not depend on it.
    """
    actions = study.labelled_actions(ground_truth)
    if labels.delta.size == 0:
        raise ValueError("no labels left to replay after the exclusion rules: " + "; ".join(labels.exclusions["rules"]))
    states = np.array([la.state for la in actions], dtype=np.int64)[labels.action_index]
    action_ids = np.array([la.action for la in actions], dtype=np.int64)[labels.action_index]
    oracle = np.array([la.oracle_good for la in actions], dtype=bool)[labels.action_index]
    cells = sorted({la.state for la in actions})
    cell_of_action = np.array([cells.index(la.state) for la in actions], dtype=np.int64)
    groupings = {
        "overall": (np.zeros_like(labels.delta), 1),
        "participant": (labels.participant, len(labels.participants)),
        "action": (labels.action_index, len(actions)),
        "cell": (cell_of_action[labels.action_index], len(cells)),
        "participant_kind": (labels.participant * len(LABEL_KINDS) + label_kind(labels.delta, oracle),
                             len(labels.participants) * len(LABEL_KINDS)),
    }
    counts = replay_counts(classifiers, states, action_ids, labels.delta, oracle, groupings, grid, features,
                           prediction, seed)
    by_participant = counts["participant"].after  # (P, R, 6)
    field = {name: i for i, name in enumerate(COUNT_FIELDS)}
    votes = vote_table(labels.participant, labels.action_index, labels.delta, len(labels.participants), len(actions))
    compared = baselines(
        votes,
        np.array([la.oracle_good for la in actions], dtype=bool),
        [f"{la.clip}.{la.step}" for la in actions],
        labels.participants,
        by_participant[..., field["keep"]] + by_participant[..., field["invert"]],
        by_participant[..., field["correct_after"]],
        seed,
        n_resamples,
        crowd_resamples,
        jobs,
    )
    by_kind = counts["participant_kind"].after.reshape(len(labels.participants), len(LABEL_KINDS), -1, len(COUNT_FIELDS))
    kinds = np.bincount(label_kind(labels.delta, oracle), minlength=len(LABEL_KINDS))
    corrected = corrections(*(by_kind[..., field[f]] for f in ("keep", "invert", "discard", "add")), kinds, seed, n_resamples)
    overall = group_summaries(counts["overall"], seed, n_resamples)[0]
    per_participant = []
    for name, platform, synthetic, summary in zip(
        labels.participants, labels.platforms, labels.synthetic, group_summaries(counts["participant"], seed, n_resamples)
    ):
        per_participant.append({"participant": name, "platform": platform, "synthetic": synthetic, **summary})
    per_action = []
    for la, summary in zip(actions, group_summaries(counts["action"], seed, n_resamples)):
        per_action.append({**_action_fields(la), **summary})
    per_cell = [
        {"cell": list(cell), **summary} for cell, summary in zip(cells, group_summaries(counts["cell"], seed, n_resamples))
    ]
    return {
        "participants": len(labels.participants),
        "labels": int(labels.delta.size),
        "classifiers": int(counts["overall"].after.shape[1]),
        **overall,
        "exclusions": labels.exclusions,
        "per_participant": per_participant,
        "per_action": per_action,
        "per_cell": per_cell,
        "paper": PAPER_FIGURES,
        "ground_truth": ground_truth,
        "baselines": compared,
        "corrections": corrected,
        "label_independent": {**label_independence(labels, len(actions)), "prediction": prediction},
    }


def _action_fields(la: LabelledAction) -> dict:
    return {
        "clip": la.clip,
        "path": la.path,
        "step": la.step,
        "state": list(la.state),
        "action": la.action,
        "action_name": la.action_name,
        "next_state": list(la.next_state),
        "oracle_good": la.oracle_good,
        "told_good": la.told_good,
    }


# --- outputs --------------------------------------------------------------------------------

REPLAY_FORMAT = "clear-study-replay/1"

#: Files a replay directory holds; replay.json is written last.
REPLAY_FILES: tuple[str, ...] = ("replay.md", "grid.svg", "grid.png", "actions.png", "replay.json")

def definitions(ground_truth: str) -> dict[str, str]:
    """What each figure of replay.json means, with ``ground_truth``'s definition of a correct label."""
    return {
        "correct": f"a label is correct iff it agrees with the true-goal oracle under ground truth "
        f"'{ground_truth}': {GROUND_TRUTH_TEXT[ground_truth]}",
        "accuracy_before": "correct labels / labels that are not 'not sure'",
        "accuracy_after": "correct feedback / (classifier x label) instances kept or inverted; an inverted label counts as its opposite",
        "accuracy_added": "ADD instances whose sign (+ rise, - fall) agrees with the oracle / ADD instances",
        "rates": "instances of each decision / all (classifier x label) instances",
        "ci95": "95% percentile bootstrap over the classifiers (whole classifiers resampled, counts pooled)",
        "classifier_range95": "2.5th-97.5th percentile of the per-classifier values",
        "baselines": "accuracy of the feedback a learner receives from each method on the same labels; ci95 is a "
        "percentile bootstrap over participants (CLEAR's: over participants and classifiers jointly)",
        "corrections": "of the correct (and of the wrong) labels' classifier x label instances, the share CLEAR keeps, "
        "inverts and discards; net_wrong_to_right = wrong labels inverted - correct labels inverted",
    }


def label_independence(labels: LabelSet, n_actions: int) -> dict:
    """Whether this label set's discard rate and accuracy after filtering are fixed by the classifiers alone.

    Under Section III's rule a label's decision depends on (state, action, sign of Δ)
    and the classifier, and a kept or inverted label passes sign(pred_s), whatever Δ
    was. So the discard rate depends on the labels only through how many labels each
    labelled action has, and the accuracy after filtering only through how many of
    them are not "not sure". When those counts are equal across the labelled actions
    they cancel, and any label set with the same counts gives the same two figures.
    """
    per_action = np.bincount(labels.action_index, minlength=n_actions)
    answered = np.bincount(labels.action_index[labels.delta != 0], minlength=n_actions)
    return {
        "holds": bool(per_action.size and (per_action == per_action[0]).all() and (answered == answered[0]).all()),
        "labels_per_action": per_action.tolist(),
        "answered_per_action": answered.tolist(),
    }


def full_report(report: dict, inputs: dict, config: dict, versions: dict) -> dict:
    """replay.json: the headline figures first, then groups, then inputs, config and versions."""
    head = ("counts", "rates", "accuracy_before", "accuracy_after", "accuracy_added", "ci95", "classifier_range95",
            "instances", "participants", "labels", "classifiers", "exclusions", "paper", "ground_truth",
            "baselines", "corrections", "label_independent")  # fmt: skip
    out = {"format": REPLAY_FORMAT}
    out.update({k: report[k] for k in head})
    out["definitions"] = definitions(report["ground_truth"])
    out.update({k: report[k] for k in ("per_participant", "per_action", "per_cell")})
    out.update({"inputs": inputs, "config": config, "versions": versions})
    return out


def ground_truth_markdown(study: StudyDefinition, ground_truth: str = "manhattan") -> str:
    """The study's labelled actions under every named ground truth, and the told-goal oracle, as markdown.

    The told-goal column and the agreement count use ``ground_truth``.
    """
    told = study.told_object.name
    by_truth = {gt: study.labelled_actions(gt) for gt in GROUND_TRUTHS}
    rows = [
        "| clip | path | step | state | action | next state | "
        + " | ".join(f"true goal, {gt}" for gt in GROUND_TRUTHS)
        + f" | {study.told_goal} ({told}), {ground_truth} |",
        "|---:|---|---:|---|---|---|" + "---|" * (len(GROUND_TRUTHS) + 1),
    ]
    chosen = by_truth[ground_truth]
    for j, a in enumerate(chosen):
        rows.append(
            f"| {a.clip} | {a.path} | {a.step} | ({a.state[0]}, {a.state[1]}) | {a.action_name} | "
            f"({a.next_state[0]}, {a.next_state[1]}) | "
            + " | ".join("good" if by_truth[gt][j].oracle_good else "bad" for gt in GROUND_TRUTHS)
            + f" | {'good' if a.told_good else 'bad'} |"
        )
    agree = sum(a.oracle_good == a.told_good for a in chosen)
    rows += [""] + [f"- **{gt}**: {GROUND_TRUTH_TEXT[gt]}." for gt in GROUND_TRUTHS]
    rows += ["", f"Under {ground_truth}, a participant labelling perfectly toward the {told} is right on "
             f"{agree} of {len(chosen)}."]
    return "\n".join(rows)


def baselines_markdown(report: dict) -> str:
    """The baselines table and CLEAR's corrections of replay.md (also shown on the dashboard)."""
    lines = [
        "| method | accuracy | 95% CI | answers | over |",
        "|---|---:|---|---:|---|",
    ]
    for name in BASELINES:
        b = report["baselines"][name]
        extra = f"; {b['ties']} tied" if b.get("ties") else ""
        extra += f"; {b['error']}" if b.get("error") else ""
        lines.append(f"| {BASELINE_NAMES[name]} | {_pct(b['accuracy'])} | {_ci(b['ci95'])} | {b['answers']:,}{extra} | {b['unit']} |")
    c = report["corrections"]
    lines += [
        "",
        "Ties in the majority vote (as many good as bad labels) give no answer and are left out of its accuracy. "
        "Intervals: percentile bootstrap over participants "
        f"({report['baselines']['dawid_skene']['resamples']} resamples for the crowd-kit methods, which are refitted "
        "each time); CLEAR's resamples participants and classifiers jointly.",
        "",
        "### What CLEAR did to right and wrong labels (classifier × label instances)",
        "",
        "| labels | count | kept | inverted | discarded |",
        "|---|---:|---|---|---|",
    ]
    for kind in ("correct", "wrong"):
        e = c[f"{kind}_labels"]
        lines.append(
            f"| {kind} | {e['labels']} | " + " | ".join(
                f"{_pct(e[d])} {_ci(e['ci95'][d])}" for d in ("keep", "invert", "discard")) + " |"
        )
    ns = c["not_sure_labels"]
    net = c["net_wrong_to_right"]
    lines += [
        "",
        f"\"Not sure\" labels: {ns['labels']} (added {_pct(ns['add'])}, discarded {_pct(ns['discard'])}).",
        f"Net turned from wrong to right (wrong labels inverted minus right labels inverted): {net['instances']:,} "
        f"instances, {net['per_classifier']:.2f} labels per classifier (95% CI "
        + ("n/a" if net["ci95"][0] is None else f"[{net['ci95'][0]:.2f}, {net['ci95'][1]:.2f}]") + ").",
    ]
    return "\n".join(lines)


def label_independence_markdown(report: dict) -> str:
    """replay.md's statement of what CLEAR's figures depend on, with this label set's condition."""
    li = report["label_independent"]
    verdict = (
        "It holds for these labels: every labelled action has "
        f"{li['labels_per_action'][0]} labels, {li['answered_per_action'][0]} of them good or bad."
        if li["holds"]
        else "It does not hold exactly for these labels: the labelled actions have unequal numbers of labels "
        f"({li['labels_per_action']}) or of good/bad answers ({li['answered_per_action']}), which weight the "
        "classifiers' per-action figures."
    )
    if li.get("prediction") == "sample":
        verdict += (
            " These classifiers draw pred_s (prediction 'sample'): each (classifier, label) instance has its own "
            "seeded draw, which does not depend on the label, so the statement holds exactly for label sets with the "
            "same participants-by-actions layout and the same seed, and otherwise in expectation."
        )
    return "\n".join([
        "Under Section III's rule, CLEAR's decision on a label depends only on the labelled action (state, action), "
        "the sign of the label and the classifier; a kept or an inverted label both pass the sign of the "
        "classifier's prediction, whatever the participant answered. So the **discard rate** and the **accuracy "
        "of the kept or inverted feedback** depend only on the classifiers' predictions for the labelled actions "
        "and on how many labels (and how many good-or-bad labels) each action has, not on what the participants "
        "answered: all-good, all-bad or perfect labels give the same two figures. " + verdict,
        "",
        "For the paper's evaluation this means that its 57.5% -> 65% and 28.5% discarded measure the pretrained "
        "classifiers against the ground truth on the 12 labelled actions, not CLEAR's ability to tell right from "
        "wrong human feedback: the same 65% would have followed from any 10 complete sessions. The figures that do "
        "depend on the labels are the split between kept and inverted and the corrections above.",
    ])


def _pct(value: float | None, digits: int = 1) -> str:
    return "n/a" if value is None else f"{100 * value:.{digits}f}%"


def _ci(pair) -> str:
    low, high = pair
    return "n/a" if low is None or high is None else f"[{100 * low:.1f}, {100 * high:.1f}]"


def replay_markdown(report: dict, study: StudyDefinition | None = None) -> str:
    """replay.md: a readable report with the paper's figures beside ours."""
    paper = report["paper"]
    counts, rates = report["counts"], report["rates"]
    passed = counts["keep"] + counts["invert"]
    lines = [
        "# CLEAR replay of the collected labels",
        "",
        f"{report['participants']} participants, {report['labels']} labels, {report['classifiers']} pretrained "
        f"classifiers: {report['instances']:,} (classifier × label) instances.",
        "",
        "## Our figures beside the paper's (Section V-B)",
        "",
        "| | paper | ours | 95% CI over classifiers |",
        "|---|---:|---:|---|",
        f"| participants × labels | {paper['participants']} × 12 = {paper['labels']} | {report['participants']} participants, {report['labels']} labels | |",
        f"| instances (labels × classifiers) | {paper['instances']:,} | {report['instances']:,} | |",
        f"| kept or inverted | {paper['kept']:,} ({_pct(paper['kept'] / paper['instances'])}) | {passed:,} ({_pct(rates['kept_or_inverted'])}) | {_ci(report['ci95']['kept_or_inverted'])} |",
        f"| of which kept | | {counts['keep']:,} ({_pct(rates['keep'])}) | {_ci(report['ci95']['keep'])} |",
        f"| of which inverted | | {counts['invert']:,} ({_pct(rates['invert'])}) | {_ci(report['ci95']['invert'])} |",
        f"| discarded | {paper['discarded']:,} ({_pct(paper['discarded'] / paper['instances'])}) | {counts['discard']:,} ({_pct(rates['discard'])}) | {_ci(report['ci95']['discard'])} |",
        f"| added (not sure) | | {counts['add']:,} ({_pct(rates['add'])}) | {_ci(report['ci95']['add'])} |",
        f"| accuracy before filtering | {_pct(paper['accuracy_before'])} | {_pct(report['accuracy_before'])} | (does not depend on the classifiers) |",
        f"| accuracy of kept or inverted feedback | {_pct(paper['accuracy_after'])} | {_pct(report['accuracy_after'])} | {_ci(report['ci95']['accuracy_after'])} |",
        "",
        "The paper's \"kept\" (8,580 of 12,000) is read as kept or inverted: it reports no inverted count and "
        "8,580 + 3,420 = 12,000.",
        f"One classifier alone gives an accuracy after filtering in {_ci(report['classifier_range95']['accuracy_after'])} "
        "(2.5th-97.5th percentile over the classifiers).",
        "",
        f"Ground truth: **{report['ground_truth']}** ({GROUND_TRUTH_TEXT[report['ground_truth']]}).",
        "",
        "## CLEAR beside the baselines, on the same labels",
        "",
        baselines_markdown(report),
        "",
        "## What the accuracy after filtering depends on",
        "",
        label_independence_markdown(report),
        "",
        "## Definitions",
        "",
        *[f"- **{k}**: {v}." for k, v in definitions(report["ground_truth"]).items()],
        "",
        "## Exclusion rules",
        "",
        *[f"- {rule}" for rule in report["exclusions"]["rules"]],
        "",
        f"Participants seen {report['exclusions']['participants_seen']}, included "
        f"{report['exclusions']['participants_included']} (synthetic {report['exclusions']['synthetic_included']}, "
        f"debug {report['exclusions']['debug_included']}); excluded: "
        + ", ".join(f"{k} {v}" for k, v in report["exclusions"]["participants_excluded"].items())
        + ", for quality flags " + str(report["exclusions"]["quality_excluded"])
        + "".join(f" ({k} {v})" for k, v in report["exclusions"]["quality_excluded_by_flag"].items() if v)
        + ".",
        "",
        "## Per labelled action",
        "",
        "| clip | step | state | action | next | true goal | told goal | labels | before | kept | inverted | discarded | added | after | 95% CI |",
        "|---:|---:|---|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for a in report["per_action"]:
        lines.append(
            f"| {a['clip']} | {a['step']} | ({a['state'][0]}, {a['state'][1]}) | {a['action_name']} | "
            f"({a['next_state'][0]}, {a['next_state'][1]}) | {'good' if a['oracle_good'] else 'bad'} | "
            f"{'good' if a['told_good'] else 'bad'} | {a['labels']} | {_pct(a['accuracy_before'])} | "
            f"{_pct(a['rates']['keep'])} | {_pct(a['rates']['invert'])} | {_pct(a['rates']['discard'])} | "
            f"{_pct(a['rates']['add'])} | {_pct(a['accuracy_after'])} | {_ci(a['ci95']['accuracy_after'])} |"
        )
    lines += [
        "",
        "## Per grid cell (the state an action starts from)",
        "",
        "| cell | labels | before | after | 95% CI | discarded |",
        "|---|---:|---:|---:|---|---:|",
    ]
    for c in report["per_cell"]:
        lines.append(
            f"| ({c['cell'][0]}, {c['cell'][1]}) | {c['labels']} | {_pct(c['accuracy_before'])} | "
            f"{_pct(c['accuracy_after'])} | {_ci(c['ci95']['accuracy_after'])} | {_pct(c['rates']['discard'])} |"
        )
    lines += [
        "",
        "## Per participant",
        "",
        "| participant | platform | synthetic | labels | before | after | 95% CI | discarded |",
        "|---|---|---|---:|---:|---:|---|---:|",
    ]
    for p in report["per_participant"]:
        lines.append(
            f"| {p['participant']} | {p['platform']} | {'yes' if p['synthetic'] else 'no'} | {p['labels']} | "
            f"{_pct(p['accuracy_before'])} | {_pct(p['accuracy_after'])} | {_ci(p['ci95']['accuracy_after'])} | "
            f"{_pct(p['rates']['discard'])} |"
        )
    if study is not None:
        lines += ["", "## Ground truth of the labelled actions", "", ground_truth_markdown(study, report["ground_truth"])]
    inputs = report.get("inputs", {})
    if inputs:
        lines += ["", "## Inputs", ""] + [f"- {k}: `{v}`" for k, v in inputs.items()]
    return "\n".join(lines) + "\n"


def _cell_values(report: dict, grid: int, key: str) -> np.ndarray:
    """``(grid, grid)`` array indexed ``[y, x]`` of a per-cell statistic, NaN where no label starts."""
    values = np.full((grid, grid), np.nan)
    for c in report["per_cell"]:
        v = c[key]
        values[c["cell"][1], c["cell"][0]] = np.nan if v is None else v
    return values


def _accuracy_colour(value: float) -> str:
    """Red (0) through yellow (0.5) to green (1), as #rrggbb."""
    value = min(1.0, max(0.0, value))
    red = 220 if value < 0.5 else int(220 - (value - 0.5) * 2 * 180)
    green = int(60 + value * 2 * 140) if value < 0.5 else 200
    return f"#{red:02x}{green:02x}50"


def grid_svg(report: dict, study: StudyDefinition, cell_px: int = 64) -> str:
    """An inline SVG of the study grid: per cell, accuracy before → after, coloured by after.

    y grows upward (N = +y) as in the study definition. The true goal is outlined in
    the goal object's colour, the distractor in the distractor's, the start dashed.
    """
    from html import escape

    n = study.grid_size
    size = n * cell_px
    by_cell = {tuple(c["cell"]): c for c in report["per_cell"]}

    def rgb(obj) -> str:
        r, g, b, _ = obj.rgba
        return f"#{int(r * 255):02x}{int(g * 255):02x}{int(b * 255):02x}"

    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {size + 2} {size + 2}" width="{size + 2}" '
        f'height="{size + 2}" role="img" aria-label="accuracy before and after CLEAR per grid cell">'
    ]
    for x in range(n):
        for y in range(n):
            left, top = 1 + x * cell_px, 1 + (n - 1 - y) * cell_px
            c = by_cell.get((x, y))
            fill = "#eeeeee" if c is None or c["accuracy_after"] is None else _accuracy_colour(c["accuracy_after"])
            title = f"({x}, {y})"
            if c is not None:
                title += (
                    f": {c['labels']} labels, before {_pct(c['accuracy_before'])}, after {_pct(c['accuracy_after'])} "
                    f"(95% CI {_ci(c['ci95']['accuracy_after'])}), discarded {_pct(c['rates']['discard'])}"
                )
            parts.append(
                f'<rect x="{left}" y="{top}" width="{cell_px}" height="{cell_px}" fill="{fill}" stroke="#999">'
                f"<title>{escape(title)}</title></rect>"
            )
            parts.append(
                f'<text x="{left + 3}" y="{top + 11}" font-size="9" fill="#555">{x},{y}</text>'
            )
            if c is not None:
                parts.append(
                    f'<text x="{left + cell_px / 2}" y="{top + cell_px / 2}" font-size="11" text-anchor="middle">'
                    f"{escape(_pct(c['accuracy_before'], 0))}</text>"
                    f'<text x="{left + cell_px / 2}" y="{top + cell_px / 2 + 15}" font-size="12" font-weight="bold" '
                    f'text-anchor="middle">→ {escape(_pct(c["accuracy_after"], 0))}</text>'
                )
    marks = [(study.goal, rgb(study.objects["goal"]), "", "true goal"),
             (study.distractor, rgb(study.objects["distractor"]), "", "distractor"),
             (study.start, "#333333", ' stroke-dasharray="4 3"', "start")]  # fmt: skip
    for (x, y), colour, dash, name in marks:
        left, top = 1 + x * cell_px, 1 + (n - 1 - y) * cell_px
        parts.append(
            f'<rect x="{left + 2}" y="{top + 2}" width="{cell_px - 4}" height="{cell_px - 4}" fill="none" '
            f'stroke="{colour}" stroke-width="3"{dash}><title>{escape(name)} ({x}, {y})</title></rect>'
        )
        if name != "start":
            parts.append(
                f'<text x="{left + cell_px / 2}" y="{top + cell_px / 2 + 4}" font-size="10" text-anchor="middle" '
                f'fill="{colour}">{escape(name)}</text>'
            )
    parts.append("</svg>")
    return "".join(parts)


def _figure():
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    return Figure


def _png(fig) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", metadata={"Software": None})
    return buffer.getvalue()


def grid_png(report: dict, study: StudyDefinition) -> bytes:
    """Two 6×6 heat maps: accuracy before and after filtering per cell (the state an action starts from)."""
    Figure = _figure()
    n = study.grid_size
    fig = Figure(figsize=(9.0, 4.4), dpi=100)
    axes = fig.subplots(1, 2)
    for ax, key, title in zip(axes, ("accuracy_before", "accuracy_after"), ("before filtering", "kept or inverted")):
        values = _cell_values(report, n, key)
        image = ax.imshow(np.ma.masked_invalid(values), origin="lower", cmap="RdYlGn", vmin=0, vmax=1)
        for y in range(n):
            for x in range(n):
                if np.isfinite(values[y, x]):
                    ax.text(x, y, f"{100 * values[y, x]:.0f}%", ha="center", va="center", fontsize=8)
        for (x, y), colour, label in ((study.goal, "red", "goal"), (study.distractor, "blue", "distractor")):
            ax.add_patch(_square(x, y, colour))
            ax.text(x, y - 0.38, label, ha="center", va="center", fontsize=6, color=colour)
        ax.set_xticks(range(n))
        ax.set_yticks(range(n))
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_title(f"Accuracy {title}")
    fig.colorbar(image, ax=axes, fraction=0.03)
    return _png(fig)


def _square(x: int, y: int, colour: str):
    from matplotlib.patches import Rectangle

    return Rectangle((x - 0.5, y - 0.5), 1, 1, fill=False, edgecolor=colour, linewidth=2)


def actions_png(report: dict) -> bytes:
    """Bars per labelled action: accuracy before and after filtering (95% CI over classifiers), discard rate."""
    Figure = _figure()
    actions = report["per_action"]
    fig = Figure(figsize=(10.0, 4.2), dpi=100)
    ax = fig.subplots()
    xs = np.arange(len(actions))
    before = [np.nan if a["accuracy_before"] is None else a["accuracy_before"] for a in actions]
    after = [np.nan if a["accuracy_after"] is None else a["accuracy_after"] for a in actions]
    low = [a["ci95"]["accuracy_after"][0] for a in actions]
    high = [a["ci95"]["accuracy_after"][1] for a in actions]
    err = np.array(
        [[0 if lo is None or np.isnan(v) else v - lo for v, lo in zip(after, low)],
         [0 if hi is None or np.isnan(v) else hi - v for v, hi in zip(after, high)]]
    )  # fmt: skip
    ax.bar(xs - 0.27, before, 0.27, label="before filtering")
    ax.bar(xs, after, 0.27, yerr=err, capsize=2, label="kept or inverted (95% CI)")
    ax.bar(xs + 0.27, [a["rates"]["discard"] or 0 for a in actions], 0.27, label="discard rate", color="#999999")
    ax.set_xticks(xs)
    ax.set_xticklabels(
        [f"{a['clip']}.{a['step']} ({a['state'][0]},{a['state'][1]}) {a['action_name']}\n"
         f"{'good' if a['oracle_good'] else 'bad'}" for a in actions],
        fontsize=7,
    )  # fmt: skip
    ax.set_ylim(0, 1)
    ax.set_ylabel("fraction")
    ax.set_title("Per labelled action (clip.step, state, action, true-goal oracle)")
    ax.legend(fontsize="small", loc="upper right")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return _png(fig)


def write_replay(report: dict, study: StudyDefinition, out: str | Path) -> dict:
    """Write :data:`REPLAY_FILES` into ``out`` (replay.json last); ``report`` is :func:`full_report`'s."""
    from pipeline.experiment import check_writable, json_bytes, write_atomic

    out = Path(out)
    check_writable(out)
    write_atomic(out / "replay.md", replay_markdown(report, study).encode())
    write_atomic(out / "grid.svg", grid_svg(report, study).encode())
    write_atomic(out / "grid.png", grid_png(report, study))
    write_atomic(out / "actions.png", actions_png(report))
    write_atomic(out / "replay.json", json_bytes(report))
    return report
