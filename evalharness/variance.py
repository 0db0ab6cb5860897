"""Variance studies: the same scenes, the noise stream varied per repeat (PROTOCOL.md section 4,
the study's appendix "Taming the randomness").

Repeat r of an evaluation uses noise seeds derived with ``repeat = r`` (see seeding.py): scenes
(scene seeds) are identical across repeats, only the policy's noise differs. With
``fixed_noise`` every repeat uses repeat index 0, so repeats are identical trial for trial.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from evalharness.errors import EvalHarnessError
from evalharness.outputs import ensure_dir
from evalharness.record.reader import read_run
from evalharness.runner import RunConfig, check_usable, execute, prepare


@dataclass(frozen=True)
class VarianceRow:
    """Success rates of R repeats at one trials-per-episode count.

    std uses ddof=1 (sample standard deviation over repeats); binomial_std is
    sqrt(p (1 - p) / N) at the mean rate p with N trials per evaluation, the spread expected if
    trials were independent."""

    trials_per_episode: int
    n_trials: int
    rates: tuple[float, ...]

    @property
    def mean(self) -> float:
        return float(np.mean(self.rates))

    @property
    def std(self) -> float:
        return float(np.std(self.rates, ddof=1)) if len(self.rates) > 1 else float("nan")

    @property
    def binomial_std(self) -> float:
        p = self.mean
        return math.sqrt(p * (1 - p) / self.n_trials)


def run_file(out_dir: Path, trials_per_episode: int, repeat: int) -> Path:
    """The run file of one (trials per episode, repeat) evaluation of a variance study."""
    return out_dir / f"tpe{trials_per_episode}_repeat{repeat}.mcap"


def run_variance(
    base: RunConfig,
    trials_per_episode: Sequence[int],
    repeats: int,
    out_dir: Path,
    fixed_noise: bool = False,
    on_run: Callable[[str], None] = lambda line: None,
) -> list[VarianceRow]:
    """One run file per (trials per episode, repeat), resumed if present."""
    if repeats < 2:
        raise EvalHarnessError(f"--repeats must be >= 2 to estimate a spread, got {repeats}")
    ensure_dir(out_dir)
    rows = []
    for n in trials_per_episode:
        scenario = base.scenario.narrow(trials=n)
        rates = []
        for r in range(repeats):
            out = run_file(out_dir, n, r)
            cfg = replace(
                base,
                scenario=scenario,
                out=out,
                resume=not base.force,
                repeat=0 if fixed_noise else r,
            )
            prepared = prepare(cfg)
            on_run(f"{out}: {len(prepared.trials)} of {prepared.planned} trials to run")
            execute(prepared)
            run = read_run(out)
            check_usable(run.records, out)
            rates.append(float(run.trials["success"].mean()))
        rows.append(VarianceRow(n, scenario.n_trials, tuple(rates)))
    return rows


def variance_json(rows: Sequence[VarianceRow], fixed_noise: bool) -> dict[str, Any]:
    return {
        "ddof": 1,
        "fixed_noise": fixed_noise,
        "rows": [
            {
                "trials_per_episode": r.trials_per_episode,
                "trials": r.n_trials,
                "rates": list(r.rates),
                "mean": r.mean,
                "std": r.std,
                "min": min(r.rates),
                "max": max(r.rates),
                "binomial_std": r.binomial_std,
            }
            for r in rows
        ],
    }
