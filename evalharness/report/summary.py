"""The per-task result table of one run (the summary is `evalharness.analysis.summary`)."""

from __future__ import annotations

from collections.abc import Sequence

from evalharness.analysis.summary import TASK_MEAN, TaskSummary
from evalharness.report.tables import pct, render


def render_summary(rows: Sequence[TaskSummary]) -> str:
    headers = ["task", "success", "rate %", "95% CI (Wilson)", "errors", "timeouts"]
    body = [
        [
            r.task,
            f"{r.successes}/{r.trials}" if r.task != TASK_MEAN else f"{r.trials} tasks",
            pct(r.rate),
            f"[{pct(r.low)}, {pct(r.high)}]" if r.task != TASK_MEAN else "-",
            r.errors,
            r.timeouts,
        ]
        for r in rows
    ]
    table = render(headers, body)
    pooled = next((r for r in rows if r.task == "pooled"), None)
    failed = (pooled.errors + pooled.timeouts) if pooled is not None else 0
    if pooled is None or not failed:
        return table
    return (
        f"{table}\n{failed} of the {pooled.trials} trials ended in error or timeout: counted as"
        " failures above (`compare --errors exclude` leaves their pairs out)"
    )
