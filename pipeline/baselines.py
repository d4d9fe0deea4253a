"""What a learner would be told by each method, on the replay's labels: CLEAR beside its baselines.

Every method sees the same included labels (the replay's exclusion rules applied) and
is scored against the same ground truth (:func:`pipeline.study.move_is_correct`).

- ``raw``: every label as given; accuracy = correct labels / labels that are not
  "not sure" (the replay's accuracy before filtering).
- ``majority``: one answer per labelled action, the majority of its good/bad labels;
  a tie (as many good as bad) gives no answer, is counted in ``ties`` and is left out
  of the accuracy. Accuracy = correct answers / answered labelled actions.
- ``dawid_skene`` and ``mace``: crowd-kit's ``DawidSkene`` and ``MACE`` fitted to the
  tidy table ``task, worker, label`` (task = labelled action ``clip.step``, worker =
  participant, label ``good``/``bad``; "not sure" is no answer). Accuracy as for the
  majority, over the labelled actions the method answers. MACE is crowd-kit's class
  with its E-step replaced by :func:`mace_e_step` (log space; see :func:`log_space_mace`
  for the two crowd-kit 1.4.2 faults it works around).
- ``clear``: the replay's accuracy of the kept or inverted feedback, over (classifier ×
  label) instances.

95% CIs are percentile bootstraps over participants (whole participants resampled,
seeded): the population a study samples is its participants. CLEAR's also resamples
the classifiers in each resample (independently), because its figure varies with both.
The crowd-kit methods are refitted on every resample, so they take their own, smaller
number of resamples; the refits run in parallel (``jobs``) on draws made up front from
one seeded stream, so the figures do not depend on ``jobs``.

:func:`corrections` splits CLEAR's decisions by whether the label was right: the
figures that, unlike CLEAR's accuracy, depend on what participants answered.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.special import logsumexp

from pipeline.experiment import default_jobs as default_jobs  # the crowd-kit refits use the sweep's
from pipeline.stats import bootstrap_weights, joint_bootstrap_sums, nan_quantiles, ratio

if TYPE_CHECKING:
    from crowdkit.aggregation import MACE

#: The methods compared, in the order tables show them.
BASELINES: tuple[str, ...] = ("raw", "majority", "dawid_skene", "mace", "clear")

#: One line per method for the tables.
BASELINE_NAMES: dict[str, str] = {
    "raw": "raw labels",
    "majority": "majority vote per labelled action",
    "dawid_skene": "Dawid-Skene (crowd-kit)",
    "mace": "MACE (crowd-kit)",
    "glad": "GLAD (crowd-kit)",
    "clear": "CLEAR (kept or inverted feedback)",
}

#: Resamples of the participant bootstrap for the crowd-kit methods (each refits the model).
CROWD_RESAMPLES = 100

#: crowd-kit MACE restarts. Its default is 10, but crowd-kit 1.4.2 starts every restart
#: from the same ``random_state`` (``MACE._initialize`` reseeds each time), so 10 restarts
#: fit the same model 10 times; one gives the same answers at a tenth of the cost (tested).
MACE_RESTARTS = 1

CONFIDENCE = 0.95

#: What a crowd-kit fit raises when its numerics break down on the data (reported, not raised).
CROWD_KIT_FAILURES = (ValueError, ArithmeticError, IndexError, KeyError)


def _interval(samples: np.ndarray) -> list[float | None]:
    """The central 95% percentile interval of bootstrap ``samples`` ``(B,)``; None where undefined in most."""
    samples = np.asarray(samples, dtype=np.float64)
    if samples.size == 0 or np.isfinite(samples).mean() <= 0.5:
        return [None, None]
    alpha = (1.0 - CONFIDENCE) / 2.0
    low, high = nan_quantiles(samples[None, :], [alpha, 1.0 - alpha])[:, 0]
    return [float(low), float(high)]


def _none_if_nan(value: float | np.ndarray) -> float | None:
    """``value`` (a number or a 0-d array) as a float, None for NaN."""
    return None if value != value else float(value)


def vote_table(participant: np.ndarray, action_index: np.ndarray, delta: np.ndarray,
               n_participants: int, n_actions: int) -> np.ndarray:
    """``(P, A)`` int: each participant's label on each labelled action (+1 good, -1 bad, 0 none or not sure)."""
    votes = np.zeros((n_participants, n_actions), dtype=np.int64)
    votes[np.asarray(participant), np.asarray(action_index)] = np.asarray(delta)
    return votes


