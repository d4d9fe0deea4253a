"""Every learner gives the same learning curves, from the same random numbers, on every path:
the plain reference (the steppers of pipeline.learners in a loop), the batched engine with
either kernel, and live teaching (the same steppers driven one answer at a time).

The paths and the learners are parametrized from their registries, so a learner registered
in pipeline.learners.LEARNERS without agents here, or without a twin on any path, fails.

The reference is slow (scikit-learn's naive Bayes asked once per action and step), so each of
its runs is computed once for the module and every path compares with that one run; the
paths' further runs are compared with each other."""

import functools
import itertools

import numpy as np
import pytest

from pipeline.clear import CLEAR_OPTIONS, CLEARConfig
from pipeline.engine import AGENT_KINDS, KERNELS, AgentSpec, run_batch
from pipeline.filters import FILTERS
from pipeline.learners import LEARNERS
from pipeline.reference import run_reference
from pipeline.task import ReachTask
from pipeline.teach import TeachLearner, TeachPlan
from pipeline.teacher import FEEDBACK_RATE, TEACHERS, PaperTeacher, make_teacher, teacher_answer

RUNS, EPISODES, SEED = 3, 30, 12
#: The paths a learner runs on besides the reference: the engine's two kernels and live teaching.
PATHS = KERNELS + ("teach",)

#: The options of issue 10; the others are crossed in full.
NEW_OPTIONS = ("prior", "prediction", "filter_at")
CROSSED = [name for name in CLEAR_OPTIONS if name not in NEW_OPTIONS]
# Every combination of the first four options (new ones at their defaults), then each new
# option's alternative alone, all of them together, and all of them with every other
# option at its alternative.
CLEAR_AGENTS = [AgentSpec("clear", clear=CLEARConfig(**dict(zip(CROSSED, values))))
                for values in itertools.product(*(CLEAR_OPTIONS[name] for name in CROSSED))]
CLEAR_AGENTS += [AgentSpec("clear", clear=CLEARConfig(**{name: CLEAR_OPTIONS[name][1]})) for name in NEW_OPTIONS]
CLEAR_AGENTS += [AgentSpec("clear", clear=CLEARConfig(**{name: CLEAR_OPTIONS[name][1] for name in NEW_OPTIONS})),
                 AgentSpec("clear", clear=CLEARConfig(**{name: values[1] for name, values in CLEAR_OPTIONS.items()}))]
#: Per feedback filter (pipeline.filters.FILTERS), the settings every path runs it with: its
#: defaults, and each parameter away from its default (temperatures that soften naive Bayes
#: enough for the gate and the posterior to move, the online accuracy off, extreme trusts).
FILTER_AGENTS = {
    "clear": [AgentSpec("clear")],
    "none": [AgentSpec("clear", clear=CLEARConfig(filter="none")),
             AgentSpec("clear", clear=CLEARConfig(filter="none", before_training="keep", C=0.9))],
    "clear-gated": [AgentSpec("clear", clear=CLEARConfig(filter="clear-gated")),
                    AgentSpec("clear", clear=CLEARConfig(filter="clear-gated", prior="uniform",
                                                         filter_params={"threshold": 0.6, "temperature": 30.0}))],
    "clear-bayes": [AgentSpec("clear", clear=CLEARConfig(filter="clear-bayes")),
                    AgentSpec("clear", clear=CLEARConfig(filter="clear-bayes", filter_params={"online": 0.0})),
                    AgentSpec("clear", clear=CLEARConfig(filter="clear-bayes", C=1.0, features="raw",
                                                         filter_params={"temperature": 20.0, "prior_strength": 2.0})),
                    AgentSpec("clear", clear=CLEARConfig(filter="clear-bayes", C=0.3, prior="uniform",
                                                         filter_params={"temperature": 8.0}))],
    "rime": [AgentSpec("clear", clear=CLEARConfig(filter="rime")),
             AgentSpec("clear", clear=CLEARConfig(filter="rime", filter_params={"keep_above": 0.6, "flip_below": 0.3,
                                                                                "temperature": 5.0}))],
}
#: Per learner kind, every setting the equivalence test runs it with; one entry per registered learner.
AGENTS_BY_KIND = {
    "q": [AgentSpec("q")],
    "ps": [AgentSpec("ps", C=c) for c in (0.0, 0.5, 1.0, 0.25, 0.9)],
    "clear": CLEAR_AGENTS,
}
AGENTS = [agent for kind in ("q", "ps", "clear") for agent in AGENTS_BY_KIND[kind]]

