"""Replay's figures: accuracy per grid cell (SVG and PNG) and the decisions per labelled action (PNG)."""

from __future__ import annotations

import io
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.study import StudyDefinition, StudyObject

if TYPE_CHECKING:
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle


def percent(value: float | None, digits: int = 1) -> str:
    """A share as a percentage, ``"n/a"`` for None: 0.575 -> "57.5%"."""
    return "n/a" if value is None else f"{100 * value:.{digits}f}%"


def percent_ci(pair: Sequence[float | None]) -> str:
    """A (low, high) pair of shares as "[57.5, 65.0]" (percent), ``"n/a"`` if either is None."""
    low, high = pair
    return "n/a" if low is None or high is None else f"[{100 * low:.1f}, {100 * high:.1f}]"


def _cell_values(report: dict[str, Any], grid: int, key: str) -> np.ndarray:
    """``(grid, grid)`` array indexed ``[y, x]`` of a per-cell statistic, NaN where no label starts."""
    values = np.full((grid, grid), np.nan)
    for c in report["per_cell"]:
        v = c[key]
        values[c["cell"][1], c["cell"][0]] = np.nan if v is None else v
    return values


def _accuracy_colour(value: float) -> str:
    """Red (0) through yellow (0.5) to green (1), as #rrggbb."""
    value = min(1.0, max(0.0, value))
    red = 220 if value < 0.5 else int(220 - (value - 0.5) * 2 * 180)
    green = int(60 + value * 2 * 140) if value < 0.5 else 200
    return f"#{red:02x}{green:02x}50"


def grid_svg(report: dict[str, Any], study: StudyDefinition, cell_px: int = 64) -> str:
    """An inline SVG of the study grid: per cell, accuracy before → after, coloured by after.

    y grows upward (N = +y) as in the study definition. The true goal is outlined in
    the goal object's colour, the distractor in the distractor's, the start dashed.
    """
    from html import escape

    n = study.grid_size
    size = n * cell_px
    by_cell = {tuple(c["cell"]): c for c in report["per_cell"]}

    def rgb(obj: StudyObject) -> str:
        r, g, b, _ = obj.rgba
        return f"#{int(r * 255):02x}{int(g * 255):02x}{int(b * 255):02x}"

    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {size + 2} {size + 2}" width="{size + 2}" '
        f'height="{size + 2}" role="img" aria-label="accuracy before and after CLEAR per grid cell">'
    ]
    for x in range(n):
        for y in range(n):
            left, top = 1 + x * cell_px, 1 + (n - 1 - y) * cell_px
            c = by_cell.get((x, y))
            fill = "#eeeeee" if c is None or c["accuracy_after"] is None else _accuracy_colour(c["accuracy_after"])
            title = f"({x}, {y})"
            if c is not None:
                title += (
                    f": {c['labels']} labels, before {percent(c['accuracy_before'])}, after {percent(c['accuracy_after'])} "
                    f"(95% CI {percent_ci(c['ci95']['accuracy_after'])}), discarded {percent(c['rates']['discard'])}"
                )
            parts.append(
                f'<rect x="{left}" y="{top}" width="{cell_px}" height="{cell_px}" fill="{fill}" stroke="#999">'
                f"<title>{escape(title)}</title></rect>"
            )
            parts.append(
                f'<text x="{left + 3}" y="{top + 11}" font-size="9" fill="#555">{x},{y}</text>'
            )
            if c is not None:
                parts.append(
                    f'<text x="{left + cell_px / 2}" y="{top + cell_px / 2}" font-size="11" text-anchor="middle">'
                    f"{escape(percent(c['accuracy_before'], 0))}</text>"
                    f'<text x="{left + cell_px / 2}" y="{top + cell_px / 2 + 15}" font-size="12" font-weight="bold" '
                    f'text-anchor="middle">→ {escape(percent(c["accuracy_after"], 0))}</text>'
                )
    marks = [(study.goal, rgb(study.objects["goal"]), "", "true goal"),
             (study.distractor, rgb(study.objects["distractor"]), "", "distractor"),
             (study.start, "#333333", ' stroke-dasharray="4 3"', "start")]  # fmt: skip
    for (x, y), colour, dash, name in marks:
        left, top = 1 + x * cell_px, 1 + (n - 1 - y) * cell_px
        parts.append(
            f'<rect x="{left + 2}" y="{top + 2}" width="{cell_px - 4}" height="{cell_px - 4}" fill="none" '
            f'stroke="{colour}" stroke-width="3"{dash}><title>{escape(name)} ({x}, {y})</title></rect>'
        )
        if name != "start":
            parts.append(
                f'<text x="{left + cell_px / 2}" y="{top + cell_px / 2 + 4}" font-size="10" text-anchor="middle" '
                f'fill="{colour}">{escape(name)}</text>'
            )
    parts.append("</svg>")
    return "".join(parts)


