"""The sweep: name parsing, chunk seeding, deterministic outputs, jobs/backend independence."""

import dataclasses
import io
import zipfile

import numpy as np
import pytest

from pipeline.clear import CLEARConfig
from pipeline.experiment import (
    Algorithm,
    PAPER_ALGORITHMS,
    SweepConfig,
    SweepResult,
    check_backend,
    placement_seed,
    chunk_sizes,
    feedback_tallies,
    curve_key,
    parse_algorithms,
    placement_outputs,
    run_sweep,
    run_sweeps,
    summarise,
    write_outputs,
)
from pipeline.outputs import check_writable, load_curves, npz_bytes, write_atomic
from pipeline.placements import paper_placements, parse_placements, placement_label
from pipeline.task import PLACEMENTS, ReachTask
from pipeline.teacher import static_p_star


def test_parse_algorithms():
    parsed = parse_algorithms("Q, clear,ps-0.1,ps-1,ps-0,ps-pstar")
    assert [a.name for a in parsed] == ["q", "clear", "ps-0.1", "ps-1", "ps-0", "ps-pstar"]
    assert [a.kind for a in parsed] == ["q", "clear", "ps", "ps", "ps", "ps"]
    assert [a.C for a in parsed][2:5] == [0.1, 1.0, 0.0]
    assert parsed[0].C is None and parsed[5].needs_p_star and parsed[5].C is None
    assert [a.name for a in parse_algorithms(",".join(PAPER_ALGORITHMS))] == list(PAPER_ALGORITHMS)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("q,sarsa", "unknown algorithm 'sarsa'"),
        ("ps-abc", "unknown algorithm 'ps-abc'"),
        ("ps-1.5", "outside \\[0, 1\\]"),
        ("ps--0.1", "outside \\[0, 1\\]"),
        ("q,q", "q given twice"),
        (" , ", "no algorithm"),
    ],
)
def test_parse_algorithms_rejects(text, message):
    with pytest.raises(ValueError, match=message):
        parse_algorithms(text)


def test_parse_placements():
    assert parse_placements("all", 15) == ((0, 0), (14, 0), (14, 13), (0, 14), (13, 14), (14, 14))
    assert parse_placements("0,0", 15) == ((0, 0),)
    assert parse_placements("0,0;N-1,0", 15) == ((0, 0), (14, 0))
    assert parse_placements("0,0 3,4 0,0", 5) == ((0, 0), (3, 4))
    assert parse_placements("0,0,14,0", 15) == ((0, 0), (14, 0))
    assert parse_placements("n-2, N-1", 16) == ((14, 15),)


def test_engine_placement_names_parse_to_the_same_cells():
    for name, place in PLACEMENTS.items():
        assert parse_placements(name, 15) == (place(15),)
    assert set(paper_placements(15)) == {place(15) for place in PLACEMENTS.values()}


@pytest.mark.parametrize(
    ("text", "message"),
    [("15,0", "outside the 15x15 grid"), ("N,0", "outside"), ("0,-1", "not a coordinate"), ("1,2,3", "odd number"), ("x,y", "not a coordinate")],
)
def test_parse_placements_rejects(text, message):
    with pytest.raises(ValueError, match=message):
        parse_placements(text, 15)


def test_placement_labels_use_the_papers_notation():
    assert [placement_label(p, 15) for p in paper_placements(15)] == [
        "(0, 0)", "(N-1, 0)", "(N-1, N-2)", "(0, N-1)", "(N-2, N-1)", "(N-1, N-1)",
    ]
    assert placement_label((3, 7), 15) == "(3, 7)"


def test_config_validates():
    with pytest.raises(ValueError, match="--runs must be at least 1"):
        SweepConfig(runs=0)
    with pytest.raises(ValueError, match="outside the 5x5 grid"):
        SweepConfig(grid=5)  # the default placements are for 15x15
    with pytest.raises(ValueError, match="feedback rate"):
        SweepConfig(feedback_rate=1.5)


def test_chunks_and_seeds():
    assert chunk_sizes(100, 25) == [25, 25, 25, 25]
    assert chunk_sizes(60, 25) == [25, 25, 10]
    assert chunk_sizes(3, 25) == [3]
    seeds = {placement_seed(0, p) for p in [(0, 0), (0, 1), (1, 0), (4, 4)]}
    assert len(seeds) == 4 and all(0 <= s < 2**63 for s in seeds)
    assert placement_seed(0, (0, 1)) == placement_seed(0, (0, 1)) != placement_seed(1, (0, 1))


def test_npz_is_deterministic_and_loadable(tmp_path):
    arrays = {"0_0_q": np.arange(6.0).reshape(2, 3), "14_0_ps-0.25": np.ones((1, 4))}
    data = npz_bytes(arrays)
    assert data == npz_bytes(arrays)
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        assert {i.date_time for i in z.infolist()} == {(1980, 1, 1, 0, 0, 0)}
    write_atomic(tmp_path / "curves.npz", data)
    loaded = load_curves(tmp_path / "curves.npz")
    assert list(loaded) == list(arrays)
    for key in arrays:
        np.testing.assert_array_equal(loaded[key], arrays[key])


