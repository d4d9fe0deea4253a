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

The package's modules, in the order of the work: :mod:`~pipeline.replay.inputs` (label
records and the exclusion rules), :mod:`~pipeline.replay.decisions` (CLEAR's decisions,
counted, and the statistics over classifiers), :mod:`~pipeline.replay.report` (the
whole replay as one dict, its Markdown and its files) and :mod:`~pipeline.replay.figures`.
"""

from pipeline.replay.decisions import (BOOTSTRAP_RESAMPLES, COUNT_FIELDS, GroupCounts, classifier_bootstrap_ci,
                                       classifier_range, group_summaries, replay_counts, replay_decisions)
from pipeline.replay.figures import actions_png, grid_png, grid_svg
from pipeline.replay.inputs import (DELTA_OF_LABEL, REQUIRED_COLUMNS, LabelSet, exclusion_rules, read_label_file,
                                    rows_digest, select_labels)
from pipeline.replay.report import (PAPER_FIGURES, REPLAY_FILES, REPLAY_FORMAT, full_report, ground_truth_markdown,
                                    replay_markdown, replay_report, write_replay)

#: The public names, by where the work puts them (``pipeline.replay.X`` keeps working for each).
__all__ = [
    "DELTA_OF_LABEL", "REQUIRED_COLUMNS", "LabelSet", "exclusion_rules", "read_label_file", "rows_digest",
    "select_labels",
    "BOOTSTRAP_RESAMPLES", "COUNT_FIELDS", "GroupCounts", "classifier_bootstrap_ci", "classifier_range",
    "group_summaries", "replay_counts", "replay_decisions",
    "PAPER_FIGURES", "REPLAY_FILES", "REPLAY_FORMAT", "full_report", "ground_truth_markdown", "replay_markdown",
    "replay_report", "write_replay",
    "actions_png", "grid_png", "grid_svg",
]
