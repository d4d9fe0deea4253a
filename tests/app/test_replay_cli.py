"""clear-study pretrain / replay / simulate-crowd: outputs, determinism and the one-line bad-input paths."""

from __future__ import annotations

import json
import shutil

import pytest

from app.cli import main
from app.services.export import LABEL_FIELDS, rows_to_csv, rows_to_jsonl
from pipeline.pretrain import PretrainConfig, pretrain, write_pretrained
from pipeline.study import load_study
from tests.pipeline.test_replay import export_rows

STUDY = load_study()


@pytest.fixture(scope="module")
def classifiers_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("classifiers")
    write_pretrained(pretrain(STUDY, PretrainConfig(runs=3, episodes=10, seed=2, ps_C=())), STUDY, out)
    return out


@pytest.fixture
def labels_csv(tmp_path):
    rows = export_rows("A", [a.told_good for a in STUDY.labelled_actions()]) + export_rows("B", [True] * 12)
    rows += export_rows("D", [False] * 12, platform="debug", debug=True)
    path = tmp_path / "labels.csv"
    path.write_text(rows_to_csv(rows, LABEL_FIELDS))
    return path


def one_line_error(capsys, argv: list[str], expected: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert expected in err, err


def test_replay_writes_reports_that_add_up(classifiers_dir, labels_csv, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["replay", "--classifiers", str(classifiers_dir), "--labels", str(labels_csv), "--out", str(out)]) == 0
    assert "2 participants, 24 labels x 3 classifiers = 72 instances" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["actions.png", "grid.png", "grid.svg", "replay.json", "replay.md"]
    report = json.loads((out / "replay.json").read_text())
    assert sum(report["counts"].values()) == report["instances"] == 2 * 12 * 3
    assert report["accuracy_before"] == pytest.approx((8 + 10) / 24)
    assert report["exclusions"]["participants_excluded"]["debug"] == 1
    assert report["inputs"]["source"] == "file" and len(report["inputs"]["labels_file_sha256"]) == 64
    assert report["config"]["pretrain"]["seed"] == 2 and "numpy" in report["versions"]
    assert [p["participant"] for p in report["per_participant"]] == ["A", "B"]
    assert len(report["per_action"]) == 12
    md = (out / "replay.md").read_text()
    assert "12,000" in md and "8,580" in md and "57.5%" in md and "65.0%" in md
    import xml.etree.ElementTree as ET

    svg = ET.fromstring((out / "grid.svg").read_text())  # well-formed, so it can be inlined in the dashboard
    assert svg.tag == "{http://www.w3.org/2000/svg}svg" and len(svg.findall("{http://www.w3.org/2000/svg}rect")) == 36 + 3


def test_same_inputs_give_identical_files_for_any_jobs(classifiers_dir, labels_csv, tmp_path):
    for name, jobs in (("one", "1"), ("two", "2")):
        argv = ["replay", "--classifiers", str(classifiers_dir), "--labels", str(labels_csv), "--out", str(tmp_path / name),
                "--crowd-bootstrap", "20", "--jobs", jobs]
        assert main(argv) == 0
    for name in ("replay.json", "replay.md", "grid.svg", "grid.png", "actions.png"):
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes(), name


def test_jsonl_and_debug_flag(classifiers_dir, tmp_path):
    rows = export_rows("A", [True] * 12) + export_rows("D", [False] * 12, platform="debug", debug=True)
    path = tmp_path / "labels.jsonl"
    path.write_text(rows_to_jsonl(rows))
    out = tmp_path / "out"
    argv = ["replay", "--classifiers", str(classifiers_dir), "--labels", str(path), "--out", str(out), "--include-debug"]
    assert main(argv) == 0
    report = json.loads((out / "replay.json").read_text())
    assert report["participants"] == 2 and report["exclusions"]["debug_included"] == 1


def test_ground_truth_baselines_and_corrections_are_in_the_outputs(classifiers_dir, labels_csv, tmp_path, capsys):
    out = tmp_path / "cheb"
    argv = ["replay", "--classifiers", str(classifiers_dir), "--labels", str(labels_csv), "--out", str(out),
            "--ground-truth", "chebyshev", "--crowd-bootstrap", "5"]
    assert main(argv) == 0
    assert "(ground truth chebyshev)" in capsys.readouterr().out
    report = json.loads((out / "replay.json").read_text())
    assert report["ground_truth"] == report["config"]["ground_truth"] == "chebyshev"
    assert report["config"]["crowd_bootstrap_resamples"] == 5 and report["config"]["clear"]["features"] == "onehot"
    assert report["config"]["mace_e_step"] == "log space (pipeline.baselines.mace_e_step)"
    # A (toward the distractor) is right on 5 of 12 under chebyshev, B (all good) on 5
    assert report["baselines"]["raw"]["accuracy"] == pytest.approx(10 / 24)
    assert set(report["baselines"]) == {"raw", "majority", "dawid_skene", "mace", "clear"}
    assert report["corrections"]["correct_labels"]["labels"] + report["corrections"]["wrong_labels"]["labels"] == 24
    assert "chebyshev" in report["definitions"]["correct"]
    md = (out / "replay.md").read_text()
    assert "Dawid-Skene (crowd-kit)" in md and "Net turned from wrong to right" in md
    assert "depend only on the classifiers' predictions" in md


def test_bad_ground_truth_and_crowd_bootstrap(classifiers_dir, labels_csv, tmp_path, capsys):
    base = ["replay", "--classifiers", str(classifiers_dir), "--labels", str(labels_csv), "--out", str(tmp_path / "o")]
    one_line_error(capsys, base + ["--ground-truth", "euclid"], "invalid choice: 'euclid'")
    one_line_error(capsys, base + ["--crowd-bootstrap", "-1"], "--crowd-bootstrap must be 0 or more")
    one_line_error(capsys, base + ["--jobs", "0"], "--jobs must be at least 1")


def test_replay_filter_is_recorded_and_bad_filters_are_one_line_errors(classifiers_dir, labels_csv, tmp_path, capsys):
    base = ["replay", "--classifiers", str(classifiers_dir), "--labels", str(labels_csv), "--crowd-bootstrap", "0",
            "--jobs", "1"]
    out = tmp_path / "gated"
    assert main(base + ["--out", str(out), "--filter", "clear-gated", "--filter-param", "threshold=0.9"]) == 0
    report = json.loads((out / "replay.json").read_text())
    assert report["config"]["filter"] == {"name": "clear-gated", "params": {"threshold": 0.9, "temperature": 1.0}}
    assert report["config"]["clear"]["filter"] == "clear-gated"
    assert report["config"]["clear"]["filter_params"] == {"threshold": 0.9}
    assert "filter `clear-gated` (threshold = 0.9, temperature = 1.0" in (out / "replay.md").read_text()
    assert main(base + ["--out", str(tmp_path / "paper")]) == 0  # the paper's rule: no filter in the files
    paper = json.loads((tmp_path / "paper" / "replay.json").read_text())
    assert "filter" not in paper["config"] and "filter" not in paper["config"]["clear"]
    assert "The labels pass through the filter" not in (tmp_path / "paper" / "replay.md").read_text()
    assert paper["accuracy_after"] != report["accuracy_after"] or paper["counts"] != report["counts"]
    bad = base + ["--out", str(tmp_path / "bad")]
    one_line_error(capsys, bad + ["--filter", "vote"], "invalid choice: 'vote'")
    one_line_error(capsys, bad + ["--filter", "clear-gated", "--filter-param", "gate=0.9"], "has no parameter gate")
    one_line_error(capsys, bad + ["--filter", "clear-gated", "--filter-param", "threshold"], "expected NAME=NUMBER")
    assert not (tmp_path / "bad").exists()


def test_missing_classifiers_dir(labels_csv, tmp_path, capsys):
    one_line_error(capsys, ["replay", "--classifiers", str(tmp_path / "none"), "--labels", str(labels_csv),
                            "--out", str(tmp_path / "o")], "classifiers directory not found")


def test_tampered_classifiers(classifiers_dir, labels_csv, tmp_path, capsys):
    copy = tmp_path / "copy"
    shutil.copytree(classifiers_dir, copy)
    data = bytearray((copy / "classifiers.npz").read_bytes())
    data[-64] ^= 0xFF
    (copy / "classifiers.npz").write_bytes(bytes(data))
    one_line_error(capsys, ["replay", "--classifiers", str(copy), "--labels", str(labels_csv), "--out", str(tmp_path / "o")],
                   "does not match its manifest")


def test_bad_csv_column(classifiers_dir, labels_csv, tmp_path, capsys):
    text = labels_csv.read_text().replace("oracle_good", "oracle", 1)
    bad = tmp_path / "bad.csv"
    bad.write_text(text)
    one_line_error(capsys, ["replay", "--classifiers", str(classifiers_dir), "--labels", str(bad), "--out", str(tmp_path / "o")],
                   "missing column(s) oracle_good")


def test_bad_label_value_names_the_row(classifiers_dir, labels_csv, tmp_path, capsys):
    lines = labels_csv.read_text().splitlines()
    lines[3] = lines[3].replace(",good,", ",great,").replace(",bad,", ",great,")
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    one_line_error(capsys, ["replay", "--classifiers", str(classifiers_dir), "--labels", str(bad), "--out", str(tmp_path / "o")],
                   "row 3: label must be good, bad or not_sure")


def test_missing_database_file_and_source_required(classifiers_dir, tmp_path, capsys):
    one_line_error(capsys, ["replay", "--classifiers", str(classifiers_dir), "--db", f"sqlite:///{tmp_path / 'no.sqlite'}"],
                   "database file not found")
    one_line_error(capsys, ["replay", "--classifiers", str(classifiers_dir)], "one of the arguments --db --labels is required")


def test_pretrain_cli_and_its_bad_input(tmp_path, capsys):
    out = tmp_path / "pt"
    assert main(["pretrain", "--runs", "2", "--episodes", "5", "--seed", "1", "--out", str(out), "--ps-c", "none"]) == 0
    assert "2 CLEAR classifiers" in capsys.readouterr().out
    assert json.loads((out / "manifest.json").read_text())["curves"]["keys"] == ["clear", "q"]
    one_line_error(capsys, ["pretrain", "--runs", "2", "--episodes", "5", "--out", str(out), "--ps-c", "x"], "--ps-c: 'x'")
    one_line_error(capsys, ["pretrain", "--runs", "0", "--out", str(out)], "--runs must be at least 1")


def test_simulate_crowd_unreachable_server(capsys):
    from app.throwaway_postgres import free_port

    one_line_error(capsys, ["simulate-crowd", "--participants", "1", "--url", f"http://127.0.0.1:{free_port()}",
                            "--timeout", "2"], "cannot reach the study server")
    one_line_error(capsys, ["simulate-crowd", "--accuracy", "0.1", "--url", "http://127.0.0.1:1"], "below 0.3333")


class _StubStudyServer:
    """A loopback HTTP server answering GET /api/study with a fixed status and JSON body."""

    def __init__(self, status: int, body: dict):
        import http.server
        import threading

        payload = json.dumps(body).encode()

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self):  # http.server's name
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(payload)))
                self.end_headers()
                self.wfile.write(payload)

            def log_message(self, *args):  # keep the test output clean
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server.server_address[1]}"

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.server.shutdown()
        self.server.server_close()


def test_simulate_crowd_server_error_and_other_study(capsys):
    with _StubStudyServer(503, {"detail": "study closed for maintenance"}) as stub:
        one_line_error(capsys, ["simulate-crowd", "--participants", "1", "--url", stub.url],
                       "GET /api/study answered 503: study closed for maintenance")
    with _StubStudyServer(200, {"id": "another-study", "clips": []}) as stub:
        one_line_error(capsys, ["simulate-crowd", "--participants", "1", "--url", stub.url],
                       "the server runs study 'another-study'")
