"""Group-sequential design: K planned looks, Lan-DeMets O'Brien-Fleming alpha spending.

Valid at its looks only (it is not anytime-valid): the run looks after exactly
``looks(K, N)`` trial pairs, equally spaced up to the budget N, and nowhere else. At look k,
with b baseline wins and c candidate wins among the discordant pairs so far, the standardized
paired statistic is McNemar's score ``Z_k = (b - c) / sqrt(b + c)`` (0 without discordant
pairs). Under H0 and the normal approximation (Z_1, ..., Z_K) is the canonical joint
distribution of a Brownian motion observed at information fractions t_k = k / K, and the
boundaries c_k spend

    a(t) = 2 - 2 Phi(z_{a/2} / sqrt(t))       (Lan & DeMets 1983, O'Brien-Fleming type)

cumulatively, per side: P(cross at look k, not before) = a(t_k) - a(t_{k-1}). One-sided ("the
baseline better", the gate's default question): a = alpha, reject at Z_k >= c_k, no futility
bound. Two-sided: a = alpha / 2 on each side (the convention of the published tables, e.g.
3.7103, 2.5114, 1.9930 for K = 3 at alpha 0.05), reject at |Z_k| >= c_k. The crossing
probabilities are computed by recursive numerical integration of the sub-density of the score
W(t_k) = Z_k sqrt(t_k) over the continuation region (Armitage, McPherson & Rowe 1969;
Jennison & Turnbull 2000, ch. 19), on a uniform grid with Simpson weights; each c_k by root
finding.

The information fraction is planned (k / K of the pairs), not observed (the discordant pairs so
far over their expected total); with a stable discordance the two agree, and the seeded
simulations in the tests measure the level on binomial data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from scipy import optimize, stats

GRID = 2001  # points of the integration grid (odd, for Simpson's rule)


def spending(t: np.ndarray, alpha: float) -> np.ndarray:
    """The Lan-DeMets O'Brien-Fleming cumulative alpha spent by information fraction t, for a
    one-sided level alpha."""
    return 2 * stats.norm.sf(stats.norm.isf(alpha / 2) / np.sqrt(t))


def _simpson(lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
    x = np.linspace(lo, hi, GRID)
    w = np.ones(GRID)
    w[1:-1:2], w[2:-1:2] = 4, 2
    return x, w * (hi - lo) / (GRID - 1) / 3


def _exit(c: float, t: float, density: np.ndarray, x: np.ndarray, sd: float, tails: int) -> float:
    """P(cross c at the look of information t, not before): the weighted sub-density of the
    score at the previous look (`density` at `x`), moved by an increment of sd `sd`."""
    b = c * math.sqrt(t)
    up = float(density @ stats.norm.sf((b - x) / sd))
    return up + (float(density @ stats.norm.cdf((-b - x) / sd)) if tails == 2 else 0.0)


def _excess(c: float, target: float, *args: Any) -> float:
    return _exit(c, *args) - target


def _region(c: float, t: float, tails: int) -> tuple[np.ndarray, np.ndarray]:
    """The grid and Simpson weights of the continuation region of the score at a look."""
    hi = c * math.sqrt(t)
    return _simpson(-hi if tails == 2 else -10 * math.sqrt(t) - 10, hi)


@lru_cache(maxsize=64)
def obf_bounds(
    looks: int, alpha: float = 0.05, alternative: str = "two-sided"
) -> tuple[float, ...]:
    """The K boundaries c_k on the Z scale for K equally spaced looks (see the module doc)."""
    if looks < 1:
        raise ValueError(f"need at least one look, got {looks}")
    if alternative not in ("two-sided", "one-sided"):
        raise ValueError(f"alternative must be 'two-sided' or 'one-sided', got {alternative!r}")
    tails = 2 if alternative == "two-sided" else 1
    t = np.arange(1, looks + 1) / looks
    spent = tails * np.diff(spending(t, alpha / tails), prepend=0.0)  # alpha / 2 per side
    bounds = [float(stats.norm.isf(spent[0] / tails))]
    x, w = _region(bounds[0], t[0], tails)
    density = stats.norm.pdf(x, scale=math.sqrt(t[0])) * w  # sub-density of W(t_1), weighted
    for k in range(1, looks):
        sd = math.sqrt(t[k] - t[k - 1])
        args = (spent[k], t[k], density, x, sd, tails)
        c = optimize.brentq(_excess, 0.0, 40.0, args, 1e-10)
        bounds.append(float(c))
        y, v = _region(c, t[k], tails)
        kernel = stats.norm.pdf((y[:, None] - x[None, :]) / sd) / sd
        density, x = (kernel @ density) * v, y
    return tuple(bounds)


def look_positions(looks: int, budget: int) -> tuple[int, ...]:
    """The trial pairs after which the run looks: ceil(k N / K), k = 1..K (the last is N)."""
    if not 1 <= looks <= budget:
        raise ValueError(f"need 1 <= looks <= budget, got {looks} looks for {budget} pairs")
    return tuple(-(-k * budget // looks) for k in range(1, looks + 1))


def z_statistic(b: int | np.ndarray, c: int | np.ndarray) -> np.ndarray | float:
    """(b - c) / sqrt(b + c), 0 where b + c = 0 (arrays broadcast)."""
    b_arr, c_arr = np.asarray(b, dtype=float), np.asarray(c, dtype=float)
    d = b_arr + c_arr
    z = np.where(d > 0, (b_arr - c_arr) / np.sqrt(np.maximum(d, 1)), 0.0)
    return float(z) if z.ndim == 0 else z


def crosses(z: float | np.ndarray, bound: float, alternative: str) -> np.ndarray | bool:
    """Whether Z crosses the look's boundary (|Z| two-sided, Z one-sided)."""
    z_arr = np.asarray(z)
    out = (np.abs(z_arr) if alternative == "two-sided" else z_arr) >= bound
    return bool(out) if out.ndim == 0 else out