_reference_run = functools.cache(run_reference)


def reference_run(task, agent, episodes, seed, run=0, feedback_rate=FEEDBACK_RATE, teacher=None):
    """:func:`pipeline.reference.run_reference`, each distinct run computed once for the module."""
    return _reference_run(task, agent, episodes, seed, run, feedback_rate, teacher)


@pytest.fixture(params=KERNELS)
def kernel(request):
    return request.param


@pytest.fixture(params=PATHS)
def path(request):
    return request.param


def teach_like_the_engine(plan: TeachPlan, seed: int, feedback_rate: float = FEEDBACK_RATE,
                          teacher=None) -> TeachLearner:
    """Answer every taught step as the engine's simulated teacher would
    (pipeline.teacher.teacher_answer from the step's feedback uniform); a session is run 0."""
    model = teacher or PaperTeacher()
    tables = model.tables(plan.task, feedback_rate)
    accuracy = float(model.run_accuracy(seed, np.array([0]))[0])
    learner = TeachLearner(plan, seed)
    while not learner.done_:
        learner.answer(teacher_answer(tables, learner.state_, learner.action_, learner.feedback_uniform_, accuracy))
    return learner


def assert_teach_same(task, agents, runs, episodes, feedback_rate, teacher=None):
    """The teach path: a session's learner is run 0 of its seed, so the runs are seeds SEED, SEED + 1, ...

    Run 0 of SEED is the reference's own (the one the engine paths compare with); each later
    seed's session equals the compiled engine's run 0 of that seed, which the engine paths hold
    to the reference."""
    for run in range(runs):
        engine = None if run == 0 else run_batch(task, agents, 1, episodes, SEED + run, feedback_rate=feedback_rate,
                                                 kernel=KERNELS[0], teacher=teacher)
        for i, agent in enumerate(agents):
            learner = teach_like_the_engine(TeachPlan(task, agent, episodes, 0), SEED + run, feedback_rate, teacher)
            if engine is not None:
                np.testing.assert_array_equal(learner.returns_, engine.returns[i, 0], err_msg=f"{agent} run {run}")
                if agent.kind == "clear":
                    model = engine.classifiers[i]
                    np.testing.assert_array_equal(learner.model_.trained_, model.trained_[:1])
                    np.testing.assert_array_equal(learner.model_.class_count_[0], model.class_count_[0])
                    np.testing.assert_array_equal(learner.model_.feature_count_[0], model.feature_count_[0])
                continue
            reference = reference_run(task, agent, episodes, SEED, 0, feedback_rate, teacher)
            assert np.all(np.isfinite(reference.returns))
            np.testing.assert_array_equal(learner.returns_, reference.returns, err_msg=f"{agent} run {run}")
            if reference.classifier is not None:
                np.testing.assert_array_equal(learner.model_.class_count_[0], reference.classifier.class_count_)
                np.testing.assert_array_equal(learner.model_.feature_count_[0], reference.classifier.feature_count_)
            elif agent.kind == "clear":
                assert not learner.model_.trained_[0]


