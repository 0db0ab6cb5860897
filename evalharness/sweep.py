"""The checkpoint scanner: evaluate listed epochs, pick the best, confirm it on held-out seeds.

Picking the best of K noisy estimates overstates it (winner's curse, PROTOCOL.md section 2).
The sweep therefore names the best checkpoint and re-evaluates it on a fresh master seed: the
confirmation run is the number to quote and the run file to compare.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from evalharness.analysis.summary import (
    POOLED,
    TASK_MEAN,
    TaskSummary,
    frame_outcomes,
    summarize,
)
from evalharness.errors import EvalHarnessError
from evalharness.outputs import ensure_dir
from evalharness.record.reader import read_run
from evalharness.runner import RunConfig, check_usable, execute, prepare
from evalharness.scenarios import Scenario


@dataclass(frozen=True)
class SweepPoint:
    epoch: int
    checkpoint: str
    run_file: Path
    rows: tuple[TaskSummary, ...]  # per task, the pooled row, then the task mean if it differs

    def rate(self, task: str = POOLED) -> float:
        return next(r.rate for r in self.rows if r.task == task)

    @property
    def pooled(self) -> TaskSummary:
        """The row that selects the best checkpoint: the pooled rate over all trials."""
        return next(r for r in self.rows if r.task == POOLED)


@dataclass(frozen=True)
class SweepResult:
    points: tuple[SweepPoint, ...]
    best_epoch: int
    best_per_task: dict[str, int]
    confirmation: SweepPoint
    confirm_seed: int


def select_best(rates: Sequence[float]) -> int:
    """Index of the highest rate (ties: the earliest). rates: shape (K,)."""
    values = np.asarray(rates, dtype=float)
    return int(np.flatnonzero(values == values.max())[0])


def checkpoint_paths(template: str, epochs: Sequence[int]) -> dict[int, str]:
    """Expand the template ({epoch}, or with a format: {epoch:06d} as lerobot-train names its
    checkpoint directories) for every epoch; refuse if any file is missing."""
    import re

    if not re.search(r"\{epoch(:[^{}]*)?\}", template):
        raise EvalHarnessError(f"--checkpoints must contain {{epoch}}, got {template!r}")
    try:
        paths = {e: template.format(epoch=e) for e in epochs}
    except (ValueError, KeyError, IndexError) as exc:
        raise EvalHarnessError(f"--checkpoints {template!r}: {exc}") from None
    missing = [p for p in paths.values() if not Path(p).exists()]
    if missing:
        raise EvalHarnessError(f"{len(missing)} checkpoint(s) missing: {', '.join(missing)}")
    return paths


def _evaluate(
    base: RunConfig, checkpoint: str, scenario: Scenario, out: Path, on_run: Callable[[str], None]
) -> tuple[TaskSummary, ...]:
    cfg = replace(base, checkpoint=checkpoint, scenario=scenario, out=out, resume=not base.force)
    prepared = prepare(cfg)
    on_run(f"{out}: {len(prepared.trials)} of {prepared.planned} trials to run")
    execute(prepared)
    run = read_run(out)
    check_usable(run.records, out, max_error_rate=base.max_error_rate)
    return tuple(summarize(frame_outcomes(run.trials), scenario.task_names))


def run_sweep(
    base: RunConfig,
    template: str,
    epochs: Sequence[int],
    out_dir: Path,
    confirm_seed: int | None = None,
    on_run: Callable[[str], None] = lambda line: None,
) -> SweepResult:
    """Evaluate every epoch (one run file each, resumed if present), then confirm the best on a
    held-out master seed (default: the scenario's seed + 1000)."""
    paths = checkpoint_paths(template, epochs)
    sc = base.scenario
    seed = sc.seed + 1000 if confirm_seed is None else confirm_seed
    if seed == sc.seed:
        raise EvalHarnessError("--confirm-seed must differ from the sweep's seed (held-out trials)")
    ensure_dir(out_dir)
    points = []
    for epoch, path in paths.items():
        rows = _evaluate(base, path, sc, out_dir / f"epoch_{epoch}.mcap", on_run)
        points.append(SweepPoint(epoch, path, out_dir / f"epoch_{epoch}.mcap", rows))
    best = points[select_best([p.rate() for p in points])]
    per_task = {t: points[select_best([p.rate(t) for p in points])].epoch for t in sc.task_names}
    confirm_sc = sc.narrow(seed=seed)
    confirm_file = out_dir / f"confirm_epoch_{best.epoch}_seed{seed}.mcap"
    rows = _evaluate(base, best.checkpoint, confirm_sc, confirm_file, on_run)
    return SweepResult(
        tuple(points),
        best.epoch,
        per_task,
        SweepPoint(best.epoch, best.checkpoint, confirm_file, rows),
        seed,
    )


def sweep_json(result: SweepResult) -> dict[str, Any]:
    def rows(point: SweepPoint) -> dict[str, Any]:
        return {
            r.task: (
                {"rate": r.rate, "tasks": r.trials}
                if r.task == TASK_MEAN
                else {
                    "successes": r.successes,
                    "trials": r.trials,
                    "rate": r.rate,
                    "ci": [r.low, r.high],
                    "errors": r.errors,
                    "timeouts": r.timeouts,
                }
            )
            for r in point.rows
        }

    return {
        "epochs": [
            {
                "epoch": p.epoch,
                "checkpoint": p.checkpoint,
                "run_file": str(p.run_file),
                "tasks": rows(p),
            }
            for p in result.points
        ],
        "best_epoch": result.best_epoch,
        "selected_by": "pooled success rate over all trials (ties: the earliest epoch)",
        "best_per_task": result.best_per_task,
        "sweep_estimate": next(p for p in result.points if p.epoch == result.best_epoch).rate(),
        "confirmation": {
            "seed": result.confirm_seed,
            "run_file": str(result.confirmation.run_file),
            "estimate": result.confirmation.rate(),
            "tasks": rows(result.confirmation),
        },
    }
