"""The filter benchmark in simulation: AUC per placement × teacher × filter, and what the learner was told.

Every filter of :data:`pipeline.filters.FILTERS` runs, at the defaults chosen on simulation on
seeds the benchmark does not use (docs/science/filters.md, "Protocol"), as CLEAR's filter
beside Q-learning and PS-p* (Policy Shaping on the raw feedback at C = the teacher's p*,
:func:`pipeline.teacher.static_p_star`). All of them run in lockstep on the same random
numbers (a filter is not part of a learner's stream key), so at one teacher and placement
the learners are compared on paired seeds.

Two sets of teachers are swept (:class:`SimulationConfig`):

- the **teacher models** (:data:`DEFAULT_TEACHERS`): the paper's and each model of
  :data:`pipeline.teacher.TEACHERS` at its default;
- the **accuracy grid**: the ``mistake`` teacher (an oracle of the true goal that flips each
  answer with probability ``error``) at ``error = 1 - p`` for each accuracy p of
  :attr:`SimulationConfig.accuracies`, the teacher of known accuracy. A grid teacher equal to
  a model (``mistake`` at its default is p = 0.9) runs once.

What it computes (:func:`simulation_section`, JSON-ready):

- ``cells``: per teacher × placement, each learner's mean AUC with its 95 % percentile
  bootstrap CI, the one-way ANOVA p over all learners and the Tukey HSD p over all learners
  (:func:`pipeline.stats.tukey_pairs`) of the baselines and of each filter against them; ``against`` gives each filter's p against ``q`` and
  against ``ps-pstar`` with the sign of the difference;
- ``overall``: per teacher × learner, the mean over placements of the mean AUC, with a CI
  from a bootstrap stratified by placement (runs resampled within each placement);
- ``feedback``: per teacher × filter, the accuracy of the feedback after filtering, split
  (:func:`pipeline.experiment.feedback_tallies`) into the pairs the teacher spoke about (kept
  or flipped) and the pairs the filter added feedback to, each with its share of the total,
  pooled over runs and placements with stratified bootstrap CIs; beside it (``raw``) the teacher's
  accuracy in the same runs;
- ``accuracy``: the grid's rows of ``feedback`` by teacher accuracy, the data of the figure a
  reader looks for first (:func:`pipeline.filter_bench.figures.accuracy_png`).
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.clear import CLEARConfig
from pipeline.experiment import CHUNK_RUNS, Algorithm, SweepConfig, SweepResult, feedback_tallies, run_sweeps
from pipeline.filters import FILTERS
from pipeline.placements import paper_placements, placement_label

#: The baselines every filter is tested against.
Q, PS_PSTAR = "q", "ps-pstar"
#: The teacher models of the benchmark: the paper's (misled-goal) teacher and every other model at its
#: default (B-Pref's mistake at error 0.1, myopic and skip at horizon 4, equal at tolerance 0.05;
#: Boltzmann at β = 10; the crowd's Beta(8, 2)).
DEFAULT_TEACHERS: tuple[str, ...] = ("paper", "mistake", "myopic", "skip", "equal", "boltzmann", "crowd")
#: The accuracy grid of the first figure: 40 % to 100 % in steps of 10.
DEFAULT_ACCURACIES: tuple[float, ...] = (0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
#: Bootstrap resamples of the stratified CIs (over-placement means and pooled shares): enough for a
#: CI's ends to two significant digits; the per-cell AUC CIs use pipeline.stats' 10,000.
STRATIFIED_RESAMPLES = 2000
CONFIDENCE = 0.95


def accuracy_teacher(accuracy: float) -> str:
    """The teacher of known accuracy p: ``mistake:error=1-p`` (1 - p rounded to 10 places, so 0.8 gives 0.2)."""
    return f"mistake:error={round(1.0 - accuracy, 10):g}"


def canonical_teacher(text: str) -> str:
    """``text``'s teacher written with every parameter (``mistake`` -> ``mistake:error=0.1``), so equal
    teachers have equal names; ValueError (one line) for an unknown teacher or parameter."""
    from pipeline.teacher import make_teacher

    described = make_teacher(text).describe()
    name = str(described.pop("name"))
    return name + "".join(f"{':' if i == 0 else ','}{k}={v:g}" for i, (k, v) in enumerate(described.items()))


@dataclass(frozen=True)
class SimulationConfig:
    """Everything that determines the simulation half; saved in filters.json."""

    grid: int = 15
    """N of the N×N task."""
    runs: int = 50
    """Runs per teacher × placement × learner (paired across learners); 50 fits the 15-minute budget
    (docs/science/benchmark-filters.md) and is one engine chunk per teacher × placement."""
    episodes: int = 750
    """Episodes per run (the paper's learning-curve length)."""
    placements: tuple[tuple[int, int], ...] = field(default_factory=lambda: paper_placements(15))
    """Distractor cells (x, y)."""
    teachers: tuple[str, ...] = DEFAULT_TEACHERS
    """The teacher models (``NAME[:key=value,...]``, :func:`pipeline.teacher.make_teacher`)."""
    accuracies: tuple[float, ...] = DEFAULT_ACCURACIES
    """The accuracy grid: the mistake teacher at each accuracy p, in [0, 1]."""
    filters: tuple[str, ...] = tuple(FILTERS)
    """The filters, by name in :data:`pipeline.filters.FILTERS`, each at its defaults."""
    seed: int = 0
    """Root seed (the filters' settings were chosen on seed 1000, bench/filter_settings.py)."""
    feedback_rate: float = 0.8
    """Probability that a teacher speaks where it speaks at all (the paper's 80 %)."""
    chunk_runs: int = CHUNK_RUNS
    """Runs per engine call (results do not depend on it)."""

    def __post_init__(self) -> None:
        if self.runs < 2:
            raise ValueError(f"--runs must be at least 2 (Tukey HSD needs two runs per learner), got {self.runs}")
        if not self.filters:
            raise ValueError("--filters: no filter given")
        for name in self.filters:
            if name not in FILTERS:
                raise ValueError(f"--filters: unknown filter {name!r} (use {', '.join(FILTERS)})")
        if len(set(self.filters)) != len(self.filters):
            raise ValueError("--filters: a filter is given twice")
        if not self.teachers and not self.accuracies:
            raise ValueError("no teacher: give --teachers or --accuracies")
        for p in self.accuracies:
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"--accuracies: {p} is outside [0, 1]")
        if len(set(self.accuracies)) != len(self.accuracies):
            raise ValueError("--accuracies: an accuracy is given twice")
        for spec in self.teachers:
            canonical_teacher(spec)
        for config in self.sweeps():  # the sweep's own checks (grid, episodes, placements), before any compute
            assert config.runs == self.runs

    def teacher_names(self) -> list[str]:
        """Every teacher swept, canonical names, once each: the models, then the grid's new ones."""
        names = [canonical_teacher(t) for t in self.teachers] + [canonical_teacher(accuracy_teacher(p))
                                                                   for p in self.accuracies]
        return list(dict.fromkeys(names))

    def sweeps(self) -> list[SweepConfig]:
        """One :class:`pipeline.experiment.SweepConfig` per teacher of :meth:`teacher_names`."""
        return [SweepConfig(grid=self.grid, runs=self.runs, episodes=self.episodes, placements=self.placements,
                            algorithms=(Q, PS_PSTAR, "clear"), seed=self.seed, feedback_rate=self.feedback_rate,
                            chunk_runs=self.chunk_runs, teacher=name) for name in self.teacher_names()]

    def learners(self) -> tuple[Algorithm, ...]:
        """Q-learning, PS-p*, then CLEAR's learner with each filter (named by the filter)."""
        return (Algorithm(Q, "q", None), Algorithm(PS_PSTAR, "ps", None),
                *(Algorithm(name, "clear", CLEARConfig().C, CLEARConfig(filter=name)) for name in self.filters))

    def to_dict(self) -> dict[str, Any]:
        return {"grid": self.grid, "runs": self.runs, "episodes": self.episodes,
                "placements": [list(p) for p in self.placements], "teachers": list(self.teachers),
                "accuracies": list(self.accuracies), "filters": list(self.filters), "seed": self.seed,
                "feedback_rate": self.feedback_rate, "chunk_runs": self.chunk_runs,
                "filter_params": {name: FILTERS[name]().params for name in self.filters}}


