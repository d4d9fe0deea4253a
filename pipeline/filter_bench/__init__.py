"""The benchmark of feedback filters beyond the paper (``clear-study benchmark-filters``).

Every filter of :data:`pipeline.filters.FILTERS` is run at the settings chosen on simulation
(docs/science/filters.md, "Protocol"), beside Q-learning and Policy Shaping, across the teacher
models of :data:`pipeline.teacher.TEACHERS`, in the three places feedback reaches a learner:
simulation (:mod:`~pipeline.filter_bench.simulation`), the replay of collected or synthetic
labels (:mod:`~pipeline.filter_bench.replay`) and live teaching's counterfactual
(:mod:`~pipeline.filter_bench.teach`). :mod:`~pipeline.filter_bench.report` gathers them into
FILTERS.md, its JSON and figures, with a verdict computed from the numbers.
"""