def _figure() -> type[Figure]:
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    return Figure


def _png(fig: Figure) -> bytes:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", metadata={"Software": None})
    return buffer.getvalue()


def grid_png(report: dict[str, Any], study: StudyDefinition) -> bytes:
    """Two 6×6 heat maps: accuracy before and after filtering per cell (the state an action starts from)."""
    Figure = _figure()
    n = study.grid_size
    fig = Figure(figsize=(9.0, 4.4), dpi=100)
    axes = fig.subplots(1, 2)
    for ax, key, title in zip(axes, ("accuracy_before", "accuracy_after"), ("before filtering", "kept or inverted")):
        values = _cell_values(report, n, key)
        image = ax.imshow(np.ma.masked_invalid(values), origin="lower", cmap="RdYlGn", vmin=0, vmax=1)
        for y in range(n):
            for x in range(n):
                if np.isfinite(values[y, x]):
                    ax.text(x, y, f"{100 * values[y, x]:.0f}%", ha="center", va="center", fontsize=8)
        for (x, y), colour, label in ((study.goal, "red", "goal"), (study.distractor, "blue", "distractor")):
            ax.add_patch(_square(x, y, colour))
            ax.text(x, y - 0.38, label, ha="center", va="center", fontsize=6, color=colour)
        ax.set_xticks(range(n))
        ax.set_yticks(range(n))
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_title(f"Accuracy {title}")
    fig.colorbar(image, ax=axes, fraction=0.03)
    return _png(fig)


def _square(x: int, y: int, colour: str) -> Rectangle:
    from matplotlib.patches import Rectangle

    return Rectangle((x - 0.5, y - 0.5), 1, 1, fill=False, edgecolor=colour, linewidth=2)


def actions_png(report: dict[str, Any]) -> bytes:
    """Bars per labelled action: accuracy before and after filtering (95% CI over classifiers), discard rate."""
    Figure = _figure()
    actions = report["per_action"]
    fig = Figure(figsize=(10.0, 4.2), dpi=100)
    ax = fig.subplots()
    xs = np.arange(len(actions))
    before = [np.nan if a["accuracy_before"] is None else a["accuracy_before"] for a in actions]
    after = [np.nan if a["accuracy_after"] is None else a["accuracy_after"] for a in actions]
    low = [a["ci95"]["accuracy_after"][0] for a in actions]
    high = [a["ci95"]["accuracy_after"][1] for a in actions]
    err = np.array(
        [[0 if lo is None or np.isnan(v) else v - lo for v, lo in zip(after, low)],
         [0 if hi is None or np.isnan(v) else hi - v for v, hi in zip(after, high)]]
    )  # fmt: skip
    ax.bar(xs - 0.27, before, 0.27, label="before filtering")
    ax.bar(xs, after, 0.27, yerr=err, capsize=2, label="kept or inverted (95% CI)")
    ax.bar(xs + 0.27, [a["rates"]["discard"] or 0 for a in actions], 0.27, label="discard rate", color="#999999")
    ax.set_xticks(xs)
    ax.set_xticklabels(
        [f"{a['clip']}.{a['step']} ({a['state'][0]},{a['state'][1]}) {a['action_name']}\n"
         f"{'good' if a['oracle_good'] else 'bad'}" for a in actions],
        fontsize=7,
    )  # fmt: skip
    ax.set_ylim(0, 1)
    ax.set_ylabel("fraction")
    ax.set_title("Per labelled action (clip.step, state, action, true-goal oracle)")
    ax.legend(fontsize="small", loc="upper right")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return _png(fig)