def agent_episodes(config: SimulationConfig) -> int:
    """Agent-episodes the simulation runs (for the progress bar and speed figures)."""
    return len(config.teacher_names()) * len(config.placements) * len(config.learners()) * config.runs * config.episodes


def run_simulation(config: SimulationConfig, jobs: int = 1, backend: str = "loky",
                   progress: Callable[[int], None] | None = None) -> dict[str, SweepResult]:
    """Every teacher's sweep, through one pool of ``jobs`` workers: canonical teacher name -> result."""
    results = run_sweeps(config.sweeps(), jobs=jobs, backend=backend, progress=progress, algorithms=config.learners())
    return dict(zip(config.teacher_names(), results))


# --- statistics -----------------------------------------------------------------------------


def _seed(root: int, *key: str) -> int:
    ss = np.random.SeedSequence(root, spawn_key=tuple(zlib.crc32(k.encode()) for k in key))
    return int(ss.generate_state(1)[0])


def _interval(samples: np.ndarray) -> list[float | None]:
    """The central 95 % interval of bootstrap ``samples`` ``(B,)``, [None, None] if most are undefined."""
    from pipeline.stats import nan_quantiles

    if np.isfinite(samples).mean() <= 0.5:
        return [None, None]
    alpha = (1.0 - CONFIDENCE) / 2.0
    low, high = nan_quantiles(samples[None, :], [alpha, 1.0 - alpha])[:, 0]
    return [float(low), float(high)]


