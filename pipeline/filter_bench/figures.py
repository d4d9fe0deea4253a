"""The filter benchmark's figures, drawn from the numbers saved in filters.json (never from a run).

Each function takes the ``simulation`` section of filters.json
(:func:`pipeline.filter_bench.simulation.simulation_section`) and returns PNG bytes; the same
numbers give the same bytes. A learner keeps its colour in every figure.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.plots import new_figure, png_bytes

if TYPE_CHECKING:
    from matplotlib.axes import Axes

#: What each part of the feedback is called in the first figure.
PART_TITLES: dict[str, str] = {"spoken": "Pairs the teacher spoke about (kept or flipped)",
                               "added": "Pairs the filter added feedback to"}


def _colours(names: list[str]) -> dict[str, Any]:
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return {name: cmap(i % 10) for i, name in enumerate(names)}


def _values(items: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(value, low, high)`` arrays from ``{"value", "ci95"}`` dicts, NaN where undefined."""
    def number(v: float | None) -> float:
        return np.nan if v is None else float(v)

    return (np.array([number(i["value"]) for i in items]), np.array([number(i["ci95"][0]) for i in items]),
            np.array([number(i["ci95"][1]) for i in items]))


def _band(ax: Axes, x: np.ndarray, items: list[dict[str, Any]], colour: Any, label: str | None,
          style: str = "-") -> None:
    value, low, high = _values(items)
    ax.plot(x, value, style, marker="o", markersize=3, linewidth=1.3, color=colour, label=label)
    ax.fill_between(x, low, high, color=colour, alpha=0.15, linewidth=0)


def accuracy_png(sim: dict[str, Any]) -> bytes:
    """The figure a reader looks for first: the accuracy of the feedback after filtering against the
    teacher's accuracy, one line per filter (95 % CI bands over runs), with the diagonal.

    Two panels side by side, the pairs the teacher spoke about and the pairs the filter added
    feedback to; under each, that part's share of all the feedback the learner was told.
    """
    rows = sim["accuracy"]["rows"]
    accuracies = np.array(sim["accuracy"]["accuracies"], dtype=np.float64)
    order = np.argsort(accuracies)
    colours = _colours(sim["learners"])
    fig = new_figure(figsize=(11.0, 6.2), dpi=100)
    grid = fig.add_gridspec(2, 2, height_ratios=(3.0, 1.2), hspace=0.08, wspace=0.18)
    for column, part in enumerate(("spoken", "added")):
        top = fig.add_subplot(grid[0, column])
        bottom = fig.add_subplot(grid[1, column], sharex=top)
        top.plot([0, 1], [0, 1], "--", color="0.55", linewidth=1, label="the teacher's accuracy (diagonal)")
        for name in sim["filters"]:
            series = [next(r for r in rows if r["filter"] == name and r["accuracy"] == accuracies[i]) for i in order]
            if part == "added" and all(s[part]["count"] == 0 for s in series):
                continue  # a filter that never adds (none) has no line here
            _band(top, accuracies[order], [s[part]["accuracy"] for s in series], colours[name], name)
            _band(bottom, accuracies[order], [s[part]["share"] for s in series], colours[name], None)
        top.set_xlim(min(0.38, float(accuracies.min()) - 0.02), 1.02)
        top.set_ylim(0, 1)
        top.set_title(PART_TITLES[part], fontsize="medium")
        top.set_ylabel("feedback agreeing with the true goal" if column == 0 else "")
        top.grid(alpha=0.3)
        top.tick_params(labelbottom=False)
        bottom.set_ylim(0, 1)
        bottom.set_ylabel("share of all\nfeedback told" if column == 0 else "")
        bottom.set_xlabel("the teacher's accuracy (mistake teacher, error = 1 - accuracy)")
        bottom.grid(alpha=0.3)
        if column == 0:  # every filter has a line on the spoken pairs: one legend for both panels
            handles, labels = top.get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize="small", frameon=False)
    fig.subplots_adjust(bottom=0.17, top=0.9)
    fig.suptitle("What the learner is told, by the teacher's accuracy (95% CI over runs)")
    return png_bytes(fig)


def auc_by_teacher_png(sim: dict[str, Any]) -> bytes:
    """Mean AUC over placements per teacher model, one marker per learner with its 95 % CI."""
    teachers = [t["name"] for t in sim["teachers"] if t["in_models"]] or [t["name"] for t in sim["teachers"]]
    learners = sim["learners"]
    colours = _colours(learners)
    fig = new_figure(figsize=(11.0, 4.4), dpi=100)
    ax = fig.subplots()
    width = 0.8 / len(learners)
    for i, name in enumerate(learners):
        items = [next(o["auc"] for o in sim["overall"] if o["teacher"] == t and o["learner"] == name) for t in teachers]
        value, low, high = _values(items)
        x = np.arange(len(teachers)) - 0.4 + width * (i + 0.5)
        ax.errorbar(x, value, yerr=np.vstack([value - low, high - value]), fmt="o", markersize=4, capsize=2,
                    color=colours[name], label=name)
    ax.set_xticks(np.arange(len(teachers)))
    ax.set_xticklabels(teachers, fontsize="small", rotation=15)
    ax.set_ylabel("AUC (mean over placements)")
    ax.set_title("Area under the learning curve by teacher model (95% CI)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize="small", ncol=len(learners), loc="upper center", bbox_to_anchor=(0.5, -0.18), frameon=False)
    fig.tight_layout()
    return png_bytes(fig)


def auc_by_accuracy_png(sim: dict[str, Any]) -> bytes:
    """Mean AUC over placements against the teacher's accuracy (the mistake grid), one line per learner."""
    grid = sorted((t["accuracy"], t["name"]) for t in sim["teachers"] if t["accuracy"] is not None)
    learners = sim["learners"]
    colours = _colours(learners)
    fig = new_figure(figsize=(7.0, 4.6), dpi=100)
    ax = fig.subplots()
    x = np.array([p for p, _ in grid])
    for name in learners:
        items = [next(o["auc"] for o in sim["overall"] if o["teacher"] == t and o["learner"] == name) for _, t in grid]
        _band(ax, x, items, colours[name], name)
    ax.set_xlabel("the teacher's accuracy (mistake teacher)")
    ax.set_ylabel("AUC (mean over placements)")
    ax.set_title("Area under the learning curve by teacher accuracy (95% CI)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small", loc="upper left", framealpha=0.85)
    fig.tight_layout()
    return png_bytes(fig)