def test_write_atomic_leaves_no_temp_files(tmp_path):
    write_atomic(tmp_path / "a.txt", b"one")
    write_atomic(tmp_path / "a.txt", b"two")
    assert [p.name for p in tmp_path.iterdir()] == ["a.txt"]
    assert (tmp_path / "a.txt").read_bytes() == b"two"


def test_check_writable(tmp_path):
    check_writable(tmp_path / "new" / "dir")
    assert (tmp_path / "new" / "dir").is_dir() and not any((tmp_path / "new" / "dir").iterdir())
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="is not writable"):
        check_writable(tmp_path / "file" / "out")


def test_check_backend(without_ray):
    check_backend("loky")
    check_backend("dask")
    with pytest.raises(ValueError, match="unknown backend"):
        check_backend("spark")
    with pytest.raises(ValueError, match=r"pip install 'clear-study\[ray\]'"):
        check_backend("ray")


def test_summarise_synthetic_result():
    config = SweepConfig(grid=5, runs=2, episodes=3, placements=((0, 0),), algorithms=("q", "ps-pstar"))
    returns = {((0, 0), "q"): np.array([[1.0, 2.0, 3.0], [1.0, 1.0, 1.0]]), ((0, 0), "ps-pstar"): np.zeros((2, 3))}
    measured = {((0, 0), "q"): None, ((0, 0), "ps-pstar"): 0.5}
    # per run: signals given, agreeing; values passed to the learner, agreeing
    feedback = {((0, 0), "q"): np.array([[10, 8], [7, 6], [0, 0], [0, 0]]),
                ((0, 0), "ps-pstar"): np.array([[4, 0], [3, 0], [5, 0], [4, 0]])}
    result = SweepResult(config, returns, {((0, 0), "q"): None, ((0, 0), "ps-pstar"): 0.25}, {(0, 0): 0.25}, measured,
                         feedback)
    summary = summarise(result, versions={"numpy": "x"})
    q, ps = summary["results"]
    q_feedback, ps_feedback = q.pop("feedback_accuracy"), ps.pop("feedback_accuracy")
    # AUCs of q: 4 and 2 -> mean 3; resampled means are 2, 3, 4 so the 95% CI is [2, 4]
    assert q == {"placement": [0, 0], "algorithm": "q", "C": None, "runs": 2, "auc_mean": 3.0, "auc_ci95": [2.0, 4.0], "p_star": 0.25}
    assert q_feedback == {"learner": {"pooled": None, "mean_over_runs": None, "runs": [None, None]},
                          "teacher": {"pooled": 13 / 18, "mean_over_runs": pytest.approx(0.725), "runs": [0.7, 0.75]}}
    assert ps_feedback == {"learner": {"pooled": 0.8, "mean_over_runs": 0.8, "runs": [0.8, None]},
                           "teacher": {"pooled": 0.75, "mean_over_runs": 0.75, "runs": [0.75, None]}}
    assert ps["C"] == 0.25 and ps["auc_mean"] == 0.0 and ps["auc_ci95"] == [0.0, 0.0]
    (placement,) = summary["placements"]
    assert placement["label"] == "(0, 0)" and placement["p_star_measured"] == {"q": None, "ps-pstar": 0.5}
    assert placement["anova_p"] is not None and set(placement["tukey_hsd_p"]) == {"q vs ps-pstar"}
    assert summary["versions"] == {"numpy": "x"} and summary["config"]["placements"] == [[0, 0]]


TINY = dict(grid=5, runs=4, episodes=6, chunk_runs=2, algorithms=("q", "clear", "ps-0.9", "ps-pstar"))


def test_sweep_shapes_and_p_star():
    config = SweepConfig(placements=((0, 0), (4, 3)), **TINY)
    result = run_sweep(config)
    assert set(result.returns) == {(p, a) for p in config.placements for a in config.algorithms}
    assert all(r.shape == (4, 6) for r in result.returns.values())
    for p in config.placements:
        assert result.C[(p, "ps-pstar")] == result.p_star[p]
        assert 0.0 <= result.p_star[p] <= 1.0 and 0.0 <= result.p_star_measured[(p, "clear")] <= 1.0
        assert result.feedback[(p, "q")][2].sum() == 0  # Q-learning is told nothing
        for a in ("clear", "ps-0.9"):
            counts = result.feedback[(p, a)]
            assert counts.shape == (6, 4) and np.all(counts[2] > 0) and np.all(counts[3] <= counts[2])
            # what the teacher spoke about, apart from what the filter added (issue 23)
            tallies = feedback_tallies(counts)
            assert np.all(counts[5] <= counts[4]) and np.all(counts[4] <= counts[2])
            np.testing.assert_array_equal(tallies["spoken"] + tallies["added"], counts[2])
            np.testing.assert_array_equal(tallies["spoken_agreeing"] + tallies["added_agreeing"], counts[3])
        np.testing.assert_array_equal(result.feedback[(p, "ps-0.9")][4], result.feedback[(p, "ps-0.9")][2])
        assert np.all(feedback_tallies(result.feedback[(p, "clear")])["added"] > 0)  # the paper's rule ADDs
    assert result.p_star[(0, 0)] == pytest.approx(static_p_star(ReachTask(grid=5, distractor=(0, 0))))
    assert result.p_star[(4, 3)] < 1.0
    assert result.C[((0, 0), "q")] is None and result.C[((0, 0), "ps-0.9")] == 0.9