def stratified_weights(runs: Sequence[int], seed: int, resamples: int = STRATIFIED_RESAMPLES) -> list[np.ndarray]:
    """Per stratum (placement), ``(runs_k, resamples)`` draw counts: runs resampled within each stratum."""
    from pipeline.stats import bootstrap_weights

    rng = np.random.default_rng(seed)
    return [bootstrap_weights(n, resamples, rng) for n in runs]


def pooled_share(agreeing: Sequence[np.ndarray], total: Sequence[np.ndarray], weights: Sequence[np.ndarray]) -> dict[str, Any]:
    """``sum(agreeing) / sum(total)`` over every stratum's runs, with its stratified bootstrap 95 % CI.

    ``agreeing``, ``total``: per stratum ``(runs_k,)`` counts; ``weights``: :func:`stratified_weights`.
    ``value`` is None where ``total`` sums to 0.
    """
    from pipeline.stats import ratio

    num = sum(float(np.sum(a)) for a in agreeing)
    den = sum(float(np.sum(t)) for t in total)
    boot_num = sum(np.asarray(a, dtype=np.float64) @ w for a, w in zip(agreeing, weights))
    boot_den = sum(np.asarray(t, dtype=np.float64) @ w for t, w in zip(total, weights))
    return {"value": num / den if den > 0 else None, "ci95": _interval(ratio(boot_num, boot_den))}


def mean_over_strata(values: Sequence[np.ndarray], weights: Sequence[np.ndarray]) -> dict[str, Any]:
    """The mean over strata of each stratum's mean of ``values`` ``(runs_k,)``, with its stratified 95 % CI."""
    means = [float(np.mean(v)) for v in values]
    boot = sum(np.asarray(v, dtype=np.float64) @ w / len(v) for v, w in zip(values, weights)) / len(values)
    return {"value": float(np.mean(means)), "ci95": _interval(np.asarray(boot))}


def _cell(result: SweepResult, teacher: str, placement: tuple[int, int], names: Sequence[str], filters: Sequence[str],
          seed: int) -> dict[str, Any]:
    from pipeline.stats import anova_p, auc, bootstrap_mean_ci, tukey_pairs

    aucs = {name: auc(result.returns[(placement, name)]) for name in names}
    learners: dict[str, dict[str, Any]] = {}
    for name, values in aucs.items():
        C = result.C[(placement, name)]
        learners[name] = {"C": None if C is None else float(C), "auc_mean": float(values.mean()),
                          "auc_ci95": list(bootstrap_mean_ci(values, _seed(seed, teacher, str(placement), name)))}
    # the pairs the benchmark reads (each filter against each baseline, and the baselines), from the
    # test over all learners: each Tukey p is a numerical double integral, so the other pairs are left out
    pairs = [(Q, PS_PSTAR), *((f, base) for f in filters for base in (Q, PS_PSTAR))]
    tukey = tukey_pairs(aucs, pairs)
    against = {f: {base: {"p": tukey[f"{f} vs {base}"],
                          "difference": learners[f]["auc_mean"] - learners[base]["auc_mean"]}
                   for base in (Q, PS_PSTAR)} for f in filters}
    return {"teacher": teacher, "placement": list(placement), "label": placement_label(placement, result.config.grid),
            "p_star": result.p_star[placement], "learners": learners, "anova_p": anova_p(list(aucs.values())),
            "tukey_hsd_p": tukey, "against": against}


