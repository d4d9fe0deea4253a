"""The filter benchmark's report: filters.json (every number), FILTERS.md (from its template) and figures.

The report is data plus a template. :func:`build_report` assembles the dict that filters.json
holds: the command, the versions, the protocol, each half's section (``simulation`` from
:mod:`pipeline.filter_bench.simulation`; ``replay`` and ``teach`` when they are run) and the
``verdict``, plain-words sentences computed by :func:`verdict` from those numbers alone.
:func:`render_markdown` feeds the dict to ``pipeline/templates/filters.md.j2``; the figures of
:mod:`pipeline.filter_bench.figures` are drawn from the same dict. So FILTERS.md and the PNGs
are a pure function of filters.json, and regenerating them from it gives the same bytes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pipeline.reproduce import ALPHA, _ci, _fmt, _p, _pct, significant

#: A part of the feedback "stays flat" when its accuracy moves less than this (a share) across the
#: whole accuracy grid, while the teacher's own moves by the grid's width (60 points by default).
FLAT = 0.05
#: The report's Markdown file and its template.
MARKDOWN = "FILTERS.md"
TEMPLATE = "filters.md.j2"
#: The JSON with every number, and the per-run arrays behind it.
JSON = "filters.json"
RUNS = "runs.npz"


def build_report(command: str, versions: dict[str, str], simulation: dict[str, Any], config: dict[str, Any],
                 **sections: dict[str, Any] | None) -> dict[str, Any]:
    """The content of filters.json: ``simulation`` (its section), ``config`` (the simulation's
    :meth:`~pipeline.filter_bench.simulation.SimulationConfig.to_dict`), any further ``sections``
    (``replay=...``, ``teach=...``; None leaves one out) and the verdict computed from them all."""
    report: dict[str, Any] = {"command": command, "versions": versions, "alpha": ALPHA, "flat": FLAT,
                              "config": {"simulation": config}, "simulation": simulation}
    report.update({name: section for name, section in sections.items() if section is not None})
    report["verdict"] = verdict(report)
    return report


# --- the verdict ----------------------------------------------------------------------------


def _better(against: dict[str, Any]) -> bool:
    return against["difference"] > 0 and significant(against["p"])


def _worse(against: dict[str, Any]) -> bool:
    return against["difference"] < 0 and significant(against["p"])


def trend(points: list[tuple[float, dict[str, Any]]]) -> str:
    """How a part's accuracy moves with the teacher's: ``points`` are (teacher accuracy, ``{"value",
    "ci95"}``). "rises" when the value at the highest accuracy is above the one at the lowest with
    CIs apart, "falls" likewise below, "flat" when every value lies within :data:`FLAT`, else
    "mixed"; "undefined" with fewer than two defined points."""
    defined = sorted((p, v) for p, v in points if v["value"] is not None)
    if len(defined) < 2:
        return "undefined"
    values = [v["value"] for _, v in defined]
    if max(values) - min(values) < FLAT:
        return "flat"
    (_, low), (_, high) = defined[0], defined[-1]
    apart = None not in (low["ci95"][0], high["ci95"][0])
    if apart and high["value"] > low["value"] and high["ci95"][0] > low["ci95"][1]:
        return "rises"
    if apart and high["value"] < low["value"] and high["ci95"][1] < low["ci95"][0]:
        return "falls"
    return "mixed"


def findings(sim: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per filter, the numbers the verdict quotes.

    ``better_q`` / ``worse_q`` / ``better_ps`` / ``worse_ps``: the "teacher (placement)" cells where
    its mean AUC is above / below Q-learning's (PS-p*'s) with Tukey p < α; ``cells``: how many cells;
    ``everywhere_q`` / ``everywhere_ps``: the teachers under which it beats the baseline at every
    placement; ``spoken`` / ``added``: the accuracy-grid trend (:func:`trend`) with its range;
    ``added_share``: the added part's share of what the learner was told, lowest and highest over
    the grid; ``best_under``: the teachers under which its mean AUC over placements is the
    highest of all learners.
    """
    teachers = [t["name"] for t in sim["teachers"]]
    grid = sorted((t["accuracy"], t["name"]) for t in sim["teachers"] if t["accuracy"] is not None)
    out: dict[str, dict[str, Any]] = {}
    for name in sim["filters"]:
        cells = [c for c in sim["cells"]]
        where = {key: [f"{c['teacher']} {c['label']}" for c in cells if test(c["against"][name][base])]
                 for key, test, base in (("better_q", _better, "q"), ("worse_q", _worse, "q"),
                                         ("better_ps", _better, "ps-pstar"), ("worse_ps", _worse, "ps-pstar"))}
        everywhere = {key: [t for t in teachers if all(test(c["against"][name][base]) for c in cells if c["teacher"] == t)]
                      for key, test, base in (("everywhere_q", _better, "q"), ("everywhere_ps", _better, "ps-pstar"))}
        rows = {row["teacher"]: row for row in sim["feedback"] if row["filter"] == name}
        parts = {}
        for part in ("spoken", "added"):
            points = [(p, rows[t][part]["accuracy"]) for p, t in grid]
            values = [v["value"] for _, v in points if v["value"] is not None]
            parts[part] = {"trend": trend(points), "range": [min(values), max(values)] if values else None,
                           "at": [[p, v["value"]] for p, v in points]}
        shares = [rows[t]["added"]["share"]["value"] for _, t in grid if rows[t]["added"]["share"]["value"] is not None]
        out[name] = {"cells": len(cells), **where, **everywhere, **parts,
                     "added_share": [min(shares), max(shares)] if shares else None, "best_under": []}
    for teacher in teachers:
        overall = {o["learner"]: o["auc"]["value"] for o in sim["overall"] if o["teacher"] == teacher}
        best = max(overall, key=lambda n: overall[n])
        if best in out:
            out[best]["best_under"].append(teacher)
    return out