def test_sweep_does_not_depend_on_jobs_chunks_or_the_other_cells():
    config = SweepConfig(placements=((0, 0), (4, 3)), **TINY)
    serial = run_sweep(config, jobs=1)
    parallel = run_sweep(config, jobs=2)
    unchunked = run_sweep(dataclasses.replace(config, chunk_runs=25))
    alone = run_sweep(SweepConfig(**{**TINY, "placements": ((4, 3),), "algorithms": ("clear",)}))
    for key, returns in serial.returns.items():
        np.testing.assert_array_equal(returns, parallel.returns[key])
        np.testing.assert_array_equal(returns, unchunked.returns[key])
    np.testing.assert_array_equal(serial.returns[((4, 3), "clear")], alone.returns[((4, 3), "clear")])
    assert serial.p_star_measured == parallel.p_star_measured


def test_each_placement_summarised_during_the_sweep_writes_the_same_files(tmp_path):
    # The CLI summarises and draws each placement while the workers compute the others
    # (on_placement); the files must be those of summarising the whole result afterwards.
    config = SweepConfig(placements=((0, 0), (4, 3)), **TINY)
    prepared, seen = {}, []

    def on_placement(part):
        (placement,) = part.config.placements
        seen.append(placement)
        assert set(part.returns) == {(placement, a) for a in config.algorithms}
        prepared[placement] = placement_outputs(part, placement)

    result = run_sweep(config, on_placement=on_placement)
    assert sorted(seen) == sorted(config.placements)  # once each, when its chunks are in
    write_outputs(result, tmp_path / "during", versions={"numpy": "x"}, prepared=prepared)
    write_outputs(result, tmp_path / "after", versions={"numpy": "x"})
    names = sorted(p.name for p in (tmp_path / "after").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "during").iterdir()) and len(names) == 6
    for name in names:
        assert (tmp_path / "during" / name).read_bytes() == (tmp_path / "after" / name).read_bytes(), name


def test_sweeps_in_one_pool_equal_separate_sweeps():
    paper = SweepConfig(placements=((0, 0), (4, 3)), **TINY)
    mistake = dataclasses.replace(paper, teacher="mistake:error=0.3", placements=((4, 3),))
    together = run_sweeps([paper, mistake], jobs=1)
    for config, result in zip((paper, mistake), together):
        alone = run_sweep(config)
        assert result.config == config and result.p_star == alone.p_star and result.C == alone.C
        for key, returns in alone.returns.items():
            np.testing.assert_array_equal(returns, result.returns[key])
            np.testing.assert_array_equal(alone.feedback[key], result.feedback[key])
    # PS-p*'s C is the p* of the sweep's teacher: 0.7 for a mistake teacher of error 0.3
    assert together[1].C[((4, 3), "ps-pstar")] == pytest.approx(0.7)
    assert together[0].C[((4, 3), "ps-pstar")] == static_p_star(ReachTask(grid=5, distractor=(4, 3)))


def test_clear_variants_in_lockstep_equal_separate_sweeps():
    raw = CLEARConfig(features="raw", initial_r="zero")
    config = SweepConfig(**{**TINY, "placements": ((0, 0),), "algorithms": ("clear",)})
    together = run_sweep(config, algorithms=[Algorithm("default", "clear", 0.8, CLEARConfig()), Algorithm("raw", "clear", 0.8, raw)])
    alone = run_sweep(dataclasses.replace(config, clear=raw))
    np.testing.assert_array_equal(together.returns[((0, 0), "raw")], alone.returns[((0, 0), "clear")])
    assert not np.array_equal(together.returns[((0, 0), "raw")], together.returns[((0, 0), "default")])
    with pytest.raises(ValueError, match="unique"):
        run_sweep(config, algorithms=[Algorithm("x", "q", None), Algorithm("x", "q", None)])


def test_dask_local_cluster_gives_the_loky_results():
    import distributed

    config = SweepConfig(placements=((0, 0),), **TINY)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=None) as cluster:
        with distributed.Client(cluster):
            on_dask = run_sweep(config, backend="dask")
    on_loky = run_sweep(config, jobs=2)
    for key, returns in on_loky.returns.items():
        np.testing.assert_array_equal(returns, on_dask.returns[key])


def test_curve_keys():
    assert curve_key((14, 0), "ps-0.25") == "14_0_ps-0.25"
