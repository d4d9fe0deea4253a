"""The paper's simulation sweep (Section IV-A): placements × algorithms × runs × episodes.

A sweep is described by a :class:`SweepConfig`. Its runs are cut into chunks
of a fixed number of runs; each chunk is one call of the batched engine
(:func:`pipeline.engine.run_batch`) that runs every algorithm of one placement
in lockstep, for runs ``first_run .. first_run + n - 1``, with the placement's
seed drawn from ``SeedSequence(seed, spawn_key=(x, y))``. The engine gives each
(agent, run) row its own random stream keyed on that seed and the run number,
so a chunk's rows are exactly those of one unchunked call: the results are the
same for every ``jobs``, backend and chunk size, and a placement's results do
not depend on which other placements or algorithms are run.

p*: Policy Shaping with ``C = p*`` ("ps-pstar") needs p* before its runs. It
is :func:`pipeline.teacher.static_p_star`: the fraction of the teacher's
verdicts that agree with the oracle aimed at the true goal, over every start
cell × action, each equally weighted (for a teacher model beyond the paper's,
its expected share of right answers there). It is known before any run and the
same for every learner. The engine's measured p* (over the feedback actually given
on visited pairs) is recorded beside it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from pipeline.clear import CLEARConfig
from pipeline.outputs import json_bytes, npz_bytes, package_versions, write_atomic
from pipeline.placements import paper_placements, placement_label

if TYPE_CHECKING:
    from pipeline.engine import AgentSpec
    from pipeline.task import ReachTask


#: The paper's algorithms, in the order of Fig. 4's legends: Q, CLEAR, PS with five C.
PAPER_ALGORITHMS: tuple[str, ...] = ("q", "clear", "ps-0.1", "ps-0.25", "ps-0.75", "ps-0.9", "ps-pstar")

#: Runs per engine call. Fixed (not derived from --jobs); results do not depend on it (tested).
#: 50 runs × 7 learners = 350 rows per call: large enough that numpy's per-call cost per step
#: (~60 µs) is small beside the element work, and the 15×15 sweep still has 12 chunks
#: (6 placements × 2) to balance over 2 workers (full sweep, --jobs 2: 25 runs 48.7 s,
#: 50 runs 23.3 s, 100 runs 25.5 s on 2 cores). Memory per call: 350 × S × 128 bytes.
CHUNK_RUNS = 50

#: Names accepted by ``--backend``; loky is joblib's default process pool.
BACKENDS: tuple[str, ...] = ("loky", "dask", "ray")


@dataclass(frozen=True)
class Algorithm:
    """One learner of the sweep, parsed from its ``--algorithms`` name."""

    name: str
    """The name as given: ``q``, ``clear``, ``ps-<C>`` or ``ps-pstar``."""
    kind: str
    """The engine's agent kind: ``"q"``, ``"ps"`` or ``"clear"``."""
    C: float | None
    """Policy Shaping trust; CLEAR's own C comes from its CLEARConfig; None for ``q`` and for ps-pstar before p* is known."""
    clear: CLEARConfig | None = None
    """For kind "clear": its own options, overriding the sweep's (lets several CLEAR readings run in lockstep)."""

    @property
    def needs_p_star(self) -> bool:
        return self.name == "ps-pstar"


