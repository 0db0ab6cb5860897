"""Anytime-valid confidence sequences (`stats.confseq`): the inversion against a brute-force grid
of the martingale, coverage with optional stopping (at the stop and uniformly over n), and the
width paid against Wilson."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate

from evalharness.stats.confseq import difference_bounds, log_mixture_ratio, rate_bounds
from evalharness.stats.intervals import wilson
from evalharness.stats.sequential import e_value

ALPHA = 0.05


@pytest.mark.parametrize("s, n", [(0, 0), (0, 20), (20, 20), (3, 10), (15, 148), (60, 100)])
def test_the_interval_is_the_set_where_the_mixture_stays_below_one_over_alpha(s, n):
    """Brute force: the mixture's marginal likelihood by numerical integration over the
    Beta(1/2, 1/2) prior (not the closed form), divided by the likelihood at each point of a
    fine grid; the grid points below 1/alpha span the computed interval."""

    def marginal(t: float) -> float:
        return t**s * (1 - t) ** (n - s) / (math.pi * math.sqrt(t * (1 - t)))

    mass = integrate.quad(
        marginal, 0, 1, limit=400, epsabs=0, epsrel=1e-10, points=[s / n] if n else None
    )[0]
    grid = np.linspace(0, 1, 20001)
    with np.errstate(divide="ignore"):
        like = np.exp(
            s * np.log(np.where(grid > 0, grid, 1e-300))
            + (n - s) * np.log(np.where(grid < 1, 1 - grid, 1e-300))
        )
        inside = grid[mass / like < 1 / ALPHA]
    low, high = rate_bounds(s, n, ALPHA)
    assert inside.min() == pytest.approx(float(low), abs=1e-4)
    assert inside.max() == pytest.approx(float(high), abs=1e-4)
    # the closed form agrees with the integral, and at p = 1/2 it is the e-process itself
    assert float(log_mixture_ratio(s, n, 0.5)) == pytest.approx(math.log(mass * 2**n), abs=1e-5)
    assert float(log_mixture_ratio(s, n, 0.5)) == pytest.approx(math.log(e_value(s, n)))


def test_the_difference_is_bounded_over_both_sequences():
    # delta = psi (1 - 2 q) over the product of psi's sequence at alpha/10 and q's at 9 alpha/10
    psi, q = rate_bounds(20, 100, ALPHA / 10), rate_bounds(15, 20, 0.9 * ALPHA)
    corners = [p * (1 - 2 * s) for p in psi for s in q]
    low, high = difference_bounds(100, 20, 15, ALPHA)
    assert (float(low), float(high)) == pytest.approx((min(corners), max(corners)))
    assert float(low) < (5 - 15) / 100 < float(high)
    assert difference_bounds(50, 0, 0, ALPHA)[0] < 0 < difference_bounds(50, 0, 0, ALPHA)[1]
    # it excludes 0 exactly when the share's sequence excludes 1/2: E >= 1 / (0.9 alpha)
    for k, d in [(15, 20), (20, 25), (30, 40), (10, 10), (16, 20), (18, 25), (24, 33)]:
        excludes = float(difference_bounds(200, d, k, ALPHA)[1]) < 0
        assert excludes == (e_value(k, d) >= 1 / (0.9 * ALPHA)), (k, d, e_value(k, d))


def _simulate(p_base, p10, p01, budget, reps, seed):
    """Paired outcomes (baseline, other) for `reps` runs of `budget` pairs, the two-sided
    mixture run stopping at its first E >= 1/alpha (else the budget); the counts after every
    pair, shape (reps, budget), and the stopping index."""
    rng = np.random.default_rng(seed)
    probs = [p_base - p10, p10, p01, 1 - p_base - p01]  # both, only baseline, only other, neither
    cell = rng.choice(4, size=(reps, budget), p=probs)
    base = np.cumsum((cell == 0) | (cell == 1), axis=1)
    other = np.cumsum((cell == 0) | (cell == 2), axis=1)
    d = np.cumsum((cell == 1) | (cell == 2), axis=1)
    k = np.cumsum(cell == 1, axis=1)
    n = np.broadcast_to(np.arange(1, budget + 1), (reps, budget))
    crossed = log_mixture_ratio(k, d, 0.5) >= math.log(1 / ALPHA)
    stop = np.where(crossed.any(axis=1), crossed.argmax(axis=1), budget - 1)
    return base, other, d, k, n, stop


EFFECTS = [(0.1, 0.1), (0.15, 0.05), (0.05, 0.2), (0.3, 0.1), (0.02, 0.08)]


@pytest.mark.parametrize("p10, p01", EFFECTS)
def test_coverage_with_optional_stopping(p10, p01):
    """Stopping the first time the e-process rejects (or at 300 pairs): each confidence
    sequence covers at the stop, and at every n up to the budget, with probability >= 0.95
    (1,000 runs; MC se 0.007 at 0.95)."""
    p_base, budget, reps = 0.6, 300, 1000
    base, other, d, k, n, stop = _simulate(
        p_base, p10, p01, budget, reps, seed=EFFECTS.index((p10, p01))
    )
    truth = {"base": p_base, "other": p_base - p10 + p01, "diff": p01 - p10}
    at = np.arange(reps), stop
    se = math.sqrt(0.95 * 0.05 / reps)
    low, high = difference_bounds(n[at], d[at], k[at], ALPHA)
    cover = {"diff": (low <= truth["diff"]) & (truth["diff"] <= high)}
    for side, successes in (("base", base), ("other", other)):
        lo, hi = rate_bounds(successes[at], n[at], ALPHA)
        cover[side] = (lo <= truth[side]) & (truth[side] <= hi)
        # time-uniform: the true rate's martingale never reaches 1/alpha up to the budget
        path = log_mixture_ratio(successes, n, truth[side]) < math.log(1 / ALPHA)
        assert path.all(axis=1).mean() >= 0.95 - 2 * se
    low, high = difference_bounds(n, d, k, ALPHA)
    uniform = ((low <= truth["diff"]) & (truth["diff"] <= high)).all(axis=1)
    assert uniform.mean() >= 0.95 - 2 * se
    for what, covered in cover.items():
        assert covered.mean() >= 0.95 - 2 * se, what


@pytest.mark.parametrize(
    "s, n, ratio",
    [(50, 100, 1.68), (200, 400, 1.79), (500, 1000, 1.86), (90, 100, 1.67), (0, 20, 1.39)],
)
def test_the_sequence_is_wider_than_wilson_by_what_the_docstring_says(s, n, ratio):
    low, high = rate_bounds(s, n, ALPHA)
    w = wilson(s, n, 1 - ALPHA)
    assert (w.low, w.high) != (float(low), float(high))
    assert float(low) <= w.low and w.high < float(high)
    assert (float(high) - float(low)) / (w.high - w.low) == pytest.approx(ratio, abs=0.005)