def assert_same(task, agents, runs=RUNS, episodes=EPISODES, feedback_rate=0.8, *, kernel=None, path=None, teacher=None,
                reference_runs=None):
    """Every agent on ``path`` (an engine kernel or "teach") equals the reference, bit for bit.

    ``reference_runs``: how many of the runs are held to the reference (default all); on a
    kernel path the later runs are held to the other kernel's (the teach path holds its later
    seeds to the engine anyway)."""
    path = path or kernel
    if path == "teach":
        return assert_teach_same(task, agents, runs, episodes, feedback_rate, teacher)
    batch = run_batch(task, agents, runs, episodes, SEED, feedback_rate=feedback_rate, kernel=path, teacher=teacher)
    reference_runs = runs if reference_runs is None else reference_runs
    twin = None if reference_runs >= runs else run_batch(task, agents, runs, episodes, SEED, feedback_rate=feedback_rate,
                                                        kernel=next(k for k in KERNELS if k != path), teacher=teacher)
    for i, agent in enumerate(agents):
        for run in range(runs):
            if twin is not None and run >= reference_runs:
                for field in ("returns", "feedback_given", "feedback_agreeing", "passed", "passed_agreeing", "spoken",
                              "spoken_agreeing"):
                    np.testing.assert_array_equal(getattr(batch, field)[i, run], getattr(twin, field)[i, run],
                                                  err_msg=f"{field} of {agent} run {run}")
                if agent.kind == "clear":
                    np.testing.assert_array_equal(batch.classifiers[i].class_count_[run], twin.classifiers[i].class_count_[run])
                    np.testing.assert_array_equal(batch.classifiers[i].feature_count_[run],
                                                  twin.classifiers[i].feature_count_[run])
                continue
            reference = reference_run(task, agent, episodes, SEED, run, feedback_rate, teacher)
            assert np.all(np.isfinite(reference.returns))
            np.testing.assert_array_equal(batch.returns[i, run], reference.returns, err_msg=f"{agent} run {run}")
            assert batch.feedback_given[i, run] == reference.feedback_given
            assert batch.feedback_agreeing[i, run] == reference.feedback_agreeing
            assert batch.passed[i, run] == reference.passed, f"{agent} run {run}"
            assert batch.passed_agreeing[i, run] == reference.passed_agreeing, f"{agent} run {run}"
            assert batch.spoken[i, run] == reference.spoken, f"{agent} run {run}"
            assert batch.spoken_agreeing[i, run] == reference.spoken_agreeing, f"{agent} run {run}"
            if agent.kind == "clear" and reference.classifier is not None:
                np.testing.assert_array_equal(batch.classifiers[i].class_count_[run],
                                              reference.classifier.class_count_)
                np.testing.assert_array_equal(batch.classifiers[i].feature_count_[run],
                                              reference.classifier.feature_count_)
    return batch


def test_every_registered_learner_has_its_settings_here():
    # A new learner must bring its settings to this test, and a kind the engine accepts to AgentSpec.
    assert list(AGENTS_BY_KIND) == list(LEARNERS) == list(AGENT_KINDS)


def test_every_registered_filter_has_its_settings_here():
    assert list(FILTER_AGENTS) == list(FILTERS)
    assert all(agent.clear.filter == name for name, agents in FILTER_AGENTS.items() for agent in agents)


@pytest.mark.parametrize("name", list(FILTERS))
def test_every_filter_matches_the_reference_on_every_path(name, path):
    # the spoken/added tallies are compared too (assert_same); run 0 with the reference, run 1 across the paths
    assert_same(ReachTask(grid=5, distractor=(0, 4)), FILTER_AGENTS[name], runs=2, episodes=25, path=path,
                reference_runs=1)


def test_every_filter_changes_what_the_learner_is_told(kernel):
    # Guards the test above: each filter takes its own path through every kernel.
    task = ReachTask(grid=5, distractor=(0, 4))
    agents = [agents[0] for agents in FILTER_AGENTS.values()]
    batch = run_batch(task, agents, 2, 40, SEED, kernel=kernel)
    told = {(batch.passed[i].tobytes(), batch.spoken_agreeing[i].tobytes()) for i in range(len(agents))}
    assert len(told) == len(agents)
    # Policy Shaping on the raw Δ is told only where the teacher spoke
    np.testing.assert_array_equal(batch.passed[1], batch.spoken[1])
    assert (batch.passed[0] > batch.spoken[0]).all()  # the paper's rule ADDs


def test_filters_share_the_random_numbers():
    # paired seeds: the filter is not part of the stream key
    assert len({agent.stream_key for agents in FILTER_AGENTS.values() for agent in agents[:1]}) == 1


@pytest.mark.parametrize("kind", list(LEARNERS))
def test_every_learner_and_option_matches_the_reference_on_every_path(kind, path):
    assert_same(ReachTask(grid=5, distractor=(0, 4)), AGENTS_BY_KIND[kind], runs=2, episodes=25, path=path)


