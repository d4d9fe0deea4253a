"""``clear-study reproduce`` at a tiny budget: the report's structure, and verdicts that follow from its numbers."""

import itertools
import json

import pytest

import app.commands.reproduce as reproduce_command
from app.cli import main
from pipeline.clear import CLEAR_OPTIONS
from pipeline.reproduce import (
    ALPHA,
    FACTORIAL_OPTIONS,
    FAR_BELOW,
    PAPER_ACCURACY_BEFORE,
    PAPER_TABLE1,
    evaluate_claims,
    optimal_expected_return,
    paper_inconsistencies,
    paper_symmetry,
    readings,
    render_markdown,
)

TINY = ["reproduce", "--grid", "5", "--runs", "3", "--episodes", "6"]
# the factorial, each one-at-a-time alternative under both priors, three sensitivity checks
N_READINGS = 2 ** len(FACTORIAL_OPTIONS) + 2 * 3 + 3


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    top = tmp_path_factory.mktemp("top") / "REPRODUCTION.md"
    saved = reproduce_command.TOP_LEVEL_REPORT
    reproduce_command.TOP_LEVEL_REPORT = top
    try:
        assert main([*TINY, "--out", str(out), "--top-level"]) == 0
    finally:
        reproduce_command.TOP_LEVEL_REPORT = saved
    return out, top


def _p(tukey, a, b):
    return tukey.get(f"{a} vs {b}", tukey.get(f"{b} vs {a}"))


def _sig(p):
    return p is not None and p < ALPHA


def test_files_and_top_level_copy(report):
    out, top = report
    assert {"REPRODUCTION.md", "reproduction.json", "default-reading"} <= {p.name for p in out.iterdir()}
    assert (out / "default-reading" / "table1.md").exists() and (out / "default-reading" / "summary.json").exists()
    assert top.read_bytes() == (out / "REPRODUCTION.md").read_bytes()


def test_every_reading_is_there_and_named(report):
    evidence = json.loads((report[0] / "reproduction.json").read_text())
    names = [r["name"] for r in evidence["readings"]]
    assert len(names) == len(set(names)) == N_READINGS == len(readings())
    interpretation = [r for r in evidence["readings"] if r["kind"] == "interpretation"]
    factorial = {tuple(r["clear"][o] for o in FACTORIAL_OPTIONS) for r in interpretation
                 if (r["clear"]["prediction"], r["clear"]["filter_at"], r["off_grid"]) == ("argmax", "request", "stay")}
    assert factorial == set(itertools.product(*(CLEAR_OPTIONS[o] for o in FACTORIAL_OPTIONS)))
    alone = sorted((r["clear"]["prior"], r["clear"]["prediction"], r["clear"]["filter_at"], r["off_grid"])
                   for r in interpretation if len(factorial) and (r["clear"]["prediction"], r["clear"]["filter_at"],
                                                                   r["off_grid"]) != ("argmax", "request", "stay"))
    assert alone == sorted((prior, *change) for prior in ("fitted", "uniform") for change in
                           [("sample", "request", "stay"), ("argmax", "arrival", "stay"), ("argmax", "request", "slide")])
    assert evidence["readings"][0]["name"] == evidence["default_reading"]
    sensitivity = [r for r in evidence["readings"] if r["kind"] == "sensitivity"]
    assert [(r["end_at_goal"], r["feedback_rate"]) for r in sensitivity] == [(True, 0.8), (False, 0.5), (False, 1.0)]
    assert all(r["description"] for r in evidence["readings"])
    shared = {r["name"]: r["baselines_shared_with"] for r in evidence["readings"]}
    assert all(shared[r["name"]] == (1 if r["off_grid"] == "slide" else len(interpretation) - 3) for r in interpretation)
    assert all(r["baselines_shared_with"] == 0 for r in sensitivity)


