"""The dashboard at a glance: recruitment, statuses that cannot be misread, counterbalancing,
quality flags, agreement and response-time distributions.

Every quality figure is pipeline.quality's, computed over the arrays that
app.services.crowd_quality.CrowdQuality keeps (the same inputs the exports read from their
rows), so the dashboard, the downloads and ``replay`` cannot disagree; the status counts come
from app.services.dashboard's SQL counts. Only one page of the quality table is listed.
:func:`crowd_figures` is everything that costs O(crowd): a pure function of copied arrays, so that
a large crowd's can run in the dashboard's worker process (app.services.crowd_quality.FiguresWorker).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from datetime import datetime, UTC

import numpy as np

from app.services.crowd_quality import UNANSWERED, report_of
from app.services.study import RunningStudy
from pipeline.quality import FLAG_MEANINGS, FLAGS, ROLE_CODES, QualityReport, participant_columns
from pipeline.study import QualityRules

#: the dashboard's status lines, in order, each with what it counts; "finished" includes
#: "handed back", so "completed 0, submitted 2" can no longer read as "no one finished"
STATUS_MEANINGS: dict[str, str] = {
    "started": "gave consent and started a session (everyone below is counted here too)",
    "finished": "labelled every clip and got a completion code (includes those handed back)",
    "handed_back": "finished and handed back to their platform (MTurk submit or redirect)",
    "screened_out": "gave the last wrong answer to the comprehension check and were sent back politely",
    "in_progress": "started, not finished, active within the abandon time",
    "abandoned": "started, not finished, idle for longer than the abandon time",
    "previewed": "MTurk preview views since this server started (a preview writes nothing)",
}
#: response-time histogram edges in ms: log-spaced, so 100 ms and 10 s are both readable
RT_EDGES_MS = (0, 100, 150, 200, 300, 500, 750, 1000, 1500, 2000, 3000, 5000, 10000, math.inf)
#: participants per page of the quality table (flagged ones first; every count covers everyone)
QUALITY_PAGE_ROWS = 50


def study_overview(rs: RunningStudy, summary: dict, agreement: dict) -> dict:
    """The quality half of the dashboard from a :func:`crowd_summary` and the agreement, except the
    flag table's page (:func:`quality_page`)."""
    return {
        "target": rs.study.target_participants,
        "orders": _orders(rs, summary["order_counts"]),
        "flag_counts": summary["flag_counts"],
        "excluded": summary["excluded"],
        "flag_meanings": FLAG_MEANINGS,
        "exclude_rules": rs.study.checks.quality.exclude,
        "agreement": agreement["agreement"],
        "agreement_computed_at": agreement["computed_at"],
        "agreement_current": agreement["current"],
        "response_times": summary["response_times"],
        "median_times": summary["median_times"],
    }


def crowd_figures(inputs: dict, rules: QualityRules) -> tuple[QualityReport, dict, dict]:
    """(report, :func:`crowd_summary`, the flag table's first page) of
    :meth:`CrowdQuality.quality_inputs`: every figure of the dashboard that costs O(crowd), in one
    call that runs here for a small crowd and in the dashboard's worker process for a large one."""
    report = report_of(inputs, rules)
    return report, crowd_summary(inputs, report, rules), quality_page(inputs["ids"], report)


def crowd_summary(inputs: dict, report: QualityReport, rules: QualityRules) -> dict:
    """Flag and exclusion counts, participants per viewing order (``(n_orders,)``) and the two
    response-time histograms of the crowd of :meth:`CrowdQuality.quality_inputs`."""
    order = inputs["order"]
    timed = inputs["action_role"] != ROLE_CODES["practice"]
    labels, ms = inputs["labels"][:, timed], inputs["response_ms"][:, timed]
    # whole ms, as participants.csv gives them (round half to even, as Python's round)
    medians = np.round(report.median_response_ms[np.isfinite(report.median_response_ms)])
    return {
        "order_counts": np.bincount(order[order >= 0], minlength=inputs["n_orders"]),
        "flag_counts": {name: int(report.flags[name].sum()) for name in FLAGS},
        "excluded": int(report.excluded.sum()),
        "response_times": _histogram(ms[labels != UNANSWERED].astype(float), rules.speeding_floor_ms),
        "median_times": _histogram(medians, rules.speeding_median_ms),
    }