@pytest.mark.parametrize("name", list(TEACHERS))
def test_every_teacher_model_matches_the_reference_on_every_path(name, path):
    # horizons and tolerances small enough that a 5x5 grid has pairs on both sides of them
    teacher = make_teacher({"myopic": "myopic:horizon=1", "skip": "skip:horizon=2", "crowd": "crowd:a=2,b=2"}.get(name, name))
    agents = [AgentSpec("q"), AgentSpec("ps", C=0.9), AgentSpec("clear")]
    batch = assert_same(ReachTask(grid=5, distractor=(0, 4)), agents, runs=2, episodes=25, path=path, teacher=teacher,
                        reference_runs=1)  # run 1 across the paths
    if batch is not None:
        assert batch.feedback_given.sum() > 0


@pytest.mark.parametrize("distractor", [(0, 0), (4, 3), (4, 4)])
def test_q_policy_shaping_and_clear_match_the_reference(distractor, path):
    assert_same(ReachTask(grid=5, distractor=distractor), AGENTS[:6] + [
        CLEAR_AGENTS[0], AgentSpec("clear", clear=CLEARConfig(features="raw"))], path=path)


@pytest.mark.parametrize("name", NEW_OPTIONS)
def test_each_new_option_changes_the_curves(name, kernel):
    # Guards the equivalence above: each alternative really takes another path.
    task = ReachTask(grid=5, distractor=(0, 4))
    default, other = AgentSpec("clear"), AgentSpec("clear", clear=CLEARConfig(**{name: CLEAR_OPTIONS[name][1]}))
    batch = run_batch(task, [default, other], 3, 40, SEED, kernel=kernel)
    assert not np.array_equal(batch.returns[0], batch.returns[1])
    assert not np.array_equal(batch.passed_agreeing[0], batch.passed_agreeing[1])


def test_sampled_predictions_are_seeded(kernel):
    task, agent = ReachTask(grid=5, distractor=(0, 4)), AgentSpec("clear", clear=CLEARConfig(prediction="sample"))
    first, again = (run_batch(task, [agent], 2, 30, SEED, kernel=kernel) for _ in range(2))
    np.testing.assert_array_equal(first.returns, again.returns)
    assert not np.array_equal(first.returns, run_batch(task, [agent], 2, 30, SEED + 1, kernel=kernel).returns)


def test_off_grid_slide_matches_the_reference(path):
    agents = [AgentSpec("q"), AgentSpec("ps", C=0.9), CLEAR_AGENTS[0], CLEAR_AGENTS[-1]]
    slide = ReachTask(grid=5, distractor=(0, 4), off_grid="slide")
    assert_same(slide, agents, path=path)
    stay = ReachTask(grid=5, distractor=(0, 4))
    assert not all(np.array_equal(reference_run(slide, agent, EPISODES, SEED).returns,
                                  reference_run(stay, agent, EPISODES, SEED).returns)
                   for agent in agents)


def test_curves_differ_between_algorithms(kernel):
    # Guards the test above against comparing something trivially constant.
    batch = run_batch(ReachTask(grid=5), AGENTS[:2] + CLEAR_AGENTS[:1], RUNS, EPISODES, SEED, kernel=kernel)
    assert len({batch.returns[i].tobytes() for i in range(3)}) == 3


def test_variants_match_the_reference(path):
    agents = [AgentSpec("q"), AgentSpec("ps", C=0.75), CLEAR_AGENTS[0], CLEAR_AGENTS[-1], FILTER_AGENTS["clear-gated"][1],
              FILTER_AGENTS["clear-bayes"][0]]
    assert_same(ReachTask(grid=5, end_at_goal=True, distractor=(0, 4)), agents, path=path)
    assert_same(ReachTask(grid=4, start=(0, 2), goal=(2, 1), distractor=(2, 3), steps=7), agents, path=path)
    assert_same(ReachTask(grid=5, actions=(0, 1, 3, 5, 7)), agents, feedback_rate=0.3, path=path)


def test_chunked_runs_equal_one_call(kernel):
    task, agents = ReachTask(grid=5), [AgentSpec("q"), AgentSpec("ps", C=0.9), CLEAR_AGENTS[0]]
    whole = run_batch(task, agents, 3, 10, SEED, kernel=kernel)
    head = run_batch(task, agents, 2, 10, SEED, kernel=kernel)
    tail = run_batch(task, agents, 1, 10, SEED, first_run=2, kernel=kernel)
    np.testing.assert_array_equal(whole.returns, np.concatenate([head.returns, tail.returns], axis=1))
    alone = run_batch(task, agents[2:], 3, 10, SEED, kernel=kernel)
    np.testing.assert_array_equal(alone.returns[0], whole.returns[2])
    np.testing.assert_array_equal(alone.classifiers[0].feature_count_, whole.classifiers[2].feature_count_)


