"""The reproduction report (issue 3): which of the paper's simulation claims hold, under which reading.

A *reading* is one way to fill the places where the paper is silent: CLEAR's
options (:data:`pipeline.clear.CLEAR_OPTIONS`) and the task's off-grid rule
(:data:`pipeline.task.OFF_GRID`), plus three sensitivity checks under the default
reading (episodes that end at the goal; feedback rates 0.5 and 1.0). The design
(:data:`FACTORIAL_OPTIONS`, :data:`ONE_AT_A_TIME`): the class prior crossed with the
four options of the first reproduction, a full factorial of 32 readings; prediction,
filter_at and off_grid one at a time, each under both priors. For each reading the
paper's sweep is run and the claims of Section V-A are tested with the rules below;
the human-study claim (d) is tested on classifiers pretrained under the same reading
(:func:`human_study_claim`). Every verdict is computed here from the numbers it is
reported with.

Readings that share a task and a teacher share one sweep: Q-learning and Policy
Shaping do not use CLEAR, so they run once per task and every reading's CLEAR runs
beside them in lockstep, with the same root seed. The sensitivity checks and
off_grid "slide" change the task or the teacher, so they have sweeps of their own.

Claim rules (α = :data:`ALPHA`; Tukey HSD over all seven algorithms of a placement):

- (a) CLEAR matches or beats Q at a placement unless its mean AUC is lower
  *and* Tukey p < α. Holds if that is so at all six placements.
- (b) CLEAR is significantly better than Q: mean higher and Tukey p < α, at
  both (N-1, 0) and (N-1, N-2).
- (c1) PS-min is far below Q: Tukey p < α and PS-min's mean at most
  :data:`FAR_BELOW` × Q's, at every placement.
- (c2) PS-max's mean exceeds CLEAR's at (0,0), (0,N-1), (N-2,N-1), (N-1,N-1)
  and is below it at (N-1,0), (N-1,N-2) (the paper states this from means).
- (c) holds if (c1) and (c2) hold.
- (d) under a ground truth (:data:`pipeline.study.GROUND_TRUTHS`): the accuracy of the
  kept-or-inverted feedback is above the participants' raw accuracy that the paper
  reports (57.5 %), the lower end of its 95 % CI (classifiers resampled) included.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.clear import CLEAR_OPTIONS, CLEARConfig
from pipeline.replay.report import ground_truth_markdown
from pipeline.study import GROUND_TRUTHS, StudyDefinition, load_study
from pipeline.task import OFF_GRID
from pipeline.experiment import CHUNK_RUNS, PAPER_ALGORITHMS, Algorithm, SweepConfig, SweepResult, run_sweep
from pipeline.placements import PAPER_PLACEMENTS, paper_placements, parse_cell, placement_label

#: Significance level of every test in the report.
ALPHA = 0.05

#: "Far below" in claim (c1): PS-min's mean AUC at most this fraction of Q's.
FAR_BELOW = 0.5

#: Table I of the paper, columns by name, rows in Table I's order (PAPER_PLACEMENTS).
PAPER_TABLE1: dict[str, tuple[int, ...]] = {
    "CLEAR": (65290, 64528, 67682, 65626, 57267, 58851),
    "Q": (59076, 53131, 56605, 5780, 53706, 52618),
    "PS-min": (3015, 18426, 18970, 1376, 1415, 1211),
    "PS-max": (70708, 42057, 44423, 88052, 481616, 124943),
}

#: Claim (b): where the paper reports CLEAR significantly better than Q.
CLAIM_B_PLACEMENTS: tuple[str, ...] = ("N-1,0", "N-1,N-2")
#: Claim (c2): where PS-max exceeds CLEAR in Table I; elsewhere it falls short.
PS_MAX_ABOVE_CLEAR: tuple[str, ...] = ("0,0", "0,N-1", "N-2,N-1", "N-1,N-1")

#: Mirror pairs under swapping x and y (the goal (N-1, N-1) is on the diagonal).
MIRROR_PAIRS: tuple[tuple[str, str], ...] = (("0,N-1", "N-1,0"), ("N-2,N-1", "N-1,N-2"))

#: The design's full factorial: the class prior crossed with the four options of the first
#: reproduction. The prior decides which class CLEAR predicts before the features have a
#: say (the issue: "fall" makes 63–76 % of a fitted prior), and the other four act through
#: the same e²-weighted class masses (what is labelled, from when), so they may interact.
FACTORIAL_OPTIONS: tuple[str, ...] = ("features", "before_training", "initial_r", "first_episode_label", "prior")

#: Varied one at a time from the default, each under both priors: how pred_s is taken,
#: when feedback is filtered, and the off-grid rule. Each changes one step of the filter or
#: the task, not the class masses, and crossing all three with the factorial would make
#: 256 readings, past the 15-minute budget; the prior is crossed because it is the one
#: setting shown to move the results.
ONE_AT_A_TIME: tuple[str, ...] = ("prediction", "filter_at", "off_grid")

#: What each interpretation option value means, for the report (see pipeline.clear.CLEARConfig).
OPTION_DESCRIPTIONS: dict[tuple[str, str], str] = {
    ("features", "onehot"): "one-hot x, one-hot y and one-hot action",
    ("features", "raw"): "the raw numbers x, y and action index",
    ("before_training", "discard"): "before its first training CLEAR discards feedback (returns 0)",
    ("before_training", "keep"): "before its first training CLEAR passes feedback through unchanged",
    ("initial_r", "observed"): "R_max/R_min are the largest/smallest return seen so far (-inf/+inf at first)",
    ("initial_r", "zero"): "R_max and R_min start at 0",
    ("first_episode_label", "rule"): "episode 1 is labelled by the same rule as every episode",
    ("first_episode_label", "skip"): "episode 1 only initialises R_max, R_min and traj_m",
    ("prior", "fitted"): "the classifier's class prior is fitted (sklearn's default)",
    ("prior", "uniform"): "the classifier's class prior is uniform (fit_prior=False)",
    ("prediction", "argmax"): "pred_s is the most probable class",
    ("prediction", "sample"): "pred_s is drawn from predict_proba",
    ("filter_at", "request"): "the sum Δ is filtered when the learner asks",
    ("filter_at", "arrival"): "each signal is filtered when it arrives",
    ("off_grid", "stay"): "a move off the grid stays put",
    ("off_grid", "slide"): "a move off the grid slides along the wall",
}


@dataclass(frozen=True)
class Reading:
    """One reading of the paper: CLEAR's options and the task/teacher settings."""

    name: str
    """Short unique name, e.g. ``onehot/discard/observed/rule`` or ``sensitivity: end at goal``."""
    kind: str
    """``"interpretation"`` (a CLEAR option combination) or ``"sensitivity"``."""
    clear: CLEARConfig
    """CLEAR's options under this reading."""
    end_at_goal: bool = False
    """Whether an episode ends when the true goal is entered."""
    feedback_rate: float = 0.8
    """The simulated teacher's feedback probability."""
    off_grid: str = "stay"
    """What a move off the grid does (pipeline.task.ReachTask.off_grid)."""

    @property
    def description(self) -> str:
        parts = [OPTION_DESCRIPTIONS.get((n, getattr(self.clear, n)), f"{n} = {getattr(self.clear, n)}") for n in CLEAR_OPTIONS]
        parts.append(OPTION_DESCRIPTIONS[("off_grid", self.off_grid)])
        if self.end_at_goal:
            parts.append("episodes end when the true goal is entered")
        if self.feedback_rate != 0.8:
            parts.append(f"the teacher gives feedback on {self.feedback_rate:.0%} of actions")
        return "; ".join(parts)