def quality_page(ids: np.ndarray, report: QualityReport, *, flag: str | None = None, page: int = 1) -> dict:
    """One page of the flag table of the crowd whose participant ids are ``ids`` (``(n,)``, the
    report's rows).

    ``flag``: list only participants with this flag raised (a FLAGS name, "excluded" or "any"; None:
    everyone), excluded ones first, then flagged ones, newest first within each, QUALITY_PAGE_ROWS
    to a ``page`` (1-based). ``page_columns``: the page's participant ids, in order, to their
    quality columns, for export_participant_rows.
    """
    raised = np.zeros(len(ids), dtype=bool)
    for name in FLAGS:
        raised |= report.flags[name]
    match = {None: np.ones(len(ids), dtype=bool), "any": raised, "excluded": report.excluded}.get(flag)
    if match is None:
        assert flag is not None  # None is the table's own key
        match = report.flags[flag]
    rank = report.excluded.astype(np.int64) + raised  # 2 excluded, 1 flagged, 0 neither
    candidates = np.flatnonzero(match)
    ordered = candidates[np.lexsort((-ids[candidates], -rank[candidates]))]
    pages = max(1, math.ceil(len(ordered) / QUALITY_PAGE_ROWS))
    page = min(max(1, page), pages)
    shown = ordered[(page - 1) * QUALITY_PAGE_ROWS: page * QUALITY_PAGE_ROWS]
    columns = participant_columns(report, shown.tolist())
    return {"flag_filter": flag, "n_matching": len(ordered), "page": page, "pages": pages,
            "page_size": QUALITY_PAGE_ROWS, "page_columns": {int(ids[i]): c for i, c in zip(shown.tolist(), columns)}}


def status_lines(rs: RunningStudy, counts: Counter) -> tuple[list[dict], int, float | None, float | None]:
    """(STATUS_MEANINGS lines, participants started, completion rate %, share of the target %) from
    ``counts``: (status, 1 if screened out else 0) -> participants, "abandoned" counted apart."""
    status: Counter[str] = Counter()
    for (name, _), n in counts.items():
        status[name] += n
    screened = sum(n for (_, s), n in counts.items() if s)
    handed_back = counts[("submitted", 0)]
    started = sum(status.values())
    finished = status["completed"] + handed_back
    lines = {"started": started, "finished": finished, "handed_back": handed_back, "screened_out": screened,
             "in_progress": status["started"], "abandoned": status["abandoned"], "previewed": rs.preview_views}
    target = rs.study.target_participants
    return ([{"key": k, "n": lines[k], "meaning": STATUS_MEANINGS[k]} for k in STATUS_MEANINGS], started,
            _share(finished, started), _share(finished, target) if target else None)


def filter_names() -> tuple[str, ...]:
    """The values the dashboard's flag filter accepts."""
    return ("any", "excluded", *FLAGS)


def human_duration(seconds: float | None) -> str:
    """"850 ms", "12.4 s", "3 min 5 s", "2 h 4 min"; "–" for None."""
    if seconds is None or seconds == "" or (isinstance(seconds, float) and math.isnan(seconds)):
        return "–"
    seconds = float(seconds)
    if seconds < 1:
        return f"{seconds * 1000:.0f} ms"
    if seconds < 60:
        return f"{seconds:.1f} s"
    if seconds < 3600:
        return f"{int(seconds // 60)} min {int(seconds % 60)} s"
    return f"{int(seconds // 3600)} h {int(seconds % 3600 // 60)} min"


def human_time(iso: str | None, now: datetime | None = None) -> str:
    """An export timestamp ("2026-12-15T14:40:39Z") as "15 Dec 14:40 UTC (3 min ago)"; "–" if empty."""
    if not iso:
        return "–"
    t = datetime.fromisoformat(iso.replace("Z", "+00:00"))
    now = now or datetime.now(UTC)
    ago = max(0.0, (now - t).total_seconds())
    if ago < 60:
        when = "just now"
    elif ago < 3600:
        when = f"{int(ago // 60)} min ago"
    elif ago < 86400:
        when = f"{int(ago // 3600)} h ago"
    else:
        when = f"{int(ago // 86400)} d ago"
    return f"{t.strftime('%d %b %H:%M')} UTC ({when})"


def _orders(rs: RunningStudy, counts: np.ndarray) -> list[dict]:
    """Participants per viewing order of the study (every order listed, even with 0)."""
    names = [path.name for path in rs.study.paths]
    return [{"order": "-".join(map(str, order)), "clips": [names[c] for c in order], "n": int(n)}
            for order, n in zip(rs.clip_orders, counts.tolist())]


def _histogram(values: Sequence[float] | np.ndarray, threshold: float) -> dict:
    """Bars of ``values`` (ms) over RT_EDGES_MS, heights as shares of the tallest (for an SVG)."""
    counts, _ = np.histogram(np.asarray(values, dtype=float), bins=np.array(RT_EDGES_MS, dtype=float))
    top = max(int(counts.max()) if len(counts) else 0, 1)
    bars = []
    for lo, hi, n in zip(RT_EDGES_MS, RT_EDGES_MS[1:], counts.tolist()):
        label = f"{human_duration(lo / 1000)}+" if math.isinf(hi) else f"{human_duration(lo / 1000)}–{human_duration(hi / 1000)}"
        bars.append({"label": label, "n": n, "height": n / top, "below": hi <= threshold})
    values = np.asarray(values, dtype=float)
    return {"bars": bars, "n": int(len(values)), "threshold_ms": threshold,
            "median_ms": float(np.median(values)) if len(values) else None,
            "below": int((values < threshold).sum())}


def _share(k: int, n: int | None) -> float | None:
    return round(100 * k / n, 1) if n else None