def test_verdicts_follow_from_their_numbers(report):
    evidence = json.loads((report[0] / "reproduction.json").read_text())
    for reading in evidence["readings"]:
        placements = reading["placements"]
        assert list(placements) == ["0,0", "N-1,0", "N-1,N-2", "0,N-1", "N-2,N-1", "N-1,N-1"]
        a, b, c1, c2 = [], [], [], []
        for name, s in placements.items():
            means = {k: v["auc_mean"] for k, v in s["algorithms"].items()}
            ps = {k: v for k, v in means.items() if k.startswith("ps-")}
            assert means[s["ps_min"]] == min(ps.values()) and means[s["ps_max"]] == max(ps.values())
            for v in s["algorithms"].values():
                assert v["auc_ci95"][0] <= v["auc_mean"] <= v["auc_ci95"][1]
            t = s["tukey_hsd_p"]
            a.append(not (means["clear"] < means["q"] and _sig(_p(t, "clear", "q"))))
            if name in ("N-1,0", "N-1,N-2"):
                b.append(means["clear"] > means["q"] and _sig(_p(t, "clear", "q")))
            c1.append(means[s["ps_min"]] <= FAR_BELOW * means["q"] and _sig(_p(t, s["ps_min"], "q")))
            above = name in ("0,0", "0,N-1", "N-2,N-1", "N-1,N-1")
            c2.append(means[s["ps_max"]] > means["clear"] if above else means[s["ps_max"]] < means["clear"])
        claims = reading["claims"]
        assert claims["a"]["holds"] == all(a) and claims["b"]["holds"] == all(b)
        assert claims["c1"]["holds"] == all(c1) and claims["c2"]["holds"] == all(c2)
        assert claims["c"]["holds"] == (all(c1) and all(c2))
        d = claims.pop("d")
        assert evaluate_claims(placements) == claims
        # (d): the accuracy after filtering is above the paper's 57.5 %, its CI's lower end included
        human = d["checks"]["ground_truths"]
        assert list(human) == ["manhattan", "chebyshev", "path"]
        for c in human.values():
            assert c["instances"] == 3 * 12  # classifiers x labelled actions
            assert 0.0 <= c["discard_rate"] <= 1.0
            assert c["holds"] == (c["accuracy_after_ci95"][0] is not None and c["accuracy_after_ci95"][0] > PAPER_ACCURACY_BEFORE)
        assert d["holds_under"] == [gt for gt, c in human.items() if c["holds"]]
        assert d["checks"]["pretrain"]["clear"] == reading["clear"] and d["checks"]["pretrain"]["off_grid"] == reading["off_grid"]


def test_markdown_structure_matches_the_json(report):
    text = (report[0] / "REPRODUCTION.md").read_text()
    evidence = json.loads((report[0] / "reproduction.json").read_text())
    for heading in ["# Reproduction report", "## Verdict", "## Table I: the paper beside ours (default reading)",
                    "## Claims under every reading", "## How the defaults were chosen",
                    "## What the project concludes, reading by reading", "## Claim (d): the human study (Section V-B)",
                    "## Feedback accuracy in the simulation", "## Sensitivity checks",
                    "## Symmetry check", "## Inconsistencies in the paper", "## Numbers behind every verdict"]:
        assert heading in text
    assert "clear-study reproduce --runs 3 --episodes 6 --seed 0 --grid 5" in text
    lines = text.splitlines()
    for reading in evidence["readings"]:
        row = next(line for line in lines if line.startswith(f"| `{reading['name']}` |"))
        verdicts = [c.strip() for c in row.split("|")[3:8]]
        assert verdicts == ["holds" if reading["claims"][k]["holds"] else "fails" for k in ("a", "b", "c1", "c2", "c")]
    assert "closer to Table I" not in text and "best-supported" not in text  # no default chosen by results
    for gt in ("manhattan", "chebyshev", "path"):
        assert f"- (d) human study, ground truth `{gt}`" in text
    table = lines[lines.index("## Table I: the paper beside ours (default reading)") + 4:][:8]
    assert sum(line.startswith("| (") for line in table) == 6
    assert f"| {PAPER_TABLE1['Q'][3]:,} |" in text  # the paper's 5,780 beside ours



