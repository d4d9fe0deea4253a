"""Table I of the paper: mean AUC of CLEAR, Q, PS-min and PS-max per distractor placement.

Built from the ``results`` list of ``summary.json`` (one dict per placement ×
algorithm with ``placement``, ``algorithm``, ``C`` and ``auc_mean``), so the
table can be regenerated from saved results alone.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from pipeline.placements import paper_placements, placement_label

#: Table I's columns, in the paper's order.
COLUMNS: tuple[str, ...] = ("CLEAR", "Q", "PS-min", "PS-max")


@dataclass(frozen=True)
class TableRow:
    """One placement's row. AUCs are None when that algorithm was not run."""

    label: str
    placement: tuple[int, int]
    clear: float | None
    q: float | None
    ps_min: float | None
    ps_min_algorithm: str | None
    ps_min_C: float | None
    ps_max: float | None
    ps_max_algorithm: str | None
    ps_max_C: float | None


def table1_rows(results: Sequence[dict[str, Any]], grid: int) -> list[TableRow]:
    """Rows in the paper's placement order (other placements after, in input order).

    PS-min and PS-max are the Policy Shaping algorithms (every ``ps-*``,
    ps-pstar included) with the lowest and highest mean AUC at that placement.
    """
    by_placement: dict[tuple[int, int], list[dict[str, Any]]] = {}
    for r in results:
        by_placement.setdefault(tuple(r["placement"]), []).append(r)
    paper = [p for p in paper_placements(grid) if p in by_placement]
    order = paper + [p for p in by_placement if p not in paper]
    rows = []
    for placement in order:
        cells = {r["algorithm"]: r for r in by_placement[placement]}
        ps = [r for r in by_placement[placement] if r["algorithm"].startswith("ps-")]
        lo = min(ps, key=lambda r: r["auc_mean"]) if ps else None
        hi = max(ps, key=lambda r: r["auc_mean"]) if ps else None
        rows.append(
            TableRow(
                label=placement_label(placement, grid),
                placement=placement,
                clear=cells["clear"]["auc_mean"] if "clear" in cells else None,
                q=cells["q"]["auc_mean"] if "q" in cells else None,
                ps_min=lo["auc_mean"] if lo else None,
                ps_min_algorithm=lo["algorithm"] if lo else None,
                ps_min_C=lo["C"] if lo else None,
                ps_max=hi["auc_mean"] if hi else None,
                ps_max_algorithm=hi["algorithm"] if hi else None,
                ps_max_C=hi["C"] if hi else None,
            )
        )
    return rows


def _auc_text(value: float | None) -> str:
    return "—" if value is None else f"{value:.0f}"


def _c_text(algorithm: str | None, C: float | None) -> str:
    if algorithm is None:
        return "—"
    if algorithm == "ps-pstar":
        return f"p* = {C:.3f}"
    return f"{C:g}"


def table1_markdown(rows: Sequence[TableRow]) -> str:
    """Table I as a markdown table; AUCs rounded to integers like the paper's."""
    lines = [
        "| Distractor | (x, y) | CLEAR | Q | PS-min | C of PS-min | PS-max | C of PS-max |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r.label} | ({r.placement[0]}, {r.placement[1]}) | {_auc_text(r.clear)} | {_auc_text(r.q)} "
            f"| {_auc_text(r.ps_min)} | {_c_text(r.ps_min_algorithm, r.ps_min_C)} "
            f"| {_auc_text(r.ps_max)} | {_c_text(r.ps_max_algorithm, r.ps_max_C)} |"
        )
    return "\n".join(lines) + "\n"


def table1_csv(rows: Sequence[TableRow]) -> str:
    """Table I as CSV with full-precision AUCs (empty cells where not run)."""

    def num(v: float | None) -> str:
        return "" if v is None else repr(float(v))

    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(
        ["distractor", "x", "y", "CLEAR", "Q", "PS-min", "PS-min algorithm", "PS-min C", "PS-max", "PS-max algorithm", "PS-max C"]
    )
    for r in rows:
        writer.writerow(
            [
                r.label, r.placement[0], r.placement[1], num(r.clear), num(r.q),
                num(r.ps_min), r.ps_min_algorithm or "", num(r.ps_min_C),
                num(r.ps_max), r.ps_max_algorithm or "", num(r.ps_max_C),
            ]
        )
    return buffer.getvalue()
