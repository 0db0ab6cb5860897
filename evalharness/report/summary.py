"""The per-task result table of one run."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import pandas as pd

from evalharness.report.tables import pct, render
from evalharness.stats.intervals import wilson


@dataclass(frozen=True)
class TaskSummary:
    task: str
    trials: int
    successes: int
    errors: int
    timeouts: int
    rate: float
    low: float
    high: float


def summarize(trials: pd.DataFrame, task_order: Sequence[str] = ()) -> list[TaskSummary]:
    """One row per task (in `task_order`, then any others) and a final pooled 'Average' row.
    Errors and timeouts count as failures and are reported."""
    tasks = list(dict.fromkeys([*task_order, *sorted(set(trials["task"]))])) if len(trials) else []
    rows = []
    groups = [(t, trials[trials["task"] == t]) for t in tasks]
    for name, frame in [*groups, ("Average", trials)]:
        if len(frame) == 0 and name != "Average":
            continue
        n, k = len(frame), int(frame["success"].sum()) if len(frame) else 0
        ci = wilson(k, n)
        status = frame["status"] if len(frame) else pd.Series(dtype=str)
        rows.append(
            TaskSummary(
                name,
                n,
                k,
                int((status == "error").sum()),
                int((status == "timeout").sum()),
                ci.estimate,
                ci.low,
                ci.high,
            )
        )
    return rows


def render_summary(rows: Sequence[TaskSummary]) -> str:
    headers = ["task", "success", "rate %", "95% CI (Wilson)", "errors", "timeouts"]
    body = [
        [
            r.task,
            f"{r.successes}/{r.trials}",
            pct(r.rate),
            f"[{pct(r.low)}, {pct(r.high)}]",
            r.errors,
            r.timeouts,
        ]
        for r in rows
    ]
    return render(headers, body)