def test_beyond_the_paper_is_the_last_section_and_links_the_filter_benchmark(report):
    text = (report[0] / "REPRODUCTION.md").read_text()
    head, beyond = text.split("\n## Beyond the paper\n")
    assert "\n## " not in beyond and "[FILTERS.md](FILTERS.md)" in beyond and "benchmark-filters" in beyond
    assert head.endswith(".\n") and not head.endswith("\n\n")  # one blank line before it
    # the committed report carries the same section, as the template renders it
    committed = (reproduce_command.TOP_LEVEL_REPORT).read_text()
    assert committed.split("\n## Beyond the paper\n")[1] == beyond


def test_report_is_a_pure_function_of_its_json(report):
    # the markdown is rendered from exactly the numbers saved in reproduction.json
    saved = json.loads((report[0] / "reproduction.json").read_text())
    command, versions = saved.pop("command"), saved.pop("versions")
    assert render_markdown(saved, versions, command) == (report[0] / "REPRODUCTION.md").read_text()


def test_paper_inconsistencies_arithmetic():
    texts = [i["text"] for i in paper_inconsistencies(15, 750)]
    ceiling = [t for t in texts if "above the ceiling" in t]
    assert len(ceiling) == 1 and "481,616" in ceiling[0] and "225,000" in ceiling[0] and "224,700" in ceiling[0]
    assert any("5,780" in t and "Q" in t for t in texts)
    ratios = {(r["column"], tuple(r["pair"])): r["ratio"] for r in paper_symmetry()}
    assert ratios[("Q", ("0,N-1", "N-1,0"))] == pytest.approx(5780 / 53131)
    assert ratios[("PS-max", ("N-2,N-1", "N-1,N-2"))] == pytest.approx(481616 / 44423)


def test_optimal_return_by_hand():
    # 2x2 grid, goal (1,1), distractor (0,0): starts (0,1) and (1,0) are 1 move away; 4 steps:
    # enter the goal on step 1 and stay -> 4 x 10
    assert optimal_expected_return(2, (0, 0)) == 40.0


def test_held_options_fix_every_reading():
    held = readings({"prior": "uniform", "off_grid": "slide"})
    assert all(r.clear.prior == "uniform" and r.off_grid == "slide" for r in held)
    assert len({r.name for r in held}) == len(held) < len(readings())
    with pytest.raises(ValueError, match="--prior must be one of"):
        readings({"prior": "flat"})


def test_held_options_from_the_command_line_are_recorded():
    import argparse

    parser = argparse.ArgumentParser()
    reproduce_command.add_arguments(parser)
    args = parser.parse_args(["--clear-prior", "uniform", "--off-grid", "slide"])
    assert reproduce_command.held_options(args) == (("prior", "uniform"), ("off_grid", "slide"))
    assert reproduce_command.command_line(args).endswith("--clear-prior uniform --off-grid slide")
    assert reproduce_command.held_options(parser.parse_args([])) == ()


@pytest.mark.parametrize(
    ("extra", "message"),
    [(["--runs", "1"], "--runs must be at least 2"), (["--grid", "3"], "--grid must be at least 4"),
     (["--episodes", "1"], "--episodes must be at least 2"), (["--backend", "ray"], "pip install 'clear-study[ray]'"),
     (["--clear-prior", "flat"], "invalid choice"), (["--off-grid", "wrap"], "invalid choice")],
)
def test_bad_input_exits_2_with_one_line(tmp_path, capsys, without_ray, extra, message):
    assert main([*TINY, "--out", str(tmp_path), *extra]) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in err
    assert not any(tmp_path.iterdir())
