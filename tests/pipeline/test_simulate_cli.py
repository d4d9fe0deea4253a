"""``clear-study simulate``: tiny-budget smoke test, determinism, and one-line bad-input exits."""

import json

import numpy as np
import pytest

from app.cli import main

TINY = ["simulate", "--grid", "5", "--runs", "2", "--episodes", "5", "--placements", "0,0", "--algorithms", "q,clear,ps-0.9"]


def _files(directory):
    return {p.name: p.read_bytes() for p in sorted(directory.iterdir())}


def test_smoke_writes_every_output(tmp_path, capsys):
    assert main([*TINY, "--out", str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["curves.npz", "fig4_0_0.png", "summary.json", "table1.csv", "table1.md"]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["config"]["grid"] == 5 and summary["config"]["runs"] == 2 and summary["config"]["episodes"] == 5
    assert set(summary["versions"]) == {"python", "numpy", "scipy", "scikit-learn", "numba", "llvmlite", "matplotlib",
                                       "joblib", "clear-study"}
    assert [r["algorithm"] for r in summary["results"]] == ["q", "clear", "ps-0.9"]
    for r in summary["results"]:
        assert set(r) == {"placement", "algorithm", "C", "runs", "auc_mean", "auc_ci95", "p_star", "feedback_accuracy"}
        assert r["placement"] == [0, 0] and r["runs"] == 2
        assert len(r["feedback_accuracy"]["learner"]["runs"]) == len(r["feedback_accuracy"]["teacher"]["runs"]) == 2
        assert r["auc_ci95"][0] <= r["auc_mean"] <= r["auc_ci95"][1]
    assert [r["C"] for r in summary["results"]] == [None, 0.8, 0.9]
    (placement,) = summary["placements"]
    assert set(placement["tukey_hsd_p"]) == {"q vs clear", "q vs ps-0.9", "clear vs ps-0.9"}
    assert "anova_p" in placement
    with np.load(tmp_path / "curves.npz") as curves:
        assert sorted(curves.files) == ["0_0_clear", "0_0_ps-0.9", "0_0_q"]
        assert curves["0_0_q"].shape == (2, 5)
        # the AUC in summary.json is the trapezoid of the saved curves
        q = curves["0_0_q"]
        assert summary["results"][0]["auc_mean"] == pytest.approx(float(np.mean(q.sum(1) - (q[:, 0] + q[:, -1]) / 2)))
    table = (tmp_path / "table1.md").read_text().splitlines()
    assert table[0].startswith("| Distractor | (x, y) | CLEAR | Q | PS-min") and table[2].startswith("| (0, 0) | (0, 0) |")
    assert (tmp_path / "table1.csv").read_text().startswith("distractor,x,y,CLEAR,Q,PS-min")
    captured = capsys.readouterr()
    assert "| (0, 0) |" in captured.out
    assert "simulate" in captured.err  # the progress bar


def test_same_seed_gives_identical_files_and_jobs_do_not_matter(tmp_path):
    args = [*TINY[:-4], "--placements", "0,0;4,3", "--algorithms", "q,clear,ps-pstar", "--runs", "3"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    assert main([*args, "--out", str(tmp_path / "c"), "--jobs", "2"]) == 0
    assert _files(tmp_path / "a") == _files(tmp_path / "b") == _files(tmp_path / "c")
    assert main([*args, "--out", str(tmp_path / "d"), "--seed", "1"]) == 0
    assert _files(tmp_path / "d")["curves.npz"] != _files(tmp_path / "a")["curves.npz"]


def test_the_numpy_kernel_writes_the_same_results(tmp_path):
    args = [*TINY[:-4], "--placements", "0,0;4,3", "--algorithms", "q,clear,ps-pstar", "--runs", "3"]
    assert main([*args, "--out", str(tmp_path / "numba")]) == 0
    assert main([*args, "--out", str(tmp_path / "numpy"), "--kernel", "numpy"]) == 0
    numba, numpy = _files(tmp_path / "numba"), _files(tmp_path / "numpy")
    assert numba.keys() == numpy.keys()
    assert all(numba[name] == numpy[name] for name in numba if name != "summary.json")
    summaries = [json.loads((tmp_path / kernel / "summary.json").read_text()) for kernel in ("numba", "numpy")]
    assert [s["config"].pop("kernel") for s in summaries] == ["numba", "numpy"]
    assert summaries[0] == summaries[1]


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--placements", "5,0"], "outside the 5x5 grid"),
        (["--runs", "0"], "--runs must be at least 1"),
        (["--algorithms", "q,ps-1.5"], "outside [0, 1]"),
        (["--algorithms", "q,sarsa"], "unknown algorithm 'sarsa'"),
        (["--backend", "ray"], "pip install 'clear-study[ray]'"),
        (["--backend", "spark"], "invalid choice"),
        (["--jobs", "0"], "--jobs must be at least 1"),
        (["--kernel", "cuda"], "invalid choice"),
        (["--off-grid", "wrap"], "invalid choice"),
        (["--clear-prior", "flat"], "invalid choice"),
        (["--clear-prediction", "max"], "invalid choice"),
        (["--clear-filter-at", "never"], "invalid choice"),
        (["--teacher", "oracle"], "unknown teacher 'oracle'"),
        (["--teacher", "crowd:a=0"], "positive parameters"),
        (["--filter", "vote"], "invalid choice"),
        (["--filter", "clear-gated", "--filter-param", "threshold"], "expected NAME=NUMBER"),
        (["--filter", "clear-gated", "--filter-param", "gate=0.9"], "has no parameter gate"),
        (["--filter", "clear-bayes", "--clear-prediction", "sample"], "prediction must be 'argmax'"),
    ],
)
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, without_ray, extra, message):
    assert main([*TINY, "--out", str(tmp_path / "out"), *extra]) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in err
    assert not (tmp_path / "out" / "summary.json").exists()


