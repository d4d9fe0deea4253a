"""Replays of the study's labels: where they live and how one is made (used by the CLI and the admin routes).

A replay passes labels through the pretrained CLEAR classifiers in
``DATA_DIR/classifiers`` (``clear-study pretrain``'s default output) and writes
``DATA_DIR/replay/<UTC time>/`` (:data:`pipeline.replay.REPLAY_FILES`). The latest
directory holding a ``replay.json`` is "the latest replay".
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from app.core.outputs import latest_output_dir, new_output_dir

#: Where ``clear-study pretrain`` writes its classifiers by default, under DATA_DIR.
CLASSIFIERS_SUBDIR = "classifiers"

#: Where replays go by default and where the admin dashboard looks for the latest one.
REPLAY_SUBDIR = "replay"

if TYPE_CHECKING:
    from pipeline.filters import Filter


def default_replay_dir(data_dir: Path) -> Path:
    """A new directory DATA_DIR/replay/<UTC time>, with a suffix if that name is taken."""
    return new_output_dir(Path(data_dir) / REPLAY_SUBDIR)


def latest_replay_dir(data_dir: Path) -> Path | None:
    """The newest DATA_DIR/replay/<name>/ (by name, i.e. UTC time) that holds a replay.json."""
    return latest_output_dir(Path(data_dir) / REPLAY_SUBDIR, "replay.json")


def replay_to_directory(
    rows: list[dict],
    inputs: dict,
    classifiers_dir: str | Path,
    out: str | Path,
    *,
    include_debug: bool = False,
    include_incomplete: bool = False,
    exclude_synthetic: bool = False,
    include_flagged: bool = False,
    seed: int = 0,
    n_resamples: int = 2000,
    ground_truth: str = "manhattan",
    crowd_resamples: int | None = None,
    jobs: int = 1,
    filter_name: str | None = None,
    filter_params: dict[str, float] | None = None,
) -> dict:
    """Load the classifiers, select the labels, replay them and write the outputs; returns replay.json's dict.

    ``inputs`` describes where ``rows`` came from (recorded in replay.json with their
    hash). ``ground_truth`` is one of :data:`pipeline.study.GROUND_TRUTHS`;
    ``crowd_resamples`` the participant-bootstrap resamples of the crowd-kit baselines
    (None: :data:`pipeline.baselines.CROWD_RESAMPLES`), refitted in ``jobs`` worker
    processes (the outputs do not depend on it). CLEAR's reading is the one the
    classifiers were pretrained under, recorded in replay.json's ``config.clear``. The labels pass
    through the reading's filter (the paper's rule unless the classifiers were pretrained under another),
    at its trust C; ``filter_name`` and ``filter_params`` (:data:`pipeline.filters.FILTERS`) replace it.
    A filter other than the paper's is recorded in ``config.filter`` and ``config.clear``, and
    :func:`pipeline.filters.check_config` refuses one the reading cannot run (one line).
    """
    from pipeline.baselines import CROWD_RESAMPLES, MACE_RESTARTS
    from pipeline.clear import CLEARConfig
    from pipeline.filters import DEFAULT_FILTER, filter_of
    from pipeline.outputs import package_versions
    from pipeline.pretrain import load_classifiers
    from pipeline.replay.inputs import rows_digest, select_labels
    from pipeline.replay.report import full_report, replay_report, write_replay
    from pipeline.study import check_ground_truth

    check_ground_truth(ground_truth)
    crowd_resamples = CROWD_RESAMPLES if crowd_resamples is None else crowd_resamples
    if n_resamples < 100:
        raise ValueError(f"--bootstrap must be at least 100, got {n_resamples}")
    if crowd_resamples < 0:
        raise ValueError(f"--crowd-bootstrap must be 0 or more, got {crowd_resamples}")
    if jobs < 1:
        raise ValueError(f"--jobs must be at least 1, got {jobs}")
    loaded = load_classifiers(classifiers_dir)
    labels = select_labels(
        rows,
        loaded.study,
        include_debug=include_debug,
        include_incomplete=include_incomplete,
        exclude_synthetic=exclude_synthetic,
        include_flagged=include_flagged,
        source=inputs.get("labels_file", "labels"),
    )
    clear_reading = loaded.manifest["config"].get("clear") or {}
    if filter_name is not None or filter_params:
        # the filter the labels pass through instead of the one the classifiers were pretrained under
        clear_reading = CLEARConfig(**{**clear_reading, "filter": filter_name or clear_reading.get("filter", DEFAULT_FILTER),
                                       "filter_params": dict(filter_params or {})}).to_dict()
    filter_: Filter | None = filter_of(CLEARConfig(**clear_reading))
    if filter_ is not None and filter_.name == DEFAULT_FILTER and not clear_reading.get("filter_params"):
        filter_ = None  # the paper's rule, by its own code path (replay_counts' default)
    report = replay_report(loaded.classifiers, labels, loaded.study, loaded.grid, loaded.features, seed, n_resamples,
                           ground_truth=ground_truth, crowd_resamples=crowd_resamples,
                           prediction=clear_reading.get("prediction", "argmax"), jobs=jobs, filter_=filter_,
                           trust=float(clear_reading.get("C", 0.8)))
    inputs = {
        **inputs,
        "rows": len(rows),
        "rows_sha256": rows_digest(rows),
        "classifiers_dir": str(classifiers_dir),
        "classifiers_sha256": loaded.sha256,
        "study_id": loaded.study.id,
        "study_digest": loaded.study.digest(),
    }
    config = {
        "seed": seed,
        "bootstrap_resamples": n_resamples,
        "crowd_bootstrap_resamples": crowd_resamples,
        "mace_restarts": MACE_RESTARTS,
        "mace_e_step": "log space (pipeline.baselines.mace_e_step)",
        "confidence": 0.95,
        "ground_truth": ground_truth,
        "clear": clear_reading,
        **({"filter": {"name": filter_.name, "params": filter_.params}} if filter_ is not None else {}),
        "include_debug": include_debug,
        "include_incomplete": include_incomplete,
        "exclude_synthetic": exclude_synthetic,
        "include_flagged": include_flagged,
        "classifiers": loaded.manifest["classifiers"],
        "pretrain": {"seed": loaded.manifest["seed"], "config": loaded.manifest["config"]},
    }
    return write_replay(full_report(report, inputs, config, package_versions()), loaded.study, out)


def _pct(value: float | None) -> str:
    return "n/a" if value is None else f"{100 * value:.1f}%"


def summary_line(report: dict) -> str:
    """One line: instances, decisions and accuracies (used by the CLI and the dashboard)."""
    c = report["counts"]
    line = (
        f"replay: {report['participants']} participants, {report['labels']} labels x "
        f"{report['classifiers']} classifiers = {report['instances']} instances: kept {c['keep']}, inverted {c['invert']}, "
        f"discarded {c['discard']}, added {c['add']}; accuracy {_pct(report['accuracy_before'])} before, "
        f"{_pct(report['accuracy_after'])} of kept or inverted"
    )
    if "ground_truth" in report:
        line += f" (ground truth {report['ground_truth']})"
    return line