@dataclass(frozen=True)
class Simulated:
    """A seeded simulation of a design: P(reject) with its Monte Carlo standard error, and the
    mean number of trial pairs fed."""

    reps: int
    power: float
    mc_se: float
    expected_pairs: float


def simulate(
    looks: int,
    budget: int,
    alpha: float,
    alternative: str,
    p10: float,
    p01: float,
    reps: int,
    rng: np.random.Generator,
) -> Simulated:
    """Simulate the group-sequential design on multinomial pairs (only baseline succeeds with
    p10, only the candidate with p01), `reps` studies, vectorised over them."""
    at = np.array(look_positions(looks, budget))
    bounds = np.array(obf_bounds(looks, alpha, alternative))
    steps = np.diff(at, prepend=0)
    b = np.zeros(reps, dtype=np.int64)
    c = np.zeros(reps, dtype=np.int64)
    stop = np.full(reps, budget)
    rejected = np.zeros(reps, dtype=bool)
    for k, step in enumerate(steps):
        draw = rng.multinomial(int(step), [p10, p01, 1 - p10 - p01], size=reps)
        b += draw[:, 0]
        c += draw[:, 1]
        now = np.asarray(crosses(z_statistic(b, c), bounds[k], alternative)) & ~rejected
        stop[now] = at[k]
        rejected |= now
    power = float(rejected.mean())
    se = math.sqrt(max(power * (1 - power), 1e-12) / reps)
    return Simulated(reps, power, se, float(stop.mean()))


def budget_for_power(
    looks: int,
    alpha: float,
    alternative: str,
    p10: float,
    p01: float,
    power: float,
    start: int,
    reps: int = 20_000,
    seed: int = 0,
) -> int:
    """The smallest budget N (trial pairs, at least `looks`) whose simulated power reaches
    `power`: bisection over N, each N simulated with `reps` studies from the same seed (the
    answer carries the simulation's error: about +-1 % of N at 20,000 studies)."""

    def reaches(n: int) -> bool:
        rng = np.random.default_rng(seed)
        return simulate(looks, n, alpha, alternative, p10, p01, reps, rng).power >= power

    low, high = max(looks, start // 2), max(looks, start)
    while not reaches(high):
        low, high = high, 2 * high
        if high > 10**6:
            raise ValueError(f"no budget up to 10^6 pairs reaches power {power}")
    while low < high:
        mid = (low + high) // 2
        if reaches(mid):
            high = mid
        else:
            low = mid + 1
    return high
