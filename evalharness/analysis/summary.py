"""The per-task outcome summary of one run: rates with Wilson intervals (rendered by
`evalharness.report.summary`)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from evalharness.stats.intervals import wilson

if TYPE_CHECKING:
    import pandas as pd


POOLED = "pooled"  # every trial of the run in one proportion
TASK_MEAN = "task mean"  # the unweighted mean of the per-task rates


@dataclass(frozen=True)
class TaskSummary:
    """One row of a run's table: a task, the pooled row (all trials), or the task mean (the mean
    of the per-task rates; it differs from the pooled rate when tasks have unequal trial counts,
    and has no interval here: successes and trials then count tasks)."""

    task: str
    trials: int
    successes: int
    errors: int
    timeouts: int
    rate: float
    low: float
    high: float


def summarize(
    outcomes: Iterable[tuple[str, str, bool]], task_order: Sequence[str] = ()
) -> list[TaskSummary]:
    """Per-task rows (in `task_order`, then any others), the pooled row over all trials and,
    when tasks have unequal trial counts (then the two averages differ), the task-mean row,
    from (task, status, success) triples. Errors and timeouts count as failures and are reported."""
    by_task: dict[str, list[tuple[str, bool]]] = {}
    for task, status, success in outcomes:
        by_task.setdefault(task, []).append((status, bool(success)))
    order = [t for t in dict.fromkeys([*task_order, *sorted(by_task)]) if t in by_task]
    everything = [o for t in order for o in by_task[t]]
    rows = []
    for name, group in [*((t, by_task[t]) for t in order), (POOLED, everything)]:
        k = sum(success for _, success in group)
        ci = wilson(k, len(group))
        statuses = [status for status, _ in group]
        rows.append(
            TaskSummary(
                name,
                len(group),
                k,
                statuses.count("error"),
                statuses.count("timeout"),
                ci.estimate,
                ci.low,
                ci.high,
            )
        )
    task_rows = rows[:-1]
    if len({r.trials for r in task_rows}) > 1:  # unequal weights: the two averages differ
        mean = sum(r.rate for r in task_rows) / len(task_rows)
        errors = sum(r.errors for r in task_rows)
        timeouts = sum(r.timeouts for r in task_rows)
        nan = float("nan")
        rows.append(TaskSummary(TASK_MEAN, len(task_rows), -1, errors, timeouts, mean, nan, nan))
    return rows


def frame_outcomes(trials: pd.DataFrame) -> list[tuple[str, str, bool]]:
    """(task, status, success) triples of a run's trial table."""
    if len(trials) == 0:
        return []
    return list(zip(trials["task"], trials["status"], trials["success"], strict=True))