def test_every_new_option_is_settable_and_recorded(tmp_path):
    options = ["--clear-prior", "uniform", "--clear-prediction", "sample", "--clear-filter-at", "arrival",
               "--off-grid", "slide"]
    assert main([*TINY, "--out", str(tmp_path / "new"), *options]) == 0
    assert main([*TINY, "--out", str(tmp_path / "default")]) == 0
    config = json.loads((tmp_path / "new" / "summary.json").read_text())["config"]
    assert config["off_grid"] == "slide"
    assert (config["clear"]["prior"], config["clear"]["prediction"], config["clear"]["filter_at"]) == (
        "uniform", "sample", "arrival")
    assert _files(tmp_path / "new")["curves.npz"] != _files(tmp_path / "default")["curves.npz"]


def test_unwritable_out_exits_2_before_computing(tmp_path, capsys):
    (tmp_path / "a-file").write_text("x")
    assert main([*TINY, "--runs", "100000", "--out", str(tmp_path / "a-file" / "out")]) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "is not writable" in lines[0] and "Traceback" not in err


def test_the_filter_is_chosen_by_name_and_recorded(tmp_path):
    assert main([*TINY, "--out", str(tmp_path / "gated"), "--filter", "clear-gated", "--filter-param", "threshold=0.6",
                 "--filter-param", "temperature=30"]) == 0
    assert main([*TINY, "--out", str(tmp_path / "paper"), "--filter", "clear"]) == 0
    assert main([*TINY, "--out", str(tmp_path / "default")]) == 0
    config = json.loads((tmp_path / "gated" / "summary.json").read_text())["config"]["clear"]
    assert (config["filter"], config["filter_params"]) == ("clear-gated", {"temperature": 30.0, "threshold": 0.6})
    assert _files(tmp_path / "paper") == _files(tmp_path / "default")  # the paper's filter, named or not
    assert "filter" not in json.loads((tmp_path / "paper" / "summary.json").read_text())["config"]["clear"]
    with np.load(tmp_path / "gated" / "curves.npz") as gated, np.load(tmp_path / "paper" / "curves.npz") as paper:
        np.testing.assert_array_equal(gated["0_0_q"], paper["0_0_q"])  # paired seeds: only CLEAR's learner changes


def _processes_marked(marker: str) -> list[int]:
    """Pids of live processes whose environment carries ``marker`` (children inherit it)."""
    import os
    from pathlib import Path

    found = []
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit() or int(proc.name) == os.getpid():
            continue
        try:
            if marker.encode() in (proc / "environ").read_bytes():
                found.append(int(proc.name))
        except OSError:  # gone meanwhile, or not ours
            continue
    return found


def test_no_worker_process_outlives_the_command(tmp_path):
    # loky keeps its workers for reuse; the command must stop them (and every helper process
    # it started) before it exits. Every process the CLI starts inherits the marker.
    import os
    import subprocess
    import sys
    import time
    import uuid

    marker = f"CLEAR_STUDY_TEST_MARK={uuid.uuid4().hex}"
    env = {**os.environ, marker.split("=")[0]: marker.split("=")[1]}
    done = subprocess.run([sys.executable, "-m", "app.cli", *TINY, "--runs", "4", "--jobs", "2", "--out", str(tmp_path)],
                          env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    deadline = time.monotonic() + 5  # loky's resource tracker leaves when its pipe from the parent closes
    while (left := _processes_marked(marker)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert left == []


def test_no_worker_is_left_when_the_command_returns(tmp_path):
    # in a process that lives on (a notebook, a test run), the command must not leave its loky
    # workers behind for reuse either; the resource trackers loky keeps per process are no workers
    import os
    from pathlib import Path

    def children() -> set[str]:
        return set(Path(f"/proc/{os.getpid()}/task/{os.getpid()}/children").read_text().split())

    # only the processes the command started: a session-scoped fixture (a live study server)
    # may have a child of this process running already
    before = children()
    assert main([*TINY, "--runs", "4", "--jobs", "2", "--out", str(tmp_path)]) == 0
    commands = [Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode() for pid in children() - before]
    assert [c for c in commands if "resource_tracker" not in c] == []


def test_a_teacher_model_is_recorded_and_changes_the_feedback_while_the_paper_s_is_not_recorded(tmp_path):
    assert main([*TINY, "--out", str(tmp_path / "paper")]) == 0
    assert main([*TINY, "--teacher", "mistake:error=0.3", "--out", str(tmp_path / "mistake")]) == 0
    paper = json.loads((tmp_path / "paper" / "summary.json").read_text())
    mistake = json.loads((tmp_path / "mistake" / "summary.json").read_text())
    assert "teacher" not in paper["config"]  # the paper's files stay as they were
    assert mistake["config"]["teacher"] == "mistake:error=0.3"
    accuracy = [r["feedback_accuracy"]["teacher"]["pooled"] for r in (paper["results"][0], mistake["results"][0])]
    assert accuracy[0] != accuracy[1]
