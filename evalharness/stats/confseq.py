"""Anytime-valid confidence sequences for a sequential run's rates and paired difference.

A fixed-n interval (Wilson, Tango) covers at the planned n only; a run that stopped when its
test rejected chose its n from the data, and its Wilson interval covers less (the tests measure
it). A confidence sequence (CS) CS_1, CS_2, ... covers the parameter at every n at once,
``P(theta in CS_n for all n) >= 1 - alpha``, so it covers at any stopping time, and at any random
time at all (Lai 1976; Howard, Ramdas, McAuliffe & Sekhon 2021, "Time-uniform, nonparametric,
nonasymptotic confidence sequences", Ann. Statist. 49).

Success rate (`rate_bounds`). s successes in n Bernoulli(p) trials. The Beta(1/2, 1/2) mixture
of the Bernoulli likelihood ratios against p (Robbins' method of mixtures, the mixture of
PROTOCOL section 4)

    M_n(p) = B(1/2 + s, 1/2 + n - s) / B(1/2, 1/2) / (p^s (1 - p)^(n - s))

is a nonnegative martingale with M_0 = 1 under p, so by Ville's inequality
P(exists n: M_n(p) >= 1/alpha) <= alpha, and CS_n = {p : M_n(p) < 1/alpha} is a (1 - alpha)
CS. log M_n(p) is convex in p with its minimum (<= 0) at s / n, so CS_n is an interval around
s / n; its ends are found by bisection (64 halvings, vectorised), each end rounded outward.
At p = 1/2 it is the two-sided mixture e-process itself (`stats.sequential.e_value`).

Paired difference (`difference_bounds`). n pairs, d of them discordant, k of those won by
the baseline. With psi = P(discordant) and q = P(the baseline wins | discordant), the
difference other - baseline is delta = p01 - p10 = psi (1 - 2 q). The discordance gets the
CS above on (d, n) and the share q the CS above on (k, d), the latter indexed by the
discordant pairs (each discordant pair is Bernoulli(q) given that it is discordant, so its
martingale runs on that subsequence, and is time-uniform over it). The discordance at
PSI_SHARE * alpha, the share at (1 - PSI_SHARE) * alpha: by the union bound both hold at every n
at once with probability >= 1 - alpha, and delta lies between the least and the greatest
psi (1 - 2 q) over the product of the two intervals. The interval excludes 0 exactly when the
share's CS excludes 1/2, i.e. when the two-sided mixture's E >= 1 / ((1 - PSI_SHARE) alpha)
(1.11 / alpha): a run of the default design whose interval excludes 0 has stopped with a
rejection, and a run that stopped with E in [1/alpha, 1.11/alpha) still has 0 inside. The
split gives the share, the scarce information (only the discordant pairs), most of alpha: the
discordance is estimated from every pair, and its interval at alpha / 10 is little wider.

Which pairs. The CS holds for every prefix of the run's random order at once. A sequential
run records the trials fed up to its decision and those that were running when it stopped
(the trials after it in the order, started before it), a prefix of the order too, and
optional stopping does not matter for a time-uniform CS: so the CS of the recorded table is
valid, at the pooled rate of the planned trials (PROTOCOL section 4b: the random order makes
each arriving trial a draw from the plan's scenes). A task's trials arrive in a random order
as well, so each task's CS is valid on its own (not simultaneously across tasks).

The price (tests/test_confseq.py, alpha = 0.05): at a rate of 1/2 the CS is 1.68x as wide as
Wilson at n = 100, 1.79x at n = 400 and 1.86x at n = 1,000 (it widens like sqrt(log n / n),
not sqrt(1 / n)); at a rate of 0.9 and n = 100, 1.67x; at 0/20, 1.39x. Coverage with optional
stopping (stop at the two-sided mixture's first E >= 20, else at 300 pairs; 1,000 runs per
effect) is 0.99-1.00 at the stop and >= 0.95 uniformly over n.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import betaln, xlog1py, xlogy

RATE_METHOD = "anytime-valid CS (Beta(1/2, 1/2) mixture)"
DIFF_METHOD = "anytime-valid CS (discordance at alpha/10 x share at 9 alpha/10, Beta mixtures)"
PSI_SHARE = 0.1  # of alpha, spent on the discordance (the rest on the share)
HALVINGS = 64


def log_mixture_ratio(s: np.ndarray, n: np.ndarray, p: np.ndarray) -> np.ndarray:
    """log M_n(p) of the module doc for s successes in n trials against the rate p (arrays
    broadcast; p may be 0 or 1)."""
    with np.errstate(divide="ignore"):
        return (
            betaln(0.5 + s, 0.5 + n - s)
            - betaln(0.5, 0.5)
            - xlogy(s, p)
            - xlog1py(n - s, -np.asarray(p, dtype=float))
        )


def _check(alpha: float) -> None:
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")


def rate_bounds(
    successes: int | np.ndarray, n: int | np.ndarray, alpha: float = 0.05
) -> tuple[np.ndarray, np.ndarray]:
    """The (1 - alpha) confidence sequence of a success rate at s successes of n trials:
    arrays (low, high) of the broadcast shape of `successes` and `n` (n = 0: [0, 1])."""
    _check(alpha)
    s, m = np.broadcast_arrays(np.asarray(successes, float), np.asarray(n, float))
    if np.any((s < 0) | (s > m)):
        raise ValueError("need 0 <= successes <= n")
    threshold = math.log(1 / alpha)
    centre = np.where(m > 0, s / np.where(m > 0, m, 1), 0.5)
    ends = []
    for edge in (0.0, 1.0):  # bisect between the centre (inside) and the edge
        inside, outside = centre.copy(), np.full_like(centre, edge)
        for _ in range(HALVINGS):
            mid = (inside + outside) / 2
            ok = log_mixture_ratio(s, m, mid) < threshold
            inside, outside = np.where(ok, mid, inside), np.where(ok, outside, mid)
        edge_ok = log_mixture_ratio(s, m, np.full_like(centre, edge)) < threshold
        ends.append(np.where(edge_ok, edge, outside))  # rounded outward
    return ends[0], ends[1]


def difference_bounds(
    n: int | np.ndarray,
    discordant: int | np.ndarray,
    baseline_wins: int | np.ndarray,
    alpha: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """The (1 - alpha) confidence sequence of delta = p_other - p_baseline = psi (1 - 2 q) from
    n pairs, d discordant, k of them won by the baseline (module doc): arrays (low, high)."""
    _check(alpha)
    psi_low, psi_high = rate_bounds(discordant, n, PSI_SHARE * alpha)
    q_low, q_high = rate_bounds(baseline_wins, discordant, (1 - PSI_SHARE) * alpha)
    slope_low, slope_high = 1 - 2 * q_high, 1 - 2 * q_low
    low = np.minimum(psi_low * slope_low, psi_high * slope_low)
    high = np.maximum(psi_low * slope_high, psi_high * slope_high)
    return low, high