def majority_answers(votes: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """``(A,)`` or ``(B, A)`` int: the majority answer per labelled action, +1, -1 or 0 (tie or no label).

    ``votes`` is :func:`vote_table`'s ``(P, A)``; ``weights`` ``(P, B)`` counts each
    participant's draws per bootstrap resample (None: everyone once).
    """
    totals = votes.sum(axis=0) if weights is None else weights.T @ votes
    answers: np.ndarray = np.sign(totals).astype(np.int64)
    return answers


def _answer_accuracy(answers: np.ndarray, oracle: np.ndarray) -> np.ndarray:
    """Correct answers / answers along the last axis; ``answers`` in {+1, -1, 0 = none}."""
    answered = answers != 0
    correct = answered & ((answers > 0) == oracle)
    return ratio(correct.sum(axis=-1), answered.sum(axis=-1))


def raw_baseline(votes: np.ndarray, oracle: np.ndarray, weights: np.ndarray) -> dict[str, Any]:
    """The raw labels' accuracy and its participant-bootstrap CI; ``weights`` ``(P, B)``."""
    labelled = (votes != 0).sum(axis=1)
    correct = ((votes != 0) & ((votes > 0) == oracle[None, :])).sum(axis=1)
    return {
        "accuracy": _none_if_nan(ratio(correct.sum(), labelled.sum())),
        "ci95": _interval(ratio(correct @ weights, labelled @ weights)),
        "unit": "labels",
        "answers": int(labelled.sum()),
    }


def majority_baseline(votes: np.ndarray, oracle: np.ndarray, weights: np.ndarray) -> dict[str, Any]:
    """Majority vote per labelled action, ties withheld; CI over ``weights`` ``(P, B)``."""
    answers = majority_answers(votes)
    labelled = (votes != 0).any(axis=0)
    return {
        "accuracy": _none_if_nan(_answer_accuracy(answers, oracle)),
        "ci95": _interval(_answer_accuracy(majority_answers(votes, weights), oracle[None, :])),
        "unit": "labelled actions",
        "answers": int((answers != 0).sum()),
        "ties": int((labelled & (answers == 0)).sum()),
        "unlabelled": int((~labelled).sum()),
    }


def mace_e_step(spamming: np.ndarray, thetas: np.ndarray, tasks: np.ndarray, workers: np.ndarray,
                labels: np.ndarray, n_tasks: int) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """MACE's E-step (Hovy et al. 2013) in log space, over integer-coded annotations.

    ``spamming`` ``(W, 2)`` holds each worker's P(spamming), P(knowing); ``thetas``
    ``(W, L)`` each worker's label distribution when spamming; ``tasks``, ``workers``,
    ``labels`` ``(n,)`` code the annotations. Annotation i, given the true label l, has
    probability ``f_i(l) = spamming[w, 0] * thetas[w, l_i] + spamming[w, 1] * [l_i == l]``,
    and a task's joint is ``prod_i f_i(l) / L``: crowd-kit's own formulas, but the
    product is a sum of logs, normalised per task with logsumexp, so it cannot underflow.

    Returns the log marginal likelihood (sum over tasks, nats; exact, where crowd-kit adds
    1e-8 inside the log to survive its underflowed 0; fit() uses it only to rank
    restarts); the posterior of each
    task's true label ``(T, L)`` (rows sum to 1); the expected spamming-label counts
    ``(W, L)``; and the expected (spamming, knowing) counts ``(W, 2)``. The last two are
    indexed by worker and label code, the order of ``spamming`` and ``thetas``.
    """
    n_workers, n_labels = thetas.shape
    spam = spamming[workers, 0] * thetas[workers, labels]  # (n,)
    know = spamming[workers, 1]
    f = spam[:, None] + know[:, None] * (labels[:, None] == np.arange(n_labels))  # (n, L)
    log_joint = np.stack([np.bincount(tasks, np.log(f[:, k]), n_tasks) for k in range(n_labels)], axis=1)
    log_joint -= np.log(n_labels)
    log_marginal = logsumexp(log_joint, axis=1)  # (T,)
    posterior = np.exp(log_joint - log_marginal[:, None])
    # P(annotation i was spam | data) = spam_i * sum_l posterior[t_i, l] / f_i(l)
    spammed = spam * (posterior[tasks] / f).sum(axis=1)
    knew = posterior[tasks, labels] * know / (spam + know)
    strategy = np.bincount(workers * n_labels + labels, spammed, n_workers * n_labels).reshape(n_workers, n_labels)
    knowing = np.stack([np.bincount(workers, spammed, n_workers), np.bincount(workers, knew, n_workers)], axis=1)
    return float(log_marginal.sum()), posterior, strategy, knowing


@functools.cache
def log_space_mace() -> type[MACE]:
    """crowd-kit's ``MACE`` class with its E-step replaced by :func:`mace_e_step`.

    Built on first use because importing crowd-kit takes a second or more. crowd-kit
    1.4.2's ``MACE._e_step`` has two faults that this works around; its initialisation,
    variational M-step, restarts and decoding are used as they are:

    - **Underflow.** It multiplies every annotation's probability of a task in
      probability space (``groupby("task").prod()``). With thousands of workers per task
      the product underflows to 0, the posterior becomes 0/0 and the fit ends in NaN
      ("Encountered all NA values"), whatever its parameters: no smoothing or prior keeps
      a product of 10,000 factors below 1 away from 0. Here it is a sum of logs.
    - **Misaligned counts.** Its expected spamming-label counts come from
      ``groupby(["worker", "label"]).unstack()``, sorted by worker and label *name*,
      while its ``thetas_`` rows and columns are in order of first appearance
      (``pd.factorize``); the M-step pairs them by position. Unless the table lists
      workers in sorted order and its first label is the alphabetically first, each
      worker receives another worker's counts. Here counts are indexed by code.

    On a table where neither fault bites (few workers per task, workers and labels first
    seen in sorted order) the answers and probabilities equal crowd-kit's own (tested).
    """
    import pandas as pd
    from crowdkit.aggregation import MACE

    class LogSpaceMACE(MACE):
        def _e_step(self, annotation: pd.DataFrame, task_names: pd.Index, worker_names: pd.Index, label_names: pd.Index,
                    tasks: np.ndarray, workers: np.ndarray, labels: np.ndarray
                    ) -> tuple[float, pd.DataFrame, pd.DataFrame, pd.DataFrame]:
            log_likelihood, posterior, strategy, knowing = mace_e_step(
                self.spamming_, self.thetas_, np.asarray(tasks), np.asarray(workers), np.asarray(labels),
                len(task_names))
            # fit() only normalises the gold-label marginals per task, so the posterior serves as them
            return (log_likelihood,
                    pd.DataFrame(posterior, index=task_names, columns=label_names),
                    pd.DataFrame(strategy, index=worker_names, columns=label_names),
                    pd.DataFrame(knowing, index=worker_names,
                                 columns=["knowing_expected_count_0", "knowing_expected_count_1"]))

    return LogSpaceMACE


def crowd_kit_answers(method: str, votes: np.ndarray, tasks: Sequence[str], workers: Sequence[str],
                      seed: int) -> np.ndarray:
    """``(A,)`` int: crowd-kit ``method``'s answer per labelled action (+1, -1, 0 = no answer).

    ``method``: ``dawid_skene``, ``mace`` or ``glad`` (the filter benchmark's fifth baseline;
    :data:`BASELINES`, the replay's, leaves it out).

    The model is fitted to the tidy table ``task, worker, label`` of the non-zero
    ``votes`` ``(P, A)``; ``tasks`` ``(A,)`` and ``workers`` ``(P,)`` name them.
    """
    import pandas as pd
    from crowdkit.aggregation import GLAD, DawidSkene

    p, a = np.nonzero(votes)
    table = pd.DataFrame({
        "task": np.asarray(tasks, dtype=object)[a],
        "worker": np.asarray(workers, dtype=object)[p],
        "label": np.where(votes[p, a] > 0, "good", "bad"),
    })
    if table.empty:
        return np.zeros(votes.shape[1], dtype=np.int64)
    model: DawidSkene | GLAD | MACE
    if method == "dawid_skene":
        model = DawidSkene(n_iter=100)
    elif method == "glad":  # Whitehill et al. 2009: each worker's skill and each task's difficulty
        model = GLAD(n_iter=100)
    else:
        model = log_space_mace()(n_restarts=MACE_RESTARTS, random_state=seed)
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        # crowd-kit's own numerics warnings; a fit that breaks down raises below instead
        warnings.simplefilter("ignore", RuntimeWarning)
        predicted = model.fit_predict(table)
    by_task = {t: (1 if label == "good" else -1) for t, label in predicted.items()}
    return np.array([by_task.get(t, 0) for t in tasks], dtype=np.int64)


def _resample_accuracy(method: str, votes: np.ndarray, oracle: np.ndarray, tasks: Sequence[str],
                       workers: Sequence[str], drawn: np.ndarray, seed: int) -> np.ndarray:
    """The accuracy of ``method`` refitted on the participants ``drawn`` ``(P,)`` against each ``oracle``
    ``(..., A)``: shape ``oracle.shape[:-1]``, NaN if the fit breaks down. A participant drawn twice is two workers.
    """
    names = [f"{workers[i]}#{k}" for k, i in enumerate(drawn)]
    try:
        return np.asarray(_answer_accuracy(crowd_kit_answers(method, votes[drawn], tasks, names, seed), oracle))
    except CROWD_KIT_FAILURES:
        return np.full(np.shape(oracle)[:-1], np.nan)  # counts as undefined in the interval


def crowd_kit_baseline(method: str, votes: np.ndarray, oracle: np.ndarray, tasks: Sequence[str],
                       workers: Sequence[str], seed: int, n_resamples: int, jobs: int = 1) -> dict[str, Any]:
    """A crowd-kit method's accuracy over labelled actions and its participant-bootstrap CI.

    Each resample draws participants with replacement and refits; a participant drawn
    twice is two workers. Resamples with the same multiset of label rows (participants
    who answered identically are interchangeable) are fitted once. ``n_resamples = 0``
    fits once and gives no interval. Every resample is drawn before any refit, from one
    generator seeded by ``seed``, and the refits run in ``jobs`` processes: a refit is a
    function of its draw and ``seed`` alone, so the result does not depend on ``jobs``.
    """
    return crowd_kit_baselines(method, votes, np.asarray(oracle)[None, :], tasks, workers, seed, n_resamples, jobs)[0]


def crowd_kit_baselines(method: str, votes: np.ndarray, oracles: np.ndarray, tasks: Sequence[str],
                        workers: Sequence[str], seed: int, n_resamples: int, jobs: int = 1) -> list[dict[str, Any]]:
    """:func:`crowd_kit_baseline` against each row of ``oracles`` ``(G, A)`` (e.g. one per ground truth),
    from the same fits: a fit does not depend on the ground truth, only its score does."""
    oracles = np.asarray(oracles, dtype=bool)
    try:
        answers = crowd_kit_answers(method, votes, tasks, workers, seed)
    except CROWD_KIT_FAILURES as e:
        return [{"accuracy": None, "ci95": [None, None], "unit": "labelled actions", "answers": 0,
                 "unanswered": votes.shape[1], "resamples": n_resamples,
                 "error": f"crowd-kit could not fit this data: {type(e).__name__}: {' '.join(str(e).split())}"}
                for _ in oracles]
    rng = np.random.default_rng(seed)
    draws = [rng.integers(0, votes.shape[0], size=votes.shape[0]) for _ in range(n_resamples)]
    _, pattern = np.unique(votes, axis=0, return_inverse=True)
    pattern = pattern.reshape(-1)
    keys = [tuple(sorted(pattern[drawn].tolist())) for drawn in draws]
    first: dict[tuple[int, ...], int] = {}  # each distinct multiset -> the first resample that drew it (its representative)
    for b, key in enumerate(keys):
        first.setdefault(key, b)
    fits = _parallel_map(
        [(method, votes, oracles, tasks, workers, draws[b], seed) for b in first.values()], jobs)
    by_key = dict(zip(first, fits))
    samples = np.array([by_key[key] for key in keys], dtype=np.float64).reshape(n_resamples, len(oracles))
    return [{
        "accuracy": _none_if_nan(_answer_accuracy(answers, oracle)),
        "ci95": _interval(samples[:, g]),
        "unit": "labelled actions",
        "answers": int((answers != 0).sum()),
        "unanswered": int((answers == 0).sum()),
        "resamples": n_resamples,
    } for g, oracle in enumerate(oracles)]


def _parallel_map(arguments: list[tuple[Any, ...]], jobs: int) -> list[np.ndarray]:
    """:func:`_resample_accuracy` of each argument tuple, in order, in ``jobs`` worker processes."""
    if jobs <= 1 or len(arguments) <= 1:
        return [_resample_accuracy(*a) for a in arguments]
    from joblib import Parallel, delayed

    accuracies: list[np.ndarray] = Parallel(n_jobs=min(jobs, len(arguments)), backend="loky")(
        delayed(_resample_accuracy)(*a) for a in arguments)
    return accuracies


def clear_baseline(passed: np.ndarray, correct: np.ndarray, seed: int, n_resamples: int) -> dict[str, Any]:
    """CLEAR's accuracy of kept or inverted feedback; ``passed``, ``correct`` ``(P, R)`` instance counts."""
    pooled = joint_bootstrap_sums(np.stack([correct, passed], axis=2), seed, n_resamples)
    return {
        "accuracy": _none_if_nan(ratio(correct.sum(), passed.sum())),
        "ci95": _interval(ratio(pooled[:, 0], pooled[:, 1])),
        "unit": "classifier x label instances",
        "answers": int(passed.sum()),
    }


def baselines(votes: np.ndarray, oracle: np.ndarray, tasks: Sequence[str], workers: Sequence[str],
              clear_passed: np.ndarray, clear_correct: np.ndarray, seed: int, n_resamples: int,
              crowd_resamples: int = CROWD_RESAMPLES, jobs: int = 1) -> dict[str, Any]:
    """replay.json's ``baselines``: every method of :data:`BASELINES` with its accuracy and 95% CI.

    ``votes`` ``(P, A)`` from :func:`vote_table`; ``oracle`` ``(A,)`` bool, the ground
    truth of each labelled action; ``clear_passed`` / ``clear_correct`` ``(P, R)``
    CLEAR's kept-or-inverted and correct instances per participant and classifier;
    ``jobs`` worker processes refit the crowd-kit methods (the result does not depend on it).
    """
    oracle = np.asarray(oracle, dtype=bool)
    weights = bootstrap_weights(votes.shape[0], n_resamples, np.random.default_rng(seed))
    out = {
        "raw": raw_baseline(votes, oracle, weights),
        "majority": majority_baseline(votes, oracle, weights),
        **{m: crowd_kit_baseline(m, votes, oracle, tasks, workers, seed, crowd_resamples, jobs)
           for m in ("dawid_skene", "mace")},
        "clear": clear_baseline(clear_passed, clear_correct, seed, n_resamples),
    }
    for name, entry in out.items():
        entry["method"] = BASELINE_NAMES[name]
    return out


#: Kinds of label that :func:`corrections` splits by.
LABEL_KINDS: tuple[str, ...] = ("correct", "wrong", "not_sure")


#: The shares of its instances :func:`corrections` reports for each kind of label: ADD happens
#: only to "not sure" labels, and a "not sure" label has no sign to keep or invert.
SHARES: dict[str, tuple[str, ...]] = {
    "correct": ("keep", "invert", "discard"),
    "wrong": ("keep", "invert", "discard"),
    "not_sure": ("discard", "add"),
}


def label_kind(delta: np.ndarray, oracle_good: np.ndarray) -> np.ndarray:
    """``(n,)`` int: index into :data:`LABEL_KINDS` of each label (``delta`` +1/-1/0, ``oracle_good`` bool)."""
    delta = np.asarray(delta)
    right = (delta > 0) == np.asarray(oracle_good, dtype=bool)
    return np.where(delta == 0, 2, np.where(right, 0, 1)).astype(np.int64)


def corrections(keep: np.ndarray, invert: np.ndarray, discard: np.ndarray, add: np.ndarray,
                labels: np.ndarray, seed: int, n_resamples: int) -> dict[str, Any]:
    """replay.json's ``corrections``: what CLEAR did to the right and to the wrong labels.

    ``keep``, ``invert``, ``discard``, ``add`` are instance counts ``(P, 3, R)`` per
    participant, label kind (:data:`LABEL_KINDS`) and classifier; ``labels`` ``(3,)``
    counts the labels of each kind. Shares are of the kind's instances; the 95% CIs
    resample participants and classifiers jointly. ``net_wrong_to_right`` is wrong
    labels inverted minus right labels inverted, in instances and per classifier (in
    labels of this label set).
    """
    n_classifiers = keep.shape[2]
    total = keep + invert + discard + add
    fields = {"keep": keep, "invert": invert, "discard": discard, "add": add}
    shares = [(k, kind, name) for k, kind in enumerate(LABEL_KINDS) for name in SHARES[kind]]
    net = invert[:, 1] - invert[:, 0]  # (P, R)
    # one joint bootstrap (the same draws) for every share's numerator and denominator and for net
    numerators = [fields[name][:, k] for k, _, name in shares]
    denominators = [total[:, k] for k, _, _ in shares]
    pooled = joint_bootstrap_sums(np.stack(numerators + denominators + [net], axis=2), seed, n_resamples)
    out: dict[str, Any] = {}
    for k, kind in enumerate(LABEL_KINDS):
        out[f"{kind}_labels"] = {"labels": int(labels[k]), "instances": int(total[:, k].sum())}
    for i, (k, kind, name) in enumerate(shares):
        entry = out[f"{kind}_labels"]
        entry[name] = _none_if_nan(ratio(fields[name][:, k].sum(), total[:, k].sum()))
        entry.setdefault("ci95", {})[name] = _interval(ratio(pooled[:, i], pooled[:, len(shares) + i]))
    out["net_wrong_to_right"] = {
        "instances": int(net.sum()),
        "per_classifier": float(net.sum() / n_classifiers),
        # a resample draws R classifiers, so its net per classifier is its pooled net / R
        "ci95": _interval(pooled[:, -1] / n_classifiers),
    }
    return out
