"""Fig. 4-style learning-curve plots, drawn from saved arrays (matplotlib, Agg).

Plots never run an experiment: they take the ``(n_runs, n_episodes)`` return
arrays that :mod:`pipeline.experiment` saved in ``curves.npz``. PNGs carry no
software or date metadata, so the same arrays give byte-identical files.
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from pipeline.stats import mean_curve_band

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def learning_curves_png(curves: Mapping[str, np.ndarray], title: str, confidence: float = 0.95) -> bytes:
    """A PNG (bytes) with one mean curve and CI band per algorithm.

    ``curves`` maps a legend label to returns of shape ``(n_runs, n_episodes)``;
    the band is the per-episode Student-t ``confidence`` interval of the mean.
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.2), dpi=100)
    ax = fig.subplots()
    for label, returns in curves.items():
        returns = np.asarray(returns, dtype=np.float64)
        mean, low, high = mean_curve_band(returns, confidence)
        episodes = np.arange(1, mean.size + 1)
        (line,) = ax.plot(episodes, mean, label=label, linewidth=1.2)
        ax.fill_between(episodes, low, high, color=line.get_color(), alpha=0.2, linewidth=0)
    ax.set_xlabel("episode")
    ax.set_ylabel("return (sum of rewards)")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize="small", ncol=2, framealpha=0.85)  # early episodes are low for every learner
    ax.grid(alpha=0.3)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", metadata={"Software": None})
    return buffer.getvalue()


def reliability_png(diagrams: Mapping[str, dict[str, object]], title: str) -> bytes:
    """A PNG (bytes) of reliability diagrams: observed share against mean predicted probability per bin,
    one line per entry of ``diagrams`` (each :func:`pipeline.calibration.reliability`'s data), with the
    diagonal of perfect calibration and each entry's ECE in the legend."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.8, 4.6), dpi=100)
    ax = fig.subplots()
    ax.plot([0, 1], [0, 1], color="0.6", linestyle="--", linewidth=1, label="perfectly calibrated")
    for label, data in diagrams.items():
        points = [(p, o) for p, o in zip(data["mean_predicted"], data["observed"])  # type: ignore[call-overload]  # JSON lists
                  if p is not None]
        ece = data["ece"]
        suffix = f" (ECE {ece:.3f})" if isinstance(ece, float) else ""
        ax.plot([p for p, _ in points], [o for _, o in points], marker="o", markersize=3, linewidth=1.2,
                label=f"{label}{suffix}")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("predicted P(good)")
    ax.set_ylabel("observed share good (true goal)")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize="small", framealpha=0.85)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", metadata={"Software": None})
    return buffer.getvalue()


def png_bytes(fig: Figure) -> bytes:
    """``fig`` as PNG bytes with no software or date metadata (the same figure gives the same bytes)."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", metadata={"Software": None})
    return buffer.getvalue()


def new_figure(**kwargs: Any) -> Figure:
    """A matplotlib ``Figure`` on the Agg backend (no display needed); ``kwargs`` go to ``Figure``."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    return Figure(**kwargs)
