"""Does a recorded per-trial metric go with success? (`evalharness correlate`)

The unit is the episode (a scene) by default, as in the study's Fig. 7a (a geometric model's
depth error against success, 40 episodes): the metric is averaged over the episode's trials and
set against the episode's success rate. `by="trial"` uses each trial (success 0/1). Episodes of
different run files are different units (each run may be another policy or setting).

Spearman's rho and Kendall's tau-b with their two-sided p values (scipy: the t approximation
for rho, the exact or normal null of tau-b as scipy chooses), and 95 % (or `confidence`)
intervals by the Fisher z transform with the standard errors of Bonett & Wright (2000):
sqrt((1 + rho^2 / 2) / (n - 3)) for Spearman, and for Kendall a leave-one-out jackknife of
the Fisher z of tau-b (Fieller, Hartley & Pearson's sqrt(0.437 / (n - 4)) assumes no ties, and
the success rates of episodes of a few trials are heavily tied). Trials without the metric (an
error, or a policy that does not report it) are left out and counted.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from evalharness.errors import EvalHarnessError
from evalharness.record.reader import Run


@dataclass(frozen=True)
class Coefficient:
    name: str  # "spearman" or "kendall"
    value: float
    p_value: float
    low: float
    high: float
    interval: str  # how the interval was computed


@dataclass(frozen=True)
class Correlation:
    metric: str
    by: str
    table: pd.DataFrame  # one row per unit: run, task, episode, [trial], metric, success, trials
    coefficients: tuple[Coefficient, ...]
    left_out: int  # trials without the metric
    confidence: float


def unit_table(runs: Sequence[Run], metric: str, by: str = "episode") -> tuple[pd.DataFrame, int]:
    """The units (episodes or trials) with the metric's mean and the success rate; and the
    number of trials left out for want of the metric."""
    if by not in ("episode", "trial"):
        raise EvalHarnessError(f"--by must be episode or trial, got {by!r}")
    column = f"metric.{metric}"
    frames = []
    for index, run in enumerate(runs):
        trials = run.trials
        if column not in trials.columns:
            known = sorted(
                c.removeprefix("metric.") for c in trials.columns if c.startswith("metric.")
            )
            raise EvalHarnessError(
                f"{run.path}: no metric {metric!r} recorded"
                f" (its metrics: {', '.join(known) or 'none'})"
            )
        frame = trials[["task", "episode", "trial", "success", column]].copy()
        frame.insert(0, "run", run.label or str(index))
        frames.append(frame)
    data = pd.concat(frames, ignore_index=True)
    missing = data[column].isna()
    left_out = int(missing.sum())
    data = data[~missing]
    data["success"] = data["success"].astype(float)
    if by == "trial":
        table = data.rename(columns={column: metric}).assign(trials=1)
        return table.reset_index(drop=True), left_out
    grouped = data.groupby(["run", "task", "episode"], sort=False)
    table = grouped.agg(
        metric=(column, "mean"), success=("success", "mean"), trials=("success", "size")
    ).reset_index()
    return table.rename(columns={"metric": metric}), left_out


def _fisher_interval(r: float, se: float, confidence: float) -> tuple[float, float]:
    from scipy import stats

    if not math.isfinite(r) or not math.isfinite(se):
        return float("nan"), float("nan")
    z = math.atanh(min(max(r, -0.999999), 0.999999))
    q = float(stats.norm.ppf(0.5 + confidence / 2))
    return math.tanh(z - q * se), math.tanh(z + q * se)


def correlate(
    runs: Sequence[Run], metric: str, by: str = "episode", confidence: float = 0.95
) -> Correlation:
    if not 0 < confidence < 1:
        raise EvalHarnessError(f"--confidence must be in (0, 1), got {confidence}")
    table, left_out = unit_table(runs, metric, by)
    n = len(table)
    if n < 5:
        raise EvalHarnessError(
            f"{n} {by}s with the metric {metric!r}: a correlation needs at least 5"
        )
    x, y = table[metric].to_numpy(float), table["success"].to_numpy(float)
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        constant = metric if np.ptp(x) == 0 else "success"
        raise EvalHarnessError(f"{constant} is the same in every {by}: no correlation to test")
    return Correlation(metric, by, table, coefficients(x, y, confidence), left_out, confidence)


def _jackknife_kendall(
    x: np.ndarray, y: np.ndarray, tau: float, confidence: float
) -> tuple[float, float]:
    """Kendall's tau-b interval: the Fisher z of tau-b with a leave-one-out jackknife standard
    error. Fieller's sqrt(0.437 / (n - 4)) assumes no ties; the success rates of episodes of a
    few trials are heavily tied (64-89 % of the pairs with 5 trials an episode) and it then
    covered 0.90-0.94 at 0.95; the jackknife adapts to the ties (0.945-0.957 measured in the
    tests' settings)."""
    from scipy import stats

    n = len(x)
    keep = ~np.eye(n, dtype=bool)
    zs = np.array(
        [math.atanh(_inside(float(stats.kendalltau(x[m], y[m]).statistic))) for m in keep]
    )
    se = math.sqrt((n - 1) / n * float(np.sum((zs - zs.mean()) ** 2)))
    return _fisher_interval(tau, se, confidence)


def _inside(r: float) -> float:
    """r kept off +-1 (and nan, a leave-one-out sample without a tie-free pair, as 0)."""
    return 0.0 if r != r else max(-1 + 1e-12, min(1 - 1e-12, r))


def coefficients(
    x: np.ndarray, y: np.ndarray, confidence: float = 0.95
) -> tuple[Coefficient, Coefficient]:
    """Spearman's rho and Kendall's tau-b of x and y (shape (n,), n >= 5) with their p values
    and Fisher z intervals (see the module doc)."""
    from scipy import stats

    n = len(x)
    rho, p_rho = stats.spearmanr(x, y)
    tau, p_tau = stats.kendalltau(x, y)
    se_rho = math.sqrt((1 + rho**2 / 2) / (n - 3))
    return (
        Coefficient(
            "spearman",
            float(rho),
            float(p_rho),
            *_fisher_interval(float(rho), se_rho, confidence),
            "Fisher z, Bonett-Wright SE sqrt((1 + rho^2/2)/(n - 3))",
        ),
        Coefficient(
            "kendall",
            float(tau),
            float(p_tau),
            *_jackknife_kendall(x, y, float(tau), confidence),
            "Fisher z, jackknife SE",
        ),
    )