def parse_algorithms(text: str | Sequence[str], clear: CLEARConfig | None = None) -> tuple[Algorithm, ...]:
    """Parse a comma list such as ``"q,clear,ps-0.1,ps-pstar"`` (case-insensitive).

    Raises ValueError for an unknown name, a C outside [0, 1], a duplicate or an empty list.
    """
    names = [t.strip().lower() for t in (text.split(",") if isinstance(text, str) else text)]
    names = [n for n in names if n]
    if not names:
        raise ValueError("--algorithms: no algorithm given")
    clear = clear or CLEARConfig()
    parsed: list[Algorithm] = []
    for name in names:
        if name == "q":
            parsed.append(Algorithm(name, "q", None))
        elif name == "clear":
            parsed.append(Algorithm(name, "clear", float(clear.C)))
        elif name == "ps-pstar":
            parsed.append(Algorithm(name, "ps", None))
        elif name.startswith("ps-"):
            try:
                c = float(name[3:])
            except ValueError:
                raise ValueError(f"--algorithms: unknown algorithm {name!r} (use q, clear, ps-<C> or ps-pstar)") from None
            if not 0.0 <= c <= 1.0:
                raise ValueError(f"--algorithms: C of {name!r} is outside [0, 1]")
            parsed.append(Algorithm(name, "ps", c))
        else:
            raise ValueError(f"--algorithms: unknown algorithm {name!r} (use q, clear, ps-<C> or ps-pstar)")
    seen = [a.name for a in parsed]
    duplicates = sorted({n for n in seen if seen.count(n) > 1})
    if duplicates:
        raise ValueError(f"--algorithms: {', '.join(duplicates)} given twice")
    return tuple(parsed)


@dataclass(frozen=True)
class SweepConfig:
    """Everything that determines a sweep's results; saved with every result."""

    grid: int = 15
    """N of the N×N reaching grid; the true goal is (N-1, N-1), an episode lasts 2N steps."""
    runs: int = 100
    """Independent runs per placement × algorithm."""
    episodes: int = 750
    """Episodes per run (the learning-curve length)."""
    placements: tuple[tuple[int, int], ...] = field(default_factory=lambda: paper_placements(15))
    """Distractor cells (x, y), in output order."""
    algorithms: tuple[str, ...] = PAPER_ALGORITHMS
    """Algorithm names as parsed by :func:`parse_algorithms`."""
    seed: int = 0
    """Root seed; chunk seeds derive from it, the placement and the chunk index."""
    feedback_rate: float = 0.8
    """Probability that the simulated teacher gives feedback on an action (paper: 80%)."""
    end_at_goal: bool = False
    """Sensitivity option: end the episode when the true goal is reached (paper: it does not end)."""
    off_grid: str = "stay"
    """What a move off the grid does: "stay" (default) or "slide" (pipeline.task.ReachTask.off_grid)."""
    clear: CLEARConfig = field(default_factory=CLEARConfig)
    """CLEAR's interpretation options (see pipeline.clear)."""
    chunk_runs: int = CHUNK_RUNS
    """Runs per engine call; bounds memory and sets the unit of parallel work (results do not depend on it)."""
    teacher: str = "paper"
    """The simulated teacher, ``NAME`` or ``NAME:key=value,...`` (pipeline.teacher.make_teacher):
    the paper's misled-goal oracle by default; recorded only when it is another, so the paper's
    summaries stay byte for byte as they were."""
    kernel: str = "numba"
    """How the engine advances an episode (pipeline.engine.KERNELS): "numba", the compiled
    kernel, or "numpy", whole-batch numpy operations; both give the reference's curves."""

    def __post_init__(self) -> None:
        if self.grid < 2:
            raise ValueError(f"--grid must be at least 2, got {self.grid}")
        if self.runs < 1:
            raise ValueError(f"--runs must be at least 1, got {self.runs}")
        if self.episodes < 2:
            raise ValueError(f"--episodes must be at least 2 (the AUC needs two points), got {self.episodes}")
        if self.chunk_runs < 1:
            raise ValueError(f"chunk_runs must be at least 1, got {self.chunk_runs}")
        from pipeline.engine import KERNELS

        if self.kernel not in KERNELS:
            raise ValueError(f"--kernel must be one of {', '.join(KERNELS)}, got {self.kernel!r}")
        if not 0.0 <= self.feedback_rate <= 1.0:
            raise ValueError(f"feedback rate {self.feedback_rate} is outside [0, 1]")
        from pipeline.task import OFF_GRID

        if self.off_grid not in OFF_GRID:
            raise ValueError(f"--off-grid must be one of {', '.join(OFF_GRID)}, got {self.off_grid!r}")
        if not self.placements:
            raise ValueError("no placement given")
        for x, y in self.placements:
            if not (0 <= x < self.grid and 0 <= y < self.grid):
                raise ValueError(f"placement ({x}, {y}) is outside the {self.grid}x{self.grid} grid")
        parse_algorithms(self.algorithms, self.clear)
        from pipeline.teacher import make_teacher

        make_teacher(self.teacher)

    @property
    def parsed_algorithms(self) -> tuple[Algorithm, ...]:
        return parse_algorithms(self.algorithms, self.clear)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of every field (placements as [x, y] lists)."""
        d = dataclasses.asdict(self)
        d["clear"] = self.clear.to_dict()
        d["placements"] = [list(p) for p in self.placements]
        d["algorithms"] = list(self.algorithms)
        if self.teacher == "paper":
            del d["teacher"]
        return d


@dataclass
class SweepResult:
    """Learning curves of a sweep.

    ``returns[(placement, algorithm)]`` has shape ``(runs, episodes)``: the
    return of each episode of each run. ``C[(placement, algorithm)]`` is the
    trust used (None for Q). ``p_star[placement]`` is the p* used as PS-p*'s C
    (:func:`pipeline.teacher.static_p_star`); ``p_star_measured[(placement,
    algorithm)]`` is the fraction of the feedback that learner received, over
    all its runs, that agrees with the true-goal oracle (None if it got none).
    ``feedback[(placement, algorithm)]`` is ``(6, runs)`` int64 per run (rows
    :data:`FEEDBACK_COUNTS`): the teacher's signals given, those agreeing with the true-goal
    oracle, the feedback values passed to the learner (pipeline.engine.BatchResult.passed)
    and those agreeing, and of the passed values those on pairs the teacher spoke about
    (kept or turned by the filter) and those of them agreeing; the rest were added by the
    filter (:func:`feedback_tallies` splits them).
    """

    config: SweepConfig
    returns: dict[tuple[tuple[int, int], str], np.ndarray]
    C: dict[tuple[tuple[int, int], str], float | None]
    p_star: dict[tuple[int, int], float]
    p_star_measured: dict[tuple[tuple[int, int], str], float | None]
    feedback: dict[tuple[tuple[int, int], str], np.ndarray]


@dataclass(frozen=True)
class _Chunk:
    """One engine call: every algorithm at one placement, for a slice of the runs."""

    placement: tuple[int, int]
    first_run: int
    runs: int
    algorithms: tuple[Algorithm, ...]
    sweep: int = 0
    """Which of :func:`run_sweeps`' configs the chunk belongs to."""