def test_seed_determines_the_result(kernel):
    task = ReachTask(grid=5)
    a, b = (run_batch(task, AGENTS[:3], 2, 10, 1, kernel=kernel) for _ in range(2))
    np.testing.assert_array_equal(a.returns, b.returns)
    assert not np.array_equal(a.returns, run_batch(task, AGENTS[:3], 2, 10, 2, kernel=kernel).returns)


def test_fallback_when_feedback_rules_out_every_action(path):
    # With only "stay" and "N", both are optimal in the top row (N bumps the edge), so
    # C = 0 gives Pr_c = 0 to both there and the policy falls back to Boltzmann.
    task = ReachTask(grid=4, actions=(0, 1), distractor=(0, 3))
    assert_same(task, [AgentSpec("ps", C=0.0), AgentSpec("ps", C=1.0)], runs=2, episodes=20, path=path)
    assert np.all(np.isfinite(reference_run(task, AgentSpec("ps", C=0.0), 20, SEED).returns))


def test_extreme_trust_tiny_grids_and_constant_feedback(path):
    agents = [AgentSpec("ps", C=1.0), AgentSpec("clear", clear=CLEARConfig(C=1.0)),
              AgentSpec("clear", clear=CLEARConfig(C=0.0, before_training="keep"))]
    for task in (ReachTask(grid=2), ReachTask(grid=3, distractor=(2, 2)), ReachTask(grid=3, start=(2, 2))):
        assert_same(task, agents, runs=2, episodes=15, feedback_rate=1.0, path=path)


def test_the_two_kernels_give_identical_results():
    # Beyond the curves: the same feedback counts, p* and final classifiers, bit for bit,
    # on a longer run where CLEAR trains, end-at-goal freezes rows and Δ grows large.
    agents = [AgentSpec("q"), AgentSpec("ps", C=0.1), AgentSpec("ps", C=1.0)] + CLEAR_AGENTS[::5] + CLEAR_AGENTS[-5:]
    agents += [agent for name in FILTERS if name != "clear" for agent in FILTER_AGENTS[name]]
    for task in (ReachTask(grid=6, distractor=(5, 4)), ReachTask(grid=5, end_at_goal=True),
                 ReachTask(grid=5, distractor=(0, 4), off_grid="slide")):
        numba, numpy = (run_batch(task, agents, 4, 120, SEED, kernel=k) for k in ("numba", "numpy"))
        np.testing.assert_array_equal(numba.returns, numpy.returns)
        np.testing.assert_array_equal(numba.feedback_given, numpy.feedback_given)
        np.testing.assert_array_equal(numba.feedback_agreeing, numpy.feedback_agreeing)
        np.testing.assert_array_equal(numba.p_star, numpy.p_star)
        np.testing.assert_array_equal(numba.passed, numpy.passed)
        np.testing.assert_array_equal(numba.passed_agreeing, numpy.passed_agreeing)
        np.testing.assert_array_equal(numba.spoken, numpy.spoken)
        np.testing.assert_array_equal(numba.spoken_agreeing, numpy.spoken_agreeing)
        for i, model in numpy.classifiers.items():
            np.testing.assert_array_equal(numba.classifiers[i].feature_count_, model.feature_count_)
            np.testing.assert_array_equal(numba.classifiers[i].class_count_, model.class_count_)


def test_an_unknown_kernel_is_refused():
    with pytest.raises(ValueError, match="kernel must be one of"):
        run_batch(ReachTask(grid=3), [AgentSpec("q")], 1, 2, SEED, kernel="cuda")