def _names(names: list[str]) -> str:
    quoted = [f"`{n}`" for n in names]
    return quoted[0] if len(quoted) == 1 else ", ".join(quoted[:-1]) + " and " + quoted[-1]


def _span(values: list[float]) -> str:
    """``[0.452, 0.931]`` as ``45–93%`` (``70%`` when both round alike)."""
    low, high = (f"{100 * v:.0f}" for v in values)
    return f"{low}%" if low == high else f"{low}–{high}%"


def verdict(report: dict[str, Any]) -> list[str]:
    """The benchmark's conclusions in plain words, each computed from the report's numbers (see
    :func:`findings`); a sentence per question: which filters beat Q-learning and PS-p* under which
    teachers, which filters' feedback follows the teacher's accuracy, how much of it is added."""
    sim = report["simulation"]
    found = findings(sim)
    lines = []
    for name, f in found.items():
        text = (f"`{name}` collects significantly more reward than Q-learning in {len(f['better_q'])} of {f['cells']} "
                f"teacher × placement cells (significantly less in {len(f['worse_q'])}), and more than PS-p* in "
                f"{len(f['better_ps'])} (less in {len(f['worse_ps'])})")
        if f["everywhere_q"]:
            text += f"; it beats Q-learning at every placement under {_names(f['everywhere_q'])}"
        if f["everywhere_ps"]:
            text += f"; it beats PS-p* at every placement under {_names(f['everywhere_ps'])}"
        lines.append(text + ".")
    best = {name: f["best_under"] for name, f in found.items() if f["best_under"]}
    if best:
        ranked = sorted(best.items(), key=lambda item: -len(item[1]))
        lines.append("The highest mean AUC over placements: " + "; ".join(
            f"`{name}` under {len(teachers)} of {len(sim['teachers'])} teachers" for name, teachers in ranked) + ".")
    grid = sim["accuracy"]["accuracies"]
    if len(grid) >= 2:
        width = f"{min(grid):.0%} to {max(grid):.0%}"
        by_trend: dict[str, list[str]] = {}
        for name, f in found.items():
            by_trend.setdefault(f["spoken"]["trend"], []).append(name)

        def spoken(name: str) -> str:
            return f"`{name}` {_span(found[name]['spoken']['range'])}"

        if by_trend.get("rises"):
            text = (f"On the pairs the teacher spoke about, the feedback of {_names(by_trend['rises'])} gets more "
                    f"accurate as the teacher does ({width}: " + ", ".join(spoken(n) for n in by_trend["rises"]) + ")")
            if by_trend.get("flat"):
                text += (f", where that of {_names(by_trend['flat'])} stays flat (" +
                         ", ".join(spoken(n) for n in by_trend["flat"]) + ")")
            lines.append(text + ".")
        elif by_trend.get("flat"):
            lines.append(f"On the pairs the teacher spoke about, no filter's feedback follows the teacher's accuracy "
                         f"({width}); that of {_names(by_trend['flat'])} stays flat (" +
                         ", ".join(spoken(n) for n in by_trend["flat"]) + ").")
        others = [n for t in ("falls", "mixed") for n in by_trend.get(t, [])]
        if others:
            lines.append("Neither rising nor flat on the spoken pairs: " + ", ".join(
                f"`{n}` ({found[n]['spoken']['trend']}, {_span(found[n]['spoken']['range'])})" for n in others) + ".")
        adding = {n: f["added_share"] for n, f in found.items() if f["added_share"] and f["added_share"][1] > 0}
        if adding:
            most = [n for n, share in adding.items() if share[0] > 0.5]
            text = ("The feedback the filter adds on pairs the teacher never spoke about makes " + ", ".join(
                f"{_span(share)} of what `{n}`'s learner is told" for n, share in adding.items()))
            if most:
                text += f"; for {_names(most)} it is most of it, so a count over all outputs mostly measures the classifier"
            lines.append(text + ".")
    return lines + replay_verdict(report)


