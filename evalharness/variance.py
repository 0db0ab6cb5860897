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
import pandas as pd

from evalharness.errors import EvalHarnessError
from evalharness.outputs import ensure_dir
from evalharness.record.reader import read_run
from evalharness.runner import RunConfig, check_usable, execute, prepare


@dataclass(frozen=True)
class VarianceRow:
    """Success rates of R repeats at one trials-per-episode count.

    std uses ddof=1 (sample standard deviation over repeats), with a chi-square interval
    (`std_interval`; with few repeats it is wide). Two references for it:
    binomial_std, sqrt(p (1 - p) / N) at the mean rate p with N trials per evaluation: the
    spread if every trial were a fresh draw from the pooled rate; and conditional_std,
    sqrt(sum_i T p_i (1 - p_i)) / N over the scenes' own rates p_i (T trials of scene i per
    evaluation), the spread expected from independent trials *on these fixed scenes*. It is
    below the binomial one whenever scenes differ, so "below binomial" alone shows nothing.
    scene_counts: (successes, trials) per scene over all repeats, which estimate p_i
    (unbiased: p(1 - p) m / (m - 1) for m trials of the scene)."""

    trials_per_episode: int
    n_trials: int
    rates: tuple[float, ...]
    scene_counts: tuple[tuple[int, int], ...] = ()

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

    @property
    def conditional_std(self) -> float:
        if not self.scene_counts:
            return float("nan")
        per_eval = self.n_trials / len(self.scene_counts)  # T trials of each scene
        total = 0.0
        for k, m in self.scene_counts:
            p = k / m
            total += per_eval * p * (1 - p) * (m / (m - 1) if m > 1 else 1.0)
        return math.sqrt(total) / self.n_trials

    def std_interval(self, confidence: float = 0.95) -> tuple[float, float]:
        """Chi-square interval for the standard deviation over repeats (normal rates); its upper
        end capped at 0.5, the largest standard deviation a rate in [0, 1] can have (with 2
        repeats the chi-square bound is 32 times the observed std). (nan, nan) when the spread
        cannot be estimated: fewer than 2 repeats, or every repeat gave the same rate (a
        sample std of 0 says nothing of the spread's size; see `std_estimable`)."""
        from scipy import stats

        r = len(self.rates)
        if not self.std_estimable:
            return float("nan"), float("nan")
        s, q = self.std, (1 - confidence) / 2
        return (
            s * math.sqrt((r - 1) / stats.chi2.ppf(1 - q, r - 1)),
            min(0.5, s * math.sqrt((r - 1) / stats.chi2.ppf(q, r - 1))),
        )

    @property
    def std_estimable(self) -> bool:
        """Whether the repeats can bound their spread: at least 2, not all equal."""
        return len(self.rates) >= 2 and len(set(self.rates)) > 1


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
    if fixed_noise and base.policy.startswith("openpi:"):
        raise EvalHarnessError(
            "--fixed-noise repeats the noise a policy draws from the trial's seed; an openpi"
            " server draws its own (noise not controlled), so its repeats would still differ"
        )
    ensure_dir(out_dir)
    rows = []
    for n in trials_per_episode:
        scenario = base.scenario.narrow(trials=n)
        rates = []
        frames = []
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
            check_usable(run.records, out, max_error_rate=base.max_error_rate)
            rates.append(float(run.trials["success"].mean()))
            frames.append(run.trials)
        scenes = pd.concat(frames).groupby(["task", "episode"], sort=True)["success"]
        counts = tuple((int(k), int(m)) for k, m in zip(scenes.sum(), scenes.size(), strict=True))
        rows.append(VarianceRow(n, scenario.n_trials, tuple(rates), counts))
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
                "conditional_std": r.conditional_std,
                # null when the spread cannot be estimated (see VarianceRow.std_interval)
                "std_ci95": list(r.std_interval()) if r.std_estimable else None,
            }
            for r in rows
        ],
    }