def test_passes_over_consecutive_runs_give_the_same_results(monkeypatch):
    # The compiled kernel splits a batch into cache-sized passes; force one run per pass.
    import pipeline.engine

    monkeypatch.setattr(pipeline.engine, "PASS_TABLE_BYTES", 1)
    task, agents = ReachTask(grid=5, distractor=(0, 4)), [AgentSpec("q"), AgentSpec("ps", C=0.9)] + CLEAR_AGENTS[:2]
    calls = []
    passes = run_batch(task, agents, 4, 25, SEED, kernel="numba", progress=calls.append)
    whole = run_batch(task, agents, 4, 25, SEED, kernel="numpy")
    # one pass per run: every call reports episodes of one run's rows
    assert all(c % len(agents) == 0 and c <= len(agents) * 25 for c in calls) and sum(calls) == len(agents) * 4 * 25
    np.testing.assert_array_equal(passes.returns, whole.returns)
    np.testing.assert_array_equal(passes.feedback_given, whole.feedback_given)
    np.testing.assert_array_equal(passes.feedback_agreeing, whole.feedback_agreeing)
    np.testing.assert_array_equal(passes.p_star, whole.p_star)
    assert passes.classifiers.keys() == whole.classifiers.keys() == {2, 3}
    for i, model in whole.classifiers.items():
        np.testing.assert_array_equal(passes.classifiers[i].feature_count_, model.feature_count_)
        np.testing.assert_array_equal(passes.classifiers[i].feature_log_prob_, model.feature_log_prob_)


def test_compiled_likelihood_tables_equal_the_numpy_ones_bit_for_bit():
    from pipeline.engine import _ClearRows
    from pipeline.kernel import clear_tables

    task = ReachTask(grid=6)
    configs = [CLEARConfig()] * 3 + [CLEARConfig(features="raw")] * 2
    rows = _ClearRows(configs, task, np.full(len(configs), 1.386), episodes=750)
    rng = np.random.default_rng(3)
    for _, _, model in rows.groups:
        model.class_count_[:] = rng.integers(0, 4, model.class_count_.shape) * 100.0
        model.class_count_[0] = 0.0  # one untrained model (NaN prior), the others with unseen classes (-inf)
        model.feature_count_[:] = rng.integers(0, 50, model.feature_count_.shape) * 9.0
        model.update_log_probs()
    rows._refresh(task)
    by_state, by_action = np.full_like(rows.by_state, np.nan), np.full_like(rows.by_action, np.nan)
    trained = np.zeros_like(rows.trained)
    for group, features, model in rows.groups:
        clear_tables(group.start, features == "onehot", model.feature_log_prob_, model.class_log_prior_,
                     model.class_count_, task.grid, task.n_actions, by_state, by_action, trained)
    np.testing.assert_array_equal(by_state, rows.by_state)
    np.testing.assert_array_equal(by_action, rows.by_action)
    np.testing.assert_array_equal(trained, rows.trained)
    assert not trained.all() and trained.any()


def test_a_missing_numba_is_one_clear_error(monkeypatch):
    import sys

    monkeypatch.delitem(sys.modules, "pipeline.kernel", raising=False)
    monkeypatch.setitem(sys.modules, "numba", None)  # import numba now raises ImportError
    with pytest.raises(ValueError, match="kernel 'numba' is not available .*use kernel 'numpy'"):
        run_batch(ReachTask(grid=3), [AgentSpec("q")], 1, 2, SEED, kernel="numba")
    assert run_batch(ReachTask(grid=3), [AgentSpec("q")], 1, 2, SEED, kernel="numpy").returns.shape == (1, 1, 2)


def test_nb_log_probs_in_the_kernel_equal_numpys_bit_for_bit():
    from pipeline.kernel import nb_log_probs
    from pipeline.nb import BatchedMultinomialNB

    rng = np.random.default_rng(4)
    for fit_prior in (True, False, np.array([True, False, True, False])):
        model = BatchedMultinomialNB(4, 39, alpha=np.array([1.0, 2.0, 1.0, 3.0]), fit_prior=fit_prior)
        model.class_count_[:] = rng.integers(0, 5, model.class_count_.shape) * 562_500.0
        model.class_count_[0] = 0.0  # untrained: NaN prior; the others with unseen classes: -inf
        model.feature_count_[:] = rng.integers(0, 10**6, model.feature_count_.shape) * 9.0
        model.update_log_probs()
        feature_log_prob = np.full_like(model.feature_log_prob_, 7.0)
        class_log_prior = np.full_like(model.class_log_prior_, 7.0)
        nb_log_probs(model.feature_count_, model.class_count_, np.ascontiguousarray(model._alpha[:, 0, 0]),
                     np.ascontiguousarray(model._fit_prior[:, 0]), feature_log_prob, class_log_prior)
        np.testing.assert_array_equal(feature_log_prob, model.feature_log_prob_)
        np.testing.assert_array_equal(class_log_prior, model.class_log_prior_)