#: Every option a reading sets, in the order of a reading's name.
READING_OPTIONS: tuple[str, ...] = (*CLEAR_OPTIONS, "off_grid")


def interpretation_name(clear: CLEARConfig, off_grid: str = OFF_GRID[0]) -> str:
    """``features/before_training/initial_r/first_episode_label/prior/prediction/filter_at/off_grid``."""
    return "/".join([*(str(getattr(clear, n)) for n in CLEAR_OPTIONS), off_grid])


def check_held(held: dict[str, str]) -> dict[str, str]:
    """Validate options held fixed in every reading (``{name: value}``); ValueError (one line) if bad."""
    for name, value in held.items():
        allowed = OFF_GRID if name == "off_grid" else CLEAR_OPTIONS.get(name)
        if allowed is None:
            raise ValueError(f"unknown reading option {name!r} (use one of {', '.join(READING_OPTIONS)})")
        if value not in allowed:
            raise ValueError(f"--{name.replace('_', '-')} must be one of {', '.join(allowed)}, got {value!r}")
    return dict(held)


def readings(held: dict[str, str] | None = None) -> list[Reading]:
    """The design's readings (the default first), then the sensitivity checks.

    The factorial over :data:`FACTORIAL_OPTIONS`, then each of :data:`ONE_AT_A_TIME`'s
    alternatives under each prior. ``held`` fixes options in every reading (from the
    command line); readings that become equal are kept once.
    """
    held = check_held(held or {})
    clear_held = {k: v for k, v in held.items() if k != "off_grid"}
    off_grid = held.get("off_grid", OFF_GRID[0])

    def make(kind: str, options: dict[str, Any], **task: Any) -> Reading:
        clear = CLEARConfig(**{**options, **clear_held})
        task_off_grid = held.get("off_grid", task.pop("off_grid", off_grid))
        name = task.pop("name", None) or interpretation_name(clear, task_off_grid)
        return Reading(name, kind, clear, off_grid=task_off_grid, **task)

    default = make("interpretation", {})
    out = [default]
    for values in itertools.product(*(CLEAR_OPTIONS[n] for n in FACTORIAL_OPTIONS)):
        out.append(make("interpretation", dict(zip(FACTORIAL_OPTIONS, values))))
    for prior in CLEAR_OPTIONS["prior"]:
        for name in ONE_AT_A_TIME:
            alternatives = OFF_GRID[1:] if name == "off_grid" else CLEAR_OPTIONS[name][1:]
            for value in alternatives:
                if name == "off_grid":
                    out.append(make("interpretation", {"prior": prior}, off_grid=value))
                else:
                    out.append(make("interpretation", {"prior": prior, name: value}))
    out += [
        make("sensitivity", {}, name="sensitivity: end at goal", end_at_goal=True),
        make("sensitivity", {}, name="sensitivity: feedback 0.5", feedback_rate=0.5),
        make("sensitivity", {}, name="sensitivity: feedback 1.0", feedback_rate=1.0),
    ]
    unique: dict[str, Reading] = {}
    for reading in out:
        unique.setdefault(reading.name, reading)
    return list(unique.values())