def replay_verdict(report: dict[str, Any]) -> list[str]:
    """The verdict's sentences on the replay, label dependence and teach sections, where they are
    present (keys as :mod:`pipeline.filter_bench.replay` and :mod:`pipeline.filter_bench.teach` write
    them): per ground truth, which filters' accuracy after filtering beats the best crowd baseline
    (the lower end of its 95 % CI above the baseline's accuracy); how often flipping every answer
    changes each filter's output; which filters' learners are told the newcomer's inverted answers
    (the told accuracy's paired difference below 0, CI included) and which are not."""
    lines = []
    for truth, section in (report.get("replay") or {}).get("ground_truths", {}).items():
        baselines = {m: b["accuracy"] for m, b in section["baselines"].items() if b.get("accuracy") is not None}
        filters = {n: f for n, f in section["filters"].items() if f["accuracy_after"] is not None}
        if not baselines or not filters:
            continue
        best = max(baselines, key=lambda m: baselines[m])
        beating = [n for n, f in filters.items()
                   if f["accuracy_after_ci95"][0] is not None and f["accuracy_after_ci95"][0] > baselines[best]]
        top = max(filters, key=lambda n: filters[n]["accuracy_after"])
        text = f"In the replay under the `{truth}` ground truth, the best crowd baseline is {best} ({baselines[best]:.1%}); "
        text += (f"{_names(beating)} beat{'s' if len(beating) == 1 else ''} it (95% CI above)" if beating else
                 f"no filter beats it (the best, `{top}`, reaches {filters[top]['accuracy_after']:.1%})")
        lines.append(text + ".")
    dependence = (report.get("label_dependence") or {}).get("replay", {})
    shares = {n: d["share"] for n, d in dependence.items() if d.get("share") is not None}
    if shares:
        lines.append("Flipping every answer changes the sign of what the learner is told in " + ", ".join(
            f"{share:.0%} of `{n}`'s outputs" for n, share in shares.items()) + " (replay).")
    teach = (report.get("teach") or {}).get("filters", {})
    told: list[str] = []
    ignored: list[str] = []
    for name, f in teach.items():
        difference = f["inverted_rounds"]["told_accuracy_difference"]
        high = difference["ci95"][1]
        (told if high is not None and high < 0 else ignored).append(name)
    if teach:
        text = "In live teaching, a newcomer's inverted answers "
        text += (f"reach the learner of {_names(told)} (what it is told gets less accurate)" if told else
                 "reach no filter's learner")
        if ignored:
            text += f", not that of {_names(ignored)}"
        lines.append(text + ".")
    return lines


# --- Markdown and files ---------------------------------------------------------------------


def _with_ci(item: dict[str, Any]) -> str:
    """``{"value", "ci95"}`` as ``70.1% [68.0%, 72.3%]``, or ``—`` where undefined."""
    if item["value"] is None:
        return "—"
    low, high = item["ci95"]
    return _pct(item["value"]) + ("" if low is None else f" [{_pct(low)}, {_pct(high)}]")


def _auc_ci(item: dict[str, Any]) -> str:
    return f"{_fmt(item['value'])} {_ci(item['ci95'])}" if item["ci95"][0] is not None else _fmt(item["value"])