@pytest.mark.parametrize("agents, in_blocks", [
    ([AgentSpec("q"), AgentSpec("ps", C=0.9), AgentSpec("clear")], True),  # one CLEAR group: its ends compiled too
    ([AgentSpec("q"), AgentSpec("ps", C=0.25)], True),  # no CLEAR row
    ([AgentSpec("clear", clear=CLEARConfig(features="raw", alpha=2.0, prior="uniform"))], True),
    ([AgentSpec("clear", clear=CLEARConfig(alpha=0.5))], False),  # α not whole: numpy's log probabilities
    ([AgentSpec("clear"), AgentSpec("clear", clear=CLEARConfig(features="raw"))], False),  # two groups
    ([AgentSpec("clear", clear=CLEARConfig(prediction="sample"))], False),  # drawn from Python each episode
], ids=["one-group", "no-clear", "raw", "fractional-alpha", "two-groups", "sampled"])
def test_blocks_of_episodes_in_one_call_equal_episode_by_episode(agents, in_blocks, monkeypatch):
    # pipeline.kernel.run_episodes runs a block of episodes (here forced to 7, so the last is
    # short) in one call; the per-episode loop is the path it replaces, and the numpy kernel
    # the independent check.
    import pipeline.engine
    import pipeline.kernel

    task, runs = ReachTask(grid=5, distractor=(0, 4)), 3
    monkeypatch.setattr(pipeline.engine, "DRAW_BLOCK_VALUES", len(agents) * runs * (1 + 2 * task.n_steps) * 7)
    blocks, calls = [], []
    compiled = pipeline.kernel.run_episodes
    monkeypatch.setattr(pipeline.kernel, "run_episodes",
                        lambda first, count, *rest: (blocks.append((first, count)), compiled(first, count, *rest))[1])
    fast = run_batch(task, agents, runs, EPISODES, SEED, kernel="numba", progress=calls.append)
    assert sum(calls) == len(agents) * runs * EPISODES
    if in_blocks:
        assert blocks == [(0, 7), (7, 7), (14, 7), (21, 7), (28, 2)] and len(calls) == 5
    else:
        assert not blocks and len(calls) == EPISODES
    monkeypatch.setattr(pipeline.engine._ClearRows, "compiled_arrays", lambda self, task: None)
    others = [run_batch(task, agents, runs, EPISODES, SEED, kernel="numpy")]
    if any(a.kind == "clear" for a in agents):
        others.append(run_batch(task, agents, runs, EPISODES, SEED, kernel="numba"))  # episode by episode
    for other in others:
        np.testing.assert_array_equal(fast.returns, other.returns)
        for name in ("feedback_given", "feedback_agreeing", "passed", "passed_agreeing", "spoken", "spoken_agreeing"):
            np.testing.assert_array_equal(getattr(fast, name), getattr(other, name))
        assert fast.classifiers.keys() == other.classifiers.keys()
        for i, model in other.classifiers.items():
            np.testing.assert_array_equal(fast.classifiers[i].feature_count_, model.feature_count_)
            np.testing.assert_array_equal(fast.classifiers[i].feature_log_prob_, model.feature_log_prob_)


def test_log_probabilities_are_compiled_only_while_every_sum_is_exact():
    from pipeline.engine import _ClearRows

    task, logit_c = ReachTask(grid=15), np.full(2, 1.386)
    raw, onehot = CLEARConfig(features="raw"), CLEARConfig()
    assert _ClearRows([onehot, raw], task, logit_c, "numba", episodes=750).whole_counts == [True, True]
    # raw features up to 14, 30 steps, Σ e² over 30,000 episodes: past 2^53, so numpy sums them
    assert _ClearRows([onehot, raw], task, logit_c, "numba", episodes=30_000).whole_counts == [True, False]
    assert _ClearRows([CLEARConfig(alpha=0.5)], task, logit_c[:1], "numba", episodes=750).whole_counts == [False]