@dataclass(frozen=True)
class ReproduceConfig:
    """The budget of a reproduction; everything else is the paper's setup."""

    runs: int = 100
    """Runs per placement × algorithm × reading."""
    episodes: int = 750
    """Episodes per run."""
    grid: int = 15
    """N of the N×N grid."""
    seed: int = 0
    """Root seed of every sweep (the same chunk seeds under every reading)."""
    chunk_runs: int = CHUNK_RUNS
    """Runs per engine call."""
    held: tuple[tuple[str, str], ...] = ()
    """Options held fixed in every reading, as (name, value) pairs (``--clear-prior`` ...)."""

    def __post_init__(self) -> None:
        if self.runs < 2:
            raise ValueError(f"--runs must be at least 2 (ANOVA and Tukey need two runs per group), got {self.runs}")
        if self.grid < 4:
            raise ValueError(f"--grid must be at least 4 (the six placements must be distinct), got {self.grid}")
        self.sweep(self.readings()[0])  # the sweep's own checks (episodes, held options, ...), before any compute

    def readings(self) -> list[Reading]:
        return readings(dict(self.held))

    def sweep(self, reading: Reading, algorithms: tuple[str, ...] = PAPER_ALGORITHMS) -> SweepConfig:
        return SweepConfig(
            grid=self.grid,
            runs=self.runs,
            episodes=self.episodes,
            placements=paper_placements(self.grid),
            algorithms=algorithms,
            seed=self.seed,
            feedback_rate=reading.feedback_rate,
            end_at_goal=reading.end_at_goal,
            off_grid=reading.off_grid,
            clear=reading.clear,
            chunk_runs=self.chunk_runs,
        )


# --- statistics of one reading ------------------------------------------------------------


def tukey_p(tukey: dict[str, float | None], a: str, b: str) -> float | None:
    """The Tukey p of the pair (a, b) from a ``"x vs y"`` dict, in either order."""
    return tukey[f"{a} vs {b}"] if f"{a} vs {b}" in tukey else tukey[f"{b} vs {a}"]


def significant(p: float | None) -> bool:
    """p < α; an undefined test (None) is not significant."""
    return p is not None and p < ALPHA


def placement_stats(aucs: dict[str, np.ndarray], C: dict[str, float | None], seed: int) -> dict[str, Any]:
    """AUC statistics of one placement: per algorithm mean and CI, ANOVA, Tukey, PS-min/PS-max.

    ``aucs`` maps each algorithm name to its ``(runs,)`` AUCs.
    """
    from pipeline.stats import anova_p, bootstrap_mean_ci, tukey_pairs

    algorithms: dict[str, dict[str, Any]] = {}
    for i, (name, values) in enumerate(aucs.items()):
        lo, hi = bootstrap_mean_ci(values, seed + i)
        algorithms[name] = {"C": C[name], "auc_mean": float(values.mean()), "auc_ci95": [lo, hi]}
    ps = [n for n in aucs if n.startswith("ps-")]
    return {
        "algorithms": algorithms,
        "anova_p": anova_p(list(aucs.values())),
        "tukey_hsd_p": tukey_pairs(aucs),
        "ps_min": min(ps, key=lambda n: algorithms[n]["auc_mean"]),
        "ps_max": max(ps, key=lambda n: algorithms[n]["auc_mean"]),
    }


