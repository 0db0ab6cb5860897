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
    return render(headers, body)