def _feedback(result: SweepResult, name: str, weights: Sequence[np.ndarray]) -> dict[str, Any]:
    """What learner ``name`` was told under one teacher, pooled over placements (see the module docstring)."""
    placements = result.config.placements
    counts = [result.feedback[(p, name)] for p in placements]
    tallies = [feedback_tallies(c) for c in counts]
    passed = [c[2] for c in counts]
    part: dict[str, Any] = {}
    for which in ("spoken", "added"):
        part[which] = {"count": int(sum(int(t[which].sum()) for t in tallies)),
                       "accuracy": pooled_share([t[f"{which}_agreeing"] for t in tallies], [t[which] for t in tallies],
                                                weights),
                       "share": pooled_share([t[which] for t in tallies], passed, weights)}
    return {"passed": int(sum(int(p.sum()) for p in passed)), **part,
            "raw": pooled_share([c[1] for c in counts], [c[0] for c in counts], weights)}


def simulation_section(config: SimulationConfig, results: dict[str, SweepResult]) -> dict[str, Any]:
    """The simulation half of filters.json (see the module docstring); ``results`` from :func:`run_simulation`."""
    from pipeline.stats import auc
    from pipeline.teacher import make_teacher

    names = [a.name for a in config.learners()]
    grid = {canonical_teacher(accuracy_teacher(p)): p for p in config.accuracies}
    models = {canonical_teacher(t) for t in config.teachers}
    teachers, cells, overall, feedback = [], [], [], []
    for teacher, result in results.items():
        teachers.append({"name": teacher, "model": make_teacher(teacher).describe(), "in_models": teacher in models,
                         "accuracy": grid.get(teacher),
                         "p_star": [result.p_star[p] for p in config.placements]})
        for placement in config.placements:
            cells.append(_cell(result, teacher, placement, names, config.filters, config.seed))
        weights = stratified_weights([config.runs] * len(config.placements), _seed(config.seed, teacher, "strata"))
        for name in names:
            overall.append({"teacher": teacher, "learner": name,
                            "auc": mean_over_strata([auc(result.returns[(p, name)]) for p in config.placements],
                                                    weights)})
        for name in config.filters:
            feedback.append({"teacher": teacher, "filter": name, **_feedback(result, name, weights)})
    accuracy = [{"accuracy": p, **row} for p in config.accuracies
                for row in feedback if row["teacher"] == canonical_teacher(accuracy_teacher(p))]
    return {"learners": names, "baselines": [Q, PS_PSTAR], "filters": list(config.filters),
            "placements": [{"placement": list(p), "label": placement_label(p, config.grid)} for p in config.placements],
            "teachers": teachers, "cells": cells, "overall": overall, "feedback": feedback,
            "accuracy": {"teacher": "mistake", "accuracies": list(config.accuracies), "rows": accuracy}}


def run_arrays(config: SimulationConfig, results: dict[str, SweepResult]) -> dict[str, np.ndarray]:
    """The per-run numbers behind the section, for runs.npz: ``auc/{teacher}/{x}_{y}/{learner}`` ``(runs,)``
    float64 and ``feedback/{teacher}/{x}_{y}/{learner}`` ``(6, runs)`` int64 (rows
    :data:`pipeline.experiment.FEEDBACK_COUNTS`)."""
    from pipeline.stats import auc

    arrays: dict[str, np.ndarray] = {}
    for teacher, result in results.items():
        for x, y in config.placements:
            for name in (a.name for a in config.learners()):
                arrays[f"auc/{teacher}/{x}_{y}/{name}"] = auc(result.returns[((x, y), name)])
                arrays[f"feedback/{teacher}/{x}_{y}/{name}"] = np.asarray(result.feedback[((x, y), name)], dtype=np.int64)
    return arrays