def evaluate_claims(placements: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Verdicts of claims (a), (b), (c1), (c2), (c) from per-placement stats.

    ``placements`` maps a paper placement name (``"N-1,0"``) to :func:`placement_stats`.
    Each claim gives ``holds`` and per-placement ``checks`` with the numbers used.
    """

    def mean(stats: dict[str, Any], name: str) -> float:
        return float(stats["algorithms"][name]["auc_mean"])

    a_checks, b_checks, c1_checks, c2_checks = [], [], [], []
    for name, s in placements.items():
        p_cq = tukey_p(s["tukey_hsd_p"], "clear", "q")
        clear, q = mean(s, "clear"), mean(s, "q")
        a_checks.append({"placement": name, "clear": clear, "q": q, "tukey_p": p_cq,
                         "ok": not (clear < q and significant(p_cq))})
        if name in CLAIM_B_PLACEMENTS:
            b_checks.append({"placement": name, "clear": clear, "q": q, "tukey_p": p_cq,
                             "ok": clear > q and significant(p_cq)})
        ps_min, ps_max = s["ps_min"], s["ps_max"]
        p_min_q = tukey_p(s["tukey_hsd_p"], ps_min, "q")
        c1_checks.append({"placement": name, "ps_min": ps_min, "ps_min_auc": mean(s, ps_min), "q": q,
                          "tukey_p": p_min_q, "ok": mean(s, ps_min) <= FAR_BELOW * q and significant(p_min_q)})
        above = name in PS_MAX_ABOVE_CLEAR
        c2_checks.append({"placement": name, "ps_max": ps_max, "ps_max_auc": mean(s, ps_max), "clear": clear,
                          "expected": "above" if above else "below",
                          "tukey_p": tukey_p(s["tukey_hsd_p"], ps_max, "clear"),
                          "ok": mean(s, ps_max) > clear if above else mean(s, ps_max) < clear})
    claims = {
        "a": {"holds": all(c["ok"] for c in a_checks), "checks": a_checks},
        "b": {"holds": all(c["ok"] for c in b_checks), "checks": b_checks},
        "c1": {"holds": all(c["ok"] for c in c1_checks), "checks": c1_checks},
        "c2": {"holds": all(c["ok"] for c in c2_checks), "checks": c2_checks},
    }
    claims["c"] = {"holds": claims["c1"]["holds"] and claims["c2"]["holds"], "checks": []}
    return claims


def symmetry(aucs: dict[str, dict[str, np.ndarray]]) -> list[dict[str, Any]]:
    """Mirror-placement comparison per algorithm: Welch t-test of the AUCs.

    ``aucs[placement_name][algorithm]`` is ``(runs,)``. ``agree`` is p ≥ α.
    """
    from pipeline.stats import welch_p

    rows = []
    for first, second in MIRROR_PAIRS:
        for algorithm in aucs[first]:
            a, b = aucs[first][algorithm], aucs[second][algorithm]
            p = welch_p(a, b)
            rows.append({"pair": [first, second], "algorithm": algorithm, "mean_first": float(a.mean()),
                         "mean_second": float(b.mean()), "welch_p": p, "agree": not significant(p)})
    return rows


def paper_symmetry() -> list[dict[str, Any]]:
    """The same mirror pairs in the paper's Table I: the ratio of each column's values."""
    index = {name: i for i, name in enumerate(PAPER_PLACEMENTS)}
    return [
        {"pair": [first, second], "column": column, "first": values[index[first]],
         "second": values[index[second]], "ratio": values[index[first]] / values[index[second]]}
        for first, second in MIRROR_PAIRS
        for column, values in PAPER_TABLE1.items()
    ]


def paper_claims() -> dict[str, Any]:
    """Claims (a) and (c2) re-checked on Table I's own means (the paper gives no CIs)."""
    index = {name: i for i, name in enumerate(PAPER_PLACEMENTS)}
    t = PAPER_TABLE1
    return {
        "a_means": all(t["CLEAR"][i] >= t["Q"][i] for i in index.values()),
        "c1_means": all(t["PS-min"][i] <= FAR_BELOW * t["Q"][i] for i in index.values()),
        "c2_means": all((t["PS-max"][i] > t["CLEAR"][i]) == (n in PS_MAX_ABOVE_CLEAR) for n, i in index.items()),
    }


def optimal_expected_return(grid: int, distractor: tuple[int, int]) -> float:
    """Upper bound on the expected return of one episode of the paper's task (uniform start).

    From a start at Chebyshev distance d from the goal, the best possible
    episode of 2N steps enters the goal after d moves and stays: d - 1 cells on
    the way (counted at the distractor's +0.1, an upper bound), then
    2N - d + 1 entries of the goal at +10.
    """
    from pipeline.task import ReachTask

    task = ReachTask(grid=grid, distractor=distractor)
    cells = task.cells[task.start_states]
    d = np.abs(cells - np.asarray(task.goal_cell)).max(axis=1)
    steps = task.n_steps
    best = np.where(d <= steps, task.goal_reward * (steps - d + 1) + task.distractor_reward * (d - 1),
                    task.distractor_reward * steps)
    return float(best.mean())


def paper_inconsistencies(grid: int = 15, episodes: int = 750) -> list[dict[str, Any]]:
    """Inconsistencies of the paper's Table I under its stated setup, each with its arithmetic (all computed)."""
    steps = 2 * grid
    loose = episodes * steps * 10
    trapezoid = (episodes - 1) * steps * 10
    found = []
    names = list(PAPER_PLACEMENTS)
    for column, values in PAPER_TABLE1.items():
        for name, value in zip(names, values):
            if value > loose:
                found.append({"kind": "above the reward ceiling", "text": (
                    f"{column} at ({name}) is {value:,}, above the ceiling of {episodes} episodes × {steps} steps × 10 = "
                    f"{loose:,} (the trapezoid over {episodes} points allows at most {episodes - 1} × {steps * 10} = "
                    f"{trapezoid:,}): no learner can collect that much reward.")})
    for column, values in PAPER_TABLE1.items():
        for name, value in zip(names, values):
            cell = parse_cell(name, grid)
            bound = (episodes - 1) * optimal_expected_return(grid, cell)
            optimal = (f"{bound:,.0f} = {episodes - 1} × {bound / (episodes - 1):.1f}, the mean AUC of an agent that "
                       "acts optimally from its first episode (expected best return over the uniform start cells)")
            if loose >= value > bound:
                found.append({"kind": "above the optimal policy", "text": f"{column} at ({name}) is {value:,}, above {optimal}."})
            elif bound >= value > bound / 2:
                found.append({"kind": "consistent", "text": (
                    f"{column} at ({name}) is {value:,}: below {optimal}, and below the ceiling {loose:,}; "
                    f"{value / bound:.0%} of the optimum is possible.")})
    q = PAPER_TABLE1["Q"]
    low = min(range(len(q)), key=q.__getitem__)
    others = [v for i, v in enumerate(q) if i != low]
    found.append({"kind": "Q outlier", "text": (
        f"Q at ({names[low]}) is {q[low]:,} while every other Q is at least {min(others):,} "
        f"(median {float(np.median(others)):,.0f}; ratio {q[low] / float(np.median(others)):.3f}). Q-learning never sees "
        "the teacher, and the placement changes only one cell's reward from -0.1 to +0.1, so Q should be about the "
        "same at every placement.")})
    index = {n: i for i, n in enumerate(names)}
    clear = PAPER_TABLE1["CLEAR"]
    best_gap = max(names, key=lambda n: clear[index[n]] / q[index[n]])
    if best_gap not in CLAIM_B_PLACEMENTS:
        found.append({"kind": "significance claim", "text": (
            f"CLEAR is reported significantly better than Q only at ({'), ('.join(CLAIM_B_PLACEMENTS)}), but the "
            f"largest CLEAR/Q ratio in Table I is at ({best_gap}): {clear[index[best_gap]]:,} / {q[index[best_gap]]:,} = "
            f"{clear[index[best_gap]] / q[index[best_gap]]:.1f}.")})
    for row in paper_symmetry():
        if not 0.8 <= row["ratio"] <= 1.25:
            found.append({"kind": "mirror asymmetry", "text": (
                f"{row['column']} at ({row['pair'][0]}) vs its mirror ({row['pair'][1]}): {row['first']:,} / "
                f"{row['second']:,} = {row['ratio']:.2f}, though swapping x and y maps one task onto the other.")})
    listed = ["0,0", "0,N-1", "N-1,0", "N-2,N-1", "N-1,N-2", "N-1,N-1"]
    found.append({"kind": "labels and order", "text": (
        "Table I and Fig. 4 name placements with |S| - 1 and |S| - 2 (e.g. (|S| - 1, 0)); with |S| = 225 that is "
        f"({225 - 1}, 0), outside the {grid}×{grid} grid, so they must mean sqrt(|S|) - 1 = {grid - 1} as Section IV-A "
        f"does. Table I's rows are in the order ({'), ('.join(PAPER_PLACEMENTS)}), not Section IV-A's "
        f"({'), ('.join(listed)}).")})
    return found


# --- running -------------------------------------------------------------------------------


def _aucs(result: SweepResult, names: tuple[str, ...]) -> dict[str, dict[str, np.ndarray]]:
    from pipeline.stats import auc

    return {
        pname: {a: auc(result.returns[(cell, a)]) for a in names}
        for pname, cell in zip(PAPER_PLACEMENTS, result.config.placements)
    }


def task_key(reading: Reading) -> tuple[str, bool, float]:
    """What a reading's Q-learning and Policy Shaping runs depend on: the task and the teacher."""
    return (reading.off_grid, reading.end_at_goal, reading.feedback_rate)


def sweep_groups(all_readings: list[Reading]) -> list[list[Reading]]:
    """Readings grouped by :func:`task_key`, in order of first appearance."""
    groups: dict[tuple[str, bool, float], list[Reading]] = {}
    for reading in all_readings:
        groups.setdefault(task_key(reading), []).append(reading)
    return list(groups.values())


def _group_algorithms(group: list[Reading]) -> list[Algorithm]:
    """One sweep's learners: the paper's baselines, then one CLEAR per reading (named after it)."""
    from pipeline.experiment import parse_algorithms

    baselines = [a for a in parse_algorithms(PAPER_ALGORITHMS) if a.kind != "clear"]
    return baselines + [Algorithm(r.name, "clear", float(r.clear.C), r.clear) for r in group]


def agent_episodes(config: ReproduceConfig) -> int:
    """Agent-episodes the whole reproduction's sweeps run (for progress and speed figures)."""
    per_algorithm = config.runs * config.episodes * len(PAPER_PLACEMENTS)
    return per_algorithm * sum(len(_group_algorithms(g)) for g in sweep_groups(config.readings()))


def reading_result(group_result: SweepResult, reading: Reading) -> SweepResult:
    """One reading's sweep with the paper's algorithm names: its CLEAR and its group's baselines."""
    def source(algorithm: str) -> str:
        return reading.name if algorithm == "clear" else algorithm

    cells = [(p, a) for p in group_result.config.placements for a in PAPER_ALGORITHMS]
    config = dataclasses.replace(group_result.config, algorithms=PAPER_ALGORITHMS, clear=reading.clear)
    return SweepResult(
        config,
        {(p, a): group_result.returns[(p, source(a))] for p, a in cells},
        {(p, a): group_result.C[(p, source(a))] for p, a in cells},
        group_result.p_star,
        {(p, a): group_result.p_star_measured[(p, source(a))] for p, a in cells},
        {(p, a): group_result.feedback[(p, source(a))] for p, a in cells},
    )


#: The paper's figures for the human study (Section V-B), as pipeline.replay gives them.
PAPER_DISCARD_RATE = 3420 / 12000
PAPER_ACCURACY_BEFORE = 0.575
PAPER_ACCURACY_AFTER = 0.65


def human_study_claim(reading: Reading, config: ReproduceConfig, study: StudyDefinition | None = None) -> dict[str, Any]:
    """Claim (d) under one reading: pretrain CLEAR on the study's task, replay its labelled actions.

    ``config.runs`` classifiers are pretrained for ``config.episodes`` episodes (the paper:
    100 × 750) with the reading's CLEAR options, off-grid rule, teacher and episode end
    (:func:`pipeline.pretrain.pretrain`). Each of the study's labelled actions gets one
    non-zero label (the answer toward the object participants were told is the goal);
    under Section III's rule the figures do not depend on which non-zero label it is
    (KEEP and INVERT both return the prediction's sign), so they hold for any participant
    who answered every action (under ``prediction="sample"``, for the same seeded draws).
    Decisions and counts are :mod:`pipeline.replay`'s. Per ground truth: the discard rate and the accuracy of the
    kept-or-inverted feedback, each with a 95 % bootstrap CI over the classifiers, and
    the verdict of rule (d).
    """
    from pipeline.pretrain import PretrainConfig, pretrain
    from pipeline.replay.decisions import group_summaries, replay_counts
    from pipeline.study import GROUND_TRUTHS, load_study

    study = study if study is not None else load_study()
    pretrain_config = PretrainConfig(runs=config.runs, episodes=config.episodes, seed=config.seed,
                                     feedback_rate=reading.feedback_rate, ps_C=(), end_at_goal=reading.end_at_goal,
                                     off_grid=reading.off_grid, clear=reading.clear)
    classifiers = pretrain(study, pretrain_config).classifiers
    by_truth = {}
    for ground_truth in GROUND_TRUTHS:
        actions = study.labelled_actions(ground_truth=ground_truth)
        counts = replay_counts(
            classifiers,
            np.array([a.state for a in actions]),
            np.array([a.action for a in actions]),
            np.array([1 if a.told_good else -1 for a in actions]),
            np.array([a.oracle_good for a in actions]),
            {"all": (np.zeros(len(actions), dtype=np.int64), 1)},
            study.grid_size,
            reading.clear.features,
            prediction=reading.clear.prediction,
            seed=config.seed,
        )["all"]
        (summary,) = group_summaries(counts, config.seed)
        accuracy, accuracy_ci = summary["accuracy_after"], summary["ci95"]["accuracy_after"]
        by_truth[ground_truth] = {
            "instances": summary["instances"],
            "discard_rate": summary["rates"]["discard"],
            "discard_rate_ci95": summary["ci95"]["discard"],
            "accuracy_after": accuracy,
            "accuracy_after_ci95": accuracy_ci,
            "holds": accuracy_ci[0] is not None and accuracy_ci[0] > PAPER_ACCURACY_BEFORE,
        }
    return {"pretrain": pretrain_config.to_dict(), "study": study.id, "ground_truths": by_truth}


def _clear_feedback(result: SweepResult, cell: tuple[int, int]) -> dict[str, Any]:
    """CLEAR's feedback accuracy at one placement: its output's and the teacher's (pooled over runs)."""
    from pipeline.experiment import feedback_accuracy

    shares = feedback_accuracy(result.feedback[(cell, "clear")])
    return {"learner": shares["learner"]["pooled"], "teacher": shares["teacher"]["pooled"]}


def run_reproduction(
    config: ReproduceConfig,
    jobs: int = 1,
    backend: str = "loky",
    progress: Callable[[int], None] | None = None,
    on_default_sweep: Callable[[SweepResult], object] | None = None,
) -> dict[str, Any]:
    """Run every reading and return the report's evidence (JSON-ready).

    ``on_default_sweep`` receives the default reading's full sweep (to save
    its Table I and plots).
    """
    all_readings = config.readings()
    default = all_readings[0]
    results: dict[str, SweepResult] = {}
    for group in sweep_groups(all_readings):
        group_result = run_sweep(config.sweep(group[0]), jobs=jobs, backend=backend, progress=progress,
                                 algorithms=_group_algorithms(group))
        for reading in group:
            results[reading.name] = reading_result(group_result, reading)
        if default in group and on_default_sweep is not None:
            on_default_sweep(results[default.name])
    # about half a second per reading at the paper's budget: less than starting worker processes
    study = load_study()
    human = {r.name: human_study_claim(r, config, study) for r in all_readings}

    report_readings = []
    default_aucs: dict[str, dict[str, np.ndarray]] | None = None
    for reading in all_readings:
        result = results[reading.name]
        aucs = _aucs(result, PAPER_ALGORITHMS)
        shared = [r.name for r in all_readings if task_key(r) == task_key(reading) and r is not reading]
        stats = {}
        for i, (pname, cell) in enumerate(zip(PAPER_PLACEMENTS, result.config.placements)):
            C = {a: result.C[(cell, a)] for a in PAPER_ALGORITHMS}
            stats[pname] = {"placement": list(cell), "label": placement_label(cell, config.grid),
                            "p_star": result.p_star[cell], "clear_feedback_accuracy": _clear_feedback(result, cell),
                            **placement_stats(aucs[pname], C, config.seed + 100 * i)}
        if reading is default:
            default_aucs = aucs
        claims = evaluate_claims(stats)
        claims["d"] = {"holds_under": [g for g in GROUND_TRUTHS if human[reading.name]["ground_truths"][g]["holds"]],
                       "checks": human[reading.name]}
        report_readings.append({
            "name": reading.name, "kind": reading.kind, "description": reading.description,
            "clear": reading.clear.to_dict(), "off_grid": reading.off_grid, "end_at_goal": reading.end_at_goal,
            "feedback_rate": reading.feedback_rate, "baselines_shared_with": len(shared),
            "placements": stats, "claims": claims,
        })

    assert default_aucs is not None  # the default reading is one of all_readings
    return {
        "config": dataclasses.asdict(config),
        "alpha": ALPHA,
        "far_below": FAR_BELOW,
        "design": {"factorial": list(FACTORIAL_OPTIONS), "one_at_a_time": list(ONE_AT_A_TIME),
                   "held": dict(config.held)},
        "readings": report_readings,
        "default_reading": default.name,
        "symmetry": symmetry(default_aucs),
        "paper": {"table1": {k: list(v) for k, v in PAPER_TABLE1.items()}, "placements": list(PAPER_PLACEMENTS),
                  "symmetry": paper_symmetry(), "claims_on_means": paper_claims(),
                  "human_study": {"discard_rate": PAPER_DISCARD_RATE, "accuracy_before": PAPER_ACCURACY_BEFORE,
                                  "accuracy_after": PAPER_ACCURACY_AFTER}},
        "inconsistencies": paper_inconsistencies(),  # about the paper's own setup, whatever our budget
    }


CLAIM_KEYS: tuple[str, ...] = ("a", "b", "c1", "c2")


def claims_held(reading: dict[str, Any]) -> int:
    return sum(reading["claims"][k]["holds"] for k in CLAIM_KEYS)


# --- the report ----------------------------------------------------------------------------


def _fmt(v: float | None) -> str:
    return "—" if v is None else f"{v:,.0f}"


def _p(p: float | None) -> str:
    if p is None:
        return "n/a"
    return "< 0.001" if p < 0.001 else f"{p:.3f}"


def _ci(ci: list[float]) -> str:
    return f"[{ci[0]:,.0f}, {ci[1]:,.0f}]"


def _verdict(holds: bool) -> str:
    return "holds" if holds else "fails"


def _pct(value: float | None) -> str:
    return "—" if value is None else f"{value:.1%}"


def _pct_ci(ci: list[float | None]) -> str:
    return "[n/a]" if ci[0] is None else f"[{ci[0]:.1%}, {ci[1]:.1%}]"


#: The one-line textual reason for each default (the full argument is in the option's docstring).
DEFAULT_REASONS: dict[str, str] = {
    "features": "one-hot x, y and action let the multinomial model learn each row, column and action; a raw "
                "coordinate would count as \"x occurrences\" of a feature.",
    "before_training": "with no sample the classifier has no prediction, and Fig. 1 withholds feedback when CLEAR is unsure.",
    "initial_r": "the text defines R_max as the best trajectory's return, so nothing is assumed before one exists.",
    "first_episode_label": "episode 1 follows the same rule as every other; the text makes no exception.",
    "prior": "the footnote names sklearn's predict_proba and no parameter, so the library's default (fitted) is the plain reading.",
    "prediction": "\"the predicted slope\" is the classifier's prediction, its most probable class.",
    "filter_at": "\"when an HRL algorithm requests feedback, the state-action pairs are given to CLEAR, which then filters\", "
                 "and the rules are written on the sum Δ.",
    "off_grid": "a move is made or refused, the usual gridworld convention; the paper does not mention walls.",
}


def conclusion(r: dict[str, Any]) -> str:
    """One reading's result in plain words (simulation and human study), from its evidence."""
    placements = list(r["placements"].values())
    below = [s for s in placements if s["algorithms"]["clear"]["auc_mean"] < s["algorithms"]["q"]["auc_mean"]]
    sig_below = [s for s in below if significant(tukey_p(s["tukey_hsd_p"], "clear", "q"))]
    sig_above = [s for s in placements if s not in below and significant(tukey_p(s["tukey_hsd_p"], "clear", "q"))]
    if not below:
        sim = "CLEAR collects at least Q-learning's reward at all six placements"
    else:
        sim = f"CLEAR collects less reward than Q-learning at {len(below)} of 6 placements"
    sim += (f" (significantly less at {len(sig_below)}" if sig_below else " (never significantly less")
    sim += (f", significantly more at {len(sig_above)})" if sig_above else ", never significantly more)")
    held = [k for k in CLAIM_KEYS if r["claims"][k]["holds"]]
    if not held:
        sim += "; claims (a)–(c2) all fail"
    else:
        sim += ("; claim " if len(held) == 1 else "; claims ") + ", ".join(f"({k})" for k in held) + (
            " holds" if len(held) == 1 else " hold")
    human = r["claims"]["d"]["checks"]["ground_truths"]
    words = []
    for gt, c in human.items():
        if c["accuracy_after"] is None:
            words.append(f"{gt}: no feedback kept")
        else:
            words.append(f"{gt} {c['accuracy_after']:.0%} ({c['discard_rate']:.0%} discarded)")
    d = r["claims"]["d"]["holds_under"]
    return (f"`{r['name']}`: {sim}. In the human study CLEAR's feedback is right "
            + ", ".join(words) + "; (d) " + (f"holds under {', '.join(d)}" if d else "fails under every ground truth") + ".")


#: The claims' one-line statements, as the report's verdicts name them.
CLAIM_TEXT: dict[str, str] = {
    "a": "(a) CLEAR matches or beats Q at all six placements",
    "b": "(b) CLEAR significantly better than Q at (N-1,0) and (N-1,N-2)",
    "c1": "(c1) PS-min far below Q at every placement",
    "c2": "(c2) PS-max above CLEAR at (0,0), (0,N-1), (N-2,N-1), (N-1,N-1); below at (N-1,0), (N-1,N-2)",
}


def markdown_context(evidence: dict[str, Any], versions: dict[str, str], command: str) -> dict[str, Any]:
    """What templates/reproduction.md.j2 is fed: the evidence, plus the lists its verdicts quote (the
    readings under which each claim holds; CLEAR's AUC over Q's per reading × placement; PS-max's over
    PS-min's per placement of the default reading) and the formatting functions it calls."""
    readings = evidence["readings"]
    default = readings[0]
    cells = [s for r in readings for s in r["placements"].values()]
    return {
        **evidence, "cfg": evidence["config"], "versions": versions, "command": command, "default": default,
        "sensitivity": [r for r in readings if r["kind"] == "sensitivity"], "human": evidence["paper"]["human_study"],
        "holding": {k: [r["name"] for r in readings if r["claims"][k]["holds"]] for k in (*CLAIM_KEYS, "c")},
        "holding_d": {gt: [r["name"] for r in readings if gt in r["claims"]["d"]["holds_under"]] for gt in GROUND_TRUTHS},
        "ratios": [s["algorithms"]["clear"]["auc_mean"] / s["algorithms"]["q"]["auc_mean"]
                   for s in cells if s["algorithms"]["q"]["auc_mean"] > 0],
        "below": sum(s["algorithms"]["clear"]["auc_mean"] < s["algorithms"]["q"]["auc_mean"] for s in cells),
        "cells": len(cells),
        "spread": [s["algorithms"][s["ps_max"]]["auc_mean"] / s["algorithms"][s["ps_min"]]["auc_mean"]
                   for s in default["placements"].values() if s["algorithms"][s["ps_min"]]["auc_mean"] > 0],
        "claim_keys": CLAIM_KEYS, "claim_keys_c": (*CLAIM_KEYS, "c"), "claim_text": CLAIM_TEXT,
        "ground_truths": GROUND_TRUTHS, "reading_options": READING_OPTIONS, "clear_options": CLEAR_OPTIONS,
        "default_reasons": DEFAULT_REASONS, "ground_truth_table": ground_truth_markdown(load_study()),
        "codes": lambda names: ", ".join(f"`{n}`" for n in names), "ci": _ci, "pct": _pct, "pct_ci": _pct_ci,
        "p": _p, "fmt": _fmt, "verdict": _verdict, "tukey_p": tukey_p, "conclusion": conclusion,
        "claims_held": claims_held,
    }


def render_markdown(evidence: dict[str, Any], versions: dict[str, str], command: str) -> str:
    """REPRODUCTION.md from the evidence of :func:`run_reproduction` (deterministic text):
    templates/reproduction.md.j2 fed :func:`markdown_context`."""
    from pipeline.markdown import render_markdown as render

    return render("reproduction.md.j2", markdown_context(evidence, versions, command)).rstrip() + "\n"