def placement_seed(root: int, placement: tuple[int, int]) -> int:
    """The engine seed of a placement: a 63-bit int from SeedSequence(root) keyed on (x, y)."""
    ss = np.random.SeedSequence(root, spawn_key=(int(placement[0]), int(placement[1])))
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def chunk_sizes(runs: int, chunk_runs: int) -> list[int]:
    """``runs`` cut into chunks of ``chunk_runs`` (the last one smaller if it does not divide)."""
    sizes = [chunk_runs] * (runs // chunk_runs)
    return sizes + [runs % chunk_runs] if runs % chunk_runs else sizes


def make_task(config: SweepConfig, placement: tuple[int, int]) -> ReachTask:
    """The paper's reaching task on ``config.grid`` with the distractor at ``placement``."""
    from pipeline.task import ReachTask

    return ReachTask(grid=config.grid, distractor=(placement[0], placement[1]), end_at_goal=config.end_at_goal,
                     off_grid=config.off_grid)


def sweep_p_star(config: SweepConfig, placement: tuple[int, int]) -> float:
    """p* of a placement under the sweep's teacher, known before any run: :func:`pipeline.teacher.static_p_star`."""
    from pipeline.teacher import make_teacher, static_p_star

    return static_p_star(make_task(config, placement), make_teacher(config.teacher), config.feedback_rate)


def _agent(config: SweepConfig, algorithm: Algorithm, p_star: float) -> AgentSpec:
    from pipeline.engine import AgentSpec

    if algorithm.kind == "q":
        return AgentSpec(kind="q")
    if algorithm.kind == "clear":
        # the engine takes CLEAR's C from clear.C
        return AgentSpec(kind="clear", clear=algorithm.clear if algorithm.clear is not None else config.clear)
    trust = p_star if algorithm.needs_p_star else algorithm.C
    assert trust is not None  # parse_algorithms gives every ps-<C> its C
    return AgentSpec(kind="ps", C=float(trust))


def run_chunk(config: SweepConfig, chunk: _Chunk) -> tuple[_Chunk, np.ndarray, np.ndarray]:
    """Run one chunk with the batched engine.

    Returns the chunk, its returns ``(n_algorithms, chunk.runs, episodes)`` and its
    feedback counts ``(n_algorithms, 6, chunk.runs)`` (see :attr:`SweepResult.feedback`).
    """
    from pipeline.engine import run_batch
    from pipeline.teacher import make_teacher

    p_star = sweep_p_star(config, chunk.placement)
    result = run_batch(
        make_task(config, chunk.placement),
        [_agent(config, a, p_star) for a in chunk.algorithms],
        runs=chunk.runs,
        episodes=config.episodes,
        seed=placement_seed(config.seed, chunk.placement),
        feedback_rate=config.feedback_rate,
        first_run=chunk.first_run,
        kernel=config.kernel,
        teacher=make_teacher(config.teacher),
    )
    counts = np.stack([result.feedback_given, result.feedback_agreeing, result.passed, result.passed_agreeing,
                       result.spoken, result.spoken_agreeing], axis=1)
    return chunk, np.asarray(result.returns, dtype=np.float64), counts.astype(np.int64)


def _parallel_results(configs: Sequence[SweepConfig], chunks: list[_Chunk], jobs: int, backend: str,
                      scheduler: str | None = None) -> Iterator[tuple[_Chunk, np.ndarray, np.ndarray]]:
    """Results of ``run_chunk`` for every chunk (with the config it names), in completion order."""
    from joblib import Parallel, delayed, parallel_config

    if backend == "loky" and (jobs == 1 or len(chunks) == 1):  # one chunk: starting workers would only cost time
        yield from (run_chunk(configs[c.sweep], c) for c in chunks)
        return
    if backend != "loky":
        # Ray's joblib backend is a multiprocessing pool, which returns no generator: its
        # results come as one list (chunk by chunk, so the sweep's files are the same)
        return_as = "list" if backend == "ray" else "generator_unordered"
        with _cluster_backend(backend, jobs, scheduler):
            yield from Parallel(return_as=return_as)(delayed(run_chunk)(configs[c.sweep], c) for c in chunks)
        return
    try:
        with parallel_config(backend="loky", n_jobs=jobs):
            yield from Parallel(return_as="generator_unordered")(delayed(run_chunk)(configs[c.sweep], c) for c in chunks)
    finally:
        release_workers()


@contextmanager
def _cluster_backend(backend: str, jobs: int, scheduler: str | None = None) -> Iterator[None]:
    """Inside it, joblib sends chunks to an existing Dask or Ray cluster.

    Dask: a client to ``scheduler`` (closed on exit) if given; else the current
    ``distributed.Client`` if one exists, else a new client to
    ``DASK_SCHEDULER_ADDRESS`` (dask's own setting; without it dask starts a
    local cluster). Ray: ``ray.init(address=RAY_ADDRESS or "auto")`` unless this
    process is connected already (then it stays connected; else it disconnects on exit).
    With ``jobs`` 1 every worker of the cluster is used.
    """
    import os

    from joblib import parallel_config

    check_backend(backend)
    n_jobs = -1 if jobs == 1 else jobs
    if backend == "dask":
        import distributed

        if scheduler is not None:
            with distributed.Client(scheduler) as client:  # type: ignore[no-untyped-call]
                with parallel_config(backend="dask", n_jobs=n_jobs, client=client):
                    yield
            return
        try:
            distributed.get_client()
        except ValueError:
            distributed.Client()  # type: ignore[no-untyped-call]  # becomes the default client joblib's dask backend uses
        with parallel_config(backend="dask", n_jobs=n_jobs):
            yield
        return
    import ray
    from ray.util.joblib import register_ray

    connect = not ray.is_initialized()
    if connect:
        ray.init(address=os.environ.get("RAY_ADDRESS", "auto"), logging_level="ERROR", log_to_driver=False)
    register_ray()
    try:
        with parallel_config(backend="ray", n_jobs=n_jobs):
            yield
    finally:
        if connect:
            ray.shutdown()


def release_workers() -> None:
    """Stop loky's worker processes and wait for them to exit.

    joblib keeps its loky workers alive for reuse, and they used to outlive the command
    that started them; a sweep pays their start-up again (~1 s) rather than leave them.
    Call it only after a loky ``Parallel`` ran: with no executor yet, loky would start its
    resource tracker just to stop nothing.
    """
    from joblib.externals.loky import get_reusable_executor

    get_reusable_executor().shutdown(wait=True)


def default_jobs() -> int:
    """Worker processes when none are asked for: the cores this process may use."""
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def check_parallel(jobs: int, backend: str) -> None:
    """Fail fast (ValueError, one line) on ``jobs`` < 1 or a backend that cannot be used."""
    if jobs < 1:
        raise ValueError(f"--jobs must be at least 1, got {jobs}")
    check_backend(backend)


def check_backend(backend: str) -> None:
    """Fail fast (ValueError, one line) if ``backend`` is unknown or its extra is not installed."""
    import importlib.util

    if backend not in BACKENDS:
        raise ValueError(f"--backend: unknown backend {backend!r} (use {', '.join(BACKENDS)})")
    if backend == "dask" and importlib.util.find_spec("distributed") is None:
        raise ValueError("--backend dask needs Dask: pip install 'clear-study[dask]'")
    if backend == "ray" and importlib.util.find_spec("ray") is None:
        raise ValueError("--backend ray needs Ray: pip install 'clear-study[ray]'")


def run_sweep(
    config: SweepConfig,
    jobs: int = 1,
    backend: str = "loky",
    progress: Callable[[int], None] | None = None,
    on_total: Callable[[int], None] | None = None,
    algorithms: Sequence[Algorithm] | None = None,
    scheduler: str | None = None,
    on_placement: Callable[[SweepResult], None] | None = None,
) -> SweepResult:
    """Run the whole sweep; the result does not depend on ``jobs`` or ``backend``.

    Every algorithm of a placement runs in lockstep in one engine call per
    chunk. ``on_total(n)`` is called once with the number of agent-episodes to
    run and ``progress(k)`` after each chunk with the number just run.
    ``algorithms`` replaces ``config.algorithms`` (unique names), e.g. to run
    several CLEAR variants together; results are keyed by their names. ``scheduler``
    (with ``backend="dask"``): the address of the Dask scheduler to send the chunks to.
    ``on_placement(part)`` is called as soon as every chunk of a placement is in, with that
    placement's result alone (a config of that one placement), while the workers compute
    the others: a caller can summarise and draw it there instead of after the sweep.
    """
    (result,) = run_sweeps([config], jobs, backend, progress, on_total, algorithms, scheduler, on_placement)
    return result


def run_sweeps(
    configs: Sequence[SweepConfig],
    jobs: int = 1,
    backend: str = "loky",
    progress: Callable[[int], None] | None = None,
    on_total: Callable[[int], None] | None = None,
    algorithms: Sequence[Algorithm] | None = None,
    scheduler: str | None = None,
    on_placement: Callable[[SweepResult], None] | None = None,
) -> list[SweepResult]:
    """Several sweeps through one pool of workers: each result is :func:`run_sweep`'s of its config.

    The chunks of every sweep are sent to the workers together, so a benchmark of many
    sweeps (teachers, say) starts its workers once and keeps both busy to the end, instead
    of idling at each sweep's last chunk. ``algorithms`` (if given) replaces every config's;
    ``on_placement`` is :func:`run_sweep`'s, for every sweep's placements.
    """
    check_parallel(jobs, backend)
    if scheduler is not None and backend != "dask":
        raise ValueError(f"--scheduler is the address of a Dask scheduler; it needs the dask backend, not {backend}")
    chosen = [config.parsed_algorithms if algorithms is None else tuple(algorithms) for config in configs]
    for names in chosen:
        if len({a.name for a in names}) != len(names):
            raise ValueError("algorithm names must be unique")
    chunks: list[_Chunk] = []
    for index, (config, algs) in enumerate(zip(configs, chosen)):
        sizes = chunk_sizes(config.runs, config.chunk_runs)
        starts = [sum(sizes[:i]) for i in range(len(sizes))]
        chunks += [_Chunk(p, first, n, algs, index) for p in config.placements for first, n in zip(starts, sizes)]
    if on_total is not None:
        on_total(sum(len(algs) * c.runs * c.episodes * len(c.placements) for c, algs in zip(configs, chosen)))

    parts: dict[tuple[int, tuple[int, int], int], tuple[np.ndarray, np.ndarray]] = {}
    waiting = {(c.sweep, c.placement): 0 for c in chunks}
    for c in chunks:
        waiting[(c.sweep, c.placement)] += 1
    for chunk, returns, counts in _parallel_results(configs, chunks, jobs, backend, scheduler):
        parts[(chunk.sweep, chunk.placement, chunk.first_run)] = (returns, counts)
        if progress is not None:
            progress(returns.size)
        waiting[(chunk.sweep, chunk.placement)] -= 1
        if on_placement is not None and not waiting[(chunk.sweep, chunk.placement)]:
            alone = dataclasses.replace(configs[chunk.sweep], placements=(chunk.placement,))
            on_placement(_sweep_result(alone, chosen[chunk.sweep], {
                key[1:]: part for key, part in parts.items() if key[:2] == (chunk.sweep, chunk.placement)}))
    return [_sweep_result(config, algs, {key[1:]: part for key, part in parts.items() if key[0] == index})
            for index, (config, algs) in enumerate(zip(configs, chosen))]


def _sweep_result(config: SweepConfig, algorithms: tuple[Algorithm, ...],
                  parts: dict[tuple[tuple[int, int], int], tuple[np.ndarray, np.ndarray]]) -> SweepResult:
    """One sweep's result from its chunks' ``(returns, counts)`` keyed by (placement, first run)."""
    sizes = chunk_sizes(config.runs, config.chunk_runs)
    starts = [sum(sizes[:i]) for i in range(len(sizes))]
    returns_by_cell: dict[tuple[tuple[int, int], str], np.ndarray] = {}
    C_by_cell: dict[tuple[tuple[int, int], str], float | None] = {}
    p_star: dict[tuple[int, int], float] = {}
    p_star_measured: dict[tuple[tuple[int, int], str], float | None] = {}
    feedback: dict[tuple[tuple[int, int], str], np.ndarray] = {}
    for placement in config.placements:
        p_star[placement] = sweep_p_star(config, placement)
        chunk_parts = [parts[(placement, first)] for first in starts]
        counts = np.concatenate([part[1] for part in chunk_parts], axis=2)  # (n_algorithms, 6, runs)
        for row, a in enumerate(algorithms):
            returns_by_cell[(placement, a.name)] = np.concatenate([part[0][row] for part in chunk_parts], axis=0)
            C_by_cell[(placement, a.name)] = p_star[placement] if a.needs_p_star else a.C
            given, agreeing = counts[row, 0].sum(), counts[row, 1].sum()  # integers: exact in any order
            p_star_measured[(placement, a.name)] = float(agreeing / given) if given else None
            feedback[(placement, a.name)] = counts[row]
    return SweepResult(config, returns_by_cell, C_by_cell, p_star, p_star_measured, feedback)


#: The rows of :attr:`SweepResult.feedback`.
FEEDBACK_COUNTS: tuple[str, ...] = ("given", "given_agreeing", "passed", "passed_agreeing", "spoken",
                                    "spoken_agreeing")


def feedback_tallies(counts: np.ndarray) -> dict[str, np.ndarray]:
    """Per run, the feedback the learner was told, split by where it came from.

    ``counts``: ``(6, runs)`` as :attr:`SweepResult.feedback`. Returns ``(runs,)`` int64 arrays:
    ``spoken`` / ``spoken_agreeing``, the values on pairs the teacher spoke about (kept or
    turned) and how many have the sign of the truth; ``added`` / ``added_agreeing``, the
    values the filter added where the Δ it read was 0, likewise.
    """
    counts = np.asarray(counts, dtype=np.int64)
    return {"spoken": counts[4], "spoken_agreeing": counts[5], "added": counts[2] - counts[4],
            "added_agreeing": counts[3] - counts[5]}


def feedback_accuracy(counts: np.ndarray) -> dict[str, Any]:
    """Per run and pooled, the share of feedback that agrees with the true-goal oracle.

    ``counts``: ``(6, runs)`` as :attr:`SweepResult.feedback` (its first four rows are read). ``learner``: of the
    values passed to the learner (CLEAR's output for CLEAR, the teacher's Δ for Policy
    Shaping; one per action and step, non-zero only; none for Q-learning); ``teacher``:
    of the raw signals the teacher gave in the same runs. ``runs`` lists each run's
    share (None where a run had none), ``pooled`` is over all runs' counts.
    """
    def share(agree: np.ndarray, total: np.ndarray) -> dict[str, Any]:
        runs = [float(a / t) if t else None for a, t in zip(agree, total)]
        defined = [r for r in runs if r is not None]
        return {"pooled": float(agree.sum() / total.sum()) if total.sum() else None,
                "mean_over_runs": float(np.mean(defined)) if defined else None, "runs": runs}

    return {"learner": share(counts[3], counts[2]), "teacher": share(counts[1], counts[0])}


# --- outputs --------------------------------------------------------------------------------


def curve_key(placement: tuple[int, int], algorithm: str) -> str:
    """The curves.npz key of one cell: ``"{x}_{y}_{algorithm}"``, e.g. ``"14_0_ps-0.25"``."""
    return f"{placement[0]}_{placement[1]}_{algorithm}"


def figure_name(placement: tuple[int, int]) -> str:
    """File name of a placement's Fig. 4-style plot: ``fig4_{x}_{y}.png``."""
    return f"fig4_{placement[0]}_{placement[1]}.png"


def _cell_seed(root: int, placement: tuple[int, int], algorithm: str) -> int:
    import zlib

    ss = np.random.SeedSequence(root, spawn_key=(int(placement[0]), int(placement[1]), zlib.crc32(algorithm.encode())))
    return int(ss.generate_state(1)[0])


class PlacementOutputs(NamedTuple):
    """What the outputs hold of one placement (:func:`placement_outputs`)."""

    results: list[dict[str, Any]]
    """Its entries of summary.json's ``results``, one per algorithm."""
    tests: dict[str, Any]
    """Its entry of summary.json's ``placements`` (p*, ANOVA, Tukey HSD)."""
    figure: bytes | None
    """Its Fig. 4-style PNG (None: not drawn, as :func:`summarise` needs none)."""


def placement_outputs(result: SweepResult, placement: tuple[int, int], figure: bool = True) -> PlacementOutputs:
    """One placement's summary entries and (with ``figure``) its Fig. 4 PNG, from a result that
    holds it: the whole sweep's, or the part :func:`run_sweep` gives ``on_placement``; the
    same whichever.

    Per algorithm: ``auc_mean``, the mean over runs of the trapezoid AUC, and ``auc_ci95``,
    its 95% percentile bootstrap CI (seeded from the sweep seed and the cell); per
    placement: the one-way ANOVA p across all algorithms and the Tukey HSD p of every pair.
    """
    from pipeline.stats import anova_p, auc, bootstrap_mean_ci, tukey_pairs

    config = result.config
    names = list(config.algorithms)
    aucs = {name: auc(result.returns[(placement, name)]) for name in names}
    results = []
    for name in names:
        lo, hi = bootstrap_mean_ci(aucs[name], _cell_seed(config.seed, placement, name))
        C = result.C[(placement, name)]
        results.append(
            {
                "placement": list(placement),
                "algorithm": name,
                "C": None if C is None else float(C),
                "runs": int(aucs[name].size),
                "auc_mean": float(aucs[name].mean()),
                "auc_ci95": [lo, hi],
                "p_star": result.p_star[placement],
                "feedback_accuracy": feedback_accuracy(result.feedback[(placement, name)]),
            }
        )
    tests = {
        "placement": list(placement),
        "label": placement_label(placement, config.grid),
        "p_star": result.p_star[placement],
        "p_star_measured": {name: result.p_star_measured[(placement, name)] for name in names},
        "anova_p": anova_p([aucs[n] for n in names]),
        "tukey_hsd_p": tukey_pairs(aucs),
    }
    return PlacementOutputs(results, tests, _figure(result, placement) if figure else None)


def _figure(result: SweepResult, placement: tuple[int, int]) -> bytes:
    """The placement's Fig. 4-style PNG, drawn from the float64 arrays curves.npz saves (the
    same values, so the same figure as one drawn from the saved file)."""
    from pipeline.plots import learning_curves_png

    config = result.config
    legend = {
        (f"ps-pstar (C = p* = {result.p_star[placement]:.3f})" if a == "ps-pstar" else a):
            np.asarray(result.returns[(placement, a)], dtype=np.float64)
        for a in config.algorithms
    }
    title = f"Distractor {placement_label(placement, config.grid)} = {placement}, {config.grid}x{config.grid}"
    return learning_curves_png(legend, title)


def summarise(result: SweepResult, versions: dict[str, str] | None = None) -> dict[str, Any]:
    """The content of summary.json: config, versions, per-cell AUC stats, per-placement tests.

    ``results`` has one entry per placement × algorithm and ``placements`` one per placement
    (:func:`placement_outputs`).
    """
    return _summary(result, versions, [placement_outputs(result, p, figure=False) for p in result.config.placements])


def _summary(result: SweepResult, versions: dict[str, str] | None, parts: list[PlacementOutputs]) -> dict[str, Any]:
    return {
        "config": result.config.to_dict(),
        "versions": versions if versions is not None else package_versions(),
        "curves": "curves.npz: key '{x}_{y}_{algorithm}' -> float64 (runs, episodes) episode returns",
        "results": [entry for part in parts for entry in part.results],
        "placements": [part.tests for part in parts],
    }


def write_outputs(result: SweepResult, out: str | Path, versions: dict[str, str] | None = None,
                  prepared: Mapping[tuple[int, int], PlacementOutputs] | None = None) -> dict[str, Any]:
    """Write summary.json, table1.md, table1.csv, curves.npz and one fig4 PNG per placement.

    ``prepared``: placements already summarised and drawn (:func:`placement_outputs`, e.g.
    from :func:`run_sweep`'s ``on_placement`` while the sweep ran); the files are the same.
    Every file is written atomically; summary.json is written last, so its
    presence means the directory is complete. Returns the summary dict.
    """
    from pathlib import Path

    from pipeline.tables import table1_csv, table1_markdown, table1_rows

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    config = result.config
    done = prepared or {}
    parts = [done[p] if p in done and done[p].figure is not None else placement_outputs(result, p)
             for p in config.placements]
    summary = _summary(result, versions, parts)
    write_atomic(
        out / "curves.npz",
        npz_bytes({curve_key(p, a): result.returns[(p, a)] for p in config.placements for a in config.algorithms}),
    )
    for placement, part in zip(config.placements, parts):
        assert part.figure is not None  # drawn above
        write_atomic(out / figure_name(placement), part.figure)
    rows = table1_rows(summary["results"], config.grid)
    write_atomic(out / "table1.md", table1_markdown(rows).encode())
    write_atomic(out / "table1.csv", table1_csv(rows).encode())
    write_atomic(out / "summary.json", json_bytes(summary))
    return summary