def _against(against: dict[str, Any]) -> str:
    """A filter against a baseline in one cell: ``+ < 0.001`` (more, significant) ... ``− 0.412``."""
    sign = "+" if against["difference"] > 0 else "−" if against["difference"] < 0 else "="
    mark = "**" if significant(against["p"]) else ""
    return f"{mark}{sign} {_p(against['p'])}{mark}"


def markdown_context(report: dict[str, Any], figure_dir: str | None = "") -> dict[str, Any]:
    """What filters.md.j2 is fed: the report, plus lookups and the formatting functions it calls.

    ``figure_dir``: where the figures are, relative to the Markdown file ("" beside it); None where
    they are not reachable from it (the committed top-level copy of a run written elsewhere), and
    the report names the files instead of showing them."""
    sim = report["simulation"]
    overall = {(o["teacher"], o["learner"]): o["auc"] for o in sim["overall"]}

    def figure(name: str, alt: str) -> str:
        if figure_dir is None:
            return f"*Figure: `{name}`, written beside filters.json by the command.*"
        return f"![{alt}]({figure_dir + '/' if figure_dir else ''}{name})"

    return {**report, "sim": sim, "overall": overall, "figure": figure,
            "feedback_of": {(r["teacher"], r["filter"]): r for r in sim["feedback"]},
            "cells_of": {t["name"]: [c for c in sim["cells"] if c["teacher"] == t["name"]] for t in sim["teachers"]},
            "findings": findings(sim), "with_ci": _with_ci, "auc_ci": _auc_ci, "against": _against,
            "ci": _ci, "fmt": _fmt, "p": _p, "pct": _pct, "figures": figure_names(report)}


def render_markdown(report: dict[str, Any], figure_dir: str | None = "") -> str:
    """FILTERS.md from the report (deterministic text): ``pipeline/templates/filters.md.j2`` fed
    :func:`markdown_context`."""
    from pipeline.markdown import render_markdown as render

    return render(TEMPLATE, markdown_context(report, figure_dir)).rstrip() + "\n"


def figure_names(report: dict[str, Any]) -> list[str]:
    """The PNGs the report has: the accuracy figure if there is a grid, the AUC figures."""
    sim = report["simulation"]
    names = []
    if len(sim["accuracy"]["accuracies"]) >= 1:
        names += ["accuracy.png", "auc_by_accuracy.png"]
    names.append("auc_by_teacher.png")
    if "teach" in report:
        names.append("teach.png")
    if "reliability" in report:
        names += ["reliability_simulation.png", "reliability_replay.png"]
    return names


def figures(report: dict[str, Any]) -> dict[str, bytes]:
    """Every figure of :func:`figure_names`, file name -> PNG bytes, drawn from the report's numbers."""
    from pipeline.filter_bench import figures as draw

    painters = {"accuracy.png": draw.accuracy_png, "auc_by_accuracy.png": draw.auc_by_accuracy_png,
                "auc_by_teacher.png": draw.auc_by_teacher_png}
    drawn = {name: painters[name](report["simulation"]) for name in figure_names(report) if name in painters}
    if "teach" in report:  # pipeline.filter_bench.teach and .replay draw their own sections
        from pipeline.filter_bench.teach import teach_png

        drawn["teach.png"] = teach_png(report["teach"])
    if "reliability" in report:
        from pipeline.filter_bench.replay import reliability_pngs

        drawn.update(reliability_pngs(report["reliability"]))
    return {name: drawn[name] for name in figure_names(report)}


def write_report(report: dict[str, Any], out: str | Path, arrays: dict[str, np.ndarray] | None = None) -> list[Path]:
    """Write the figures, runs.npz (``arrays``, if given), FILTERS.md and, last, filters.json (its
    presence means the directory is complete). Returns the paths written."""
    from pipeline.outputs import json_bytes, npz_bytes, write_atomic

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, data in figures(report).items():
        write_atomic(out / name, data)
        written.append(out / name)
    if arrays is not None:
        write_atomic(out / RUNS, npz_bytes(arrays))
        written.append(out / RUNS)
    write_atomic(out / MARKDOWN, render_markdown(report).encode())
    write_atomic(out / JSON, json_bytes(report))
    return [*written, out / MARKDOWN, out / JSON]
