"""Clustered McNemar tests: trials nested in episodes (scenes).

Input per cluster k (an episode): b_k, c_k (discordant pairs) and n_k (pairs). With
D_k = b_k - c_k, the plain McNemar test assumes all pairs independent; these tests treat the
cluster as the unit, which is what a claim about the population of scenes needs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import stats

Counts = Sequence[int] | NDArray[np.integer]  # per-cluster counts, shape (K,)


@dataclass(frozen=True, slots=True)
class ClusteredResult:
    """statistic: chi-square (obuchowski, durkalski) or |sum D_k| (permutation).
    p_value: two-sided. method: which test. n_clusters: K. resamples: 0 for closed forms and
    exact permutation p values, else the number of random sign flips."""

    statistic: float
    p_value: float
    method: str
    n_clusters: int
    resamples: int = 0


def _arrays(b: Counts, c: Counts) -> np.ndarray:
    bb, cc = np.asarray(b, dtype=float), np.asarray(c, dtype=float)
    if bb.shape != cc.shape or bb.ndim != 1:
        raise ValueError("b and c must be 1-d sequences of the same length")
    if (bb < 0).any() or (cc < 0).any():
        raise ValueError("counts must be >= 0")
    return bb - cc


def obuchowski(b: Counts, c: Counts) -> ClusteredResult:
    """Obuchowski (1998): X2 = ((K - 1) / K) (sum D_k)^2 / sum D_k^2 against chi2(1).
    p = 1 when every D_k is 0."""
    dk = _arrays(b, c)
    k = len(dk)
    ss = float(np.sum(dk**2))
    if k < 2 or ss == 0:
        return ClusteredResult(0.0, 1.0, "obuchowski", k)
    x2 = (k - 1) / k * float(np.sum(dk)) ** 2 / ss
    return ClusteredResult(x2, float(stats.chi2.sf(x2, 1)), "obuchowski", k)


def durkalski(b: Counts, c: Counts, n: Counts) -> ClusteredResult:
    """Durkalski et al. (2003): X2 = (sum D_k / n_k)^2 / sum (D_k / n_k)^2 against chi2(1).
    p = 1 with fewer than two clusters (as Obuchowski) or when every D_k is 0."""
    dk = _arrays(b, c)
    nk = np.asarray(n, dtype=float)
    if nk.shape != dk.shape or (nk <= 0).any():
        raise ValueError("n must hold a positive pair count per cluster")
    r = dk / nk
    ss = float(np.sum(r**2))
    if len(dk) < 2 or ss == 0:  # one cluster carries no between-cluster variance: no test
        return ClusteredResult(0.0, 1.0, "durkalski", len(dk))
    x2 = float(np.sum(r)) ** 2 / ss
    return ClusteredResult(x2, float(stats.chi2.sf(x2, 1)), "durkalski", len(dk))


def sign_flip(
    b: Counts,
    c: Counts,
    seed: int = 0,
    resamples: int = 20_000,
    exact_up_to: int = 16,
    alternative: str = "two-sided",
    exact: bool = True,
) -> ClusteredResult:
    """Cluster sign-flip permutation test of sum D_k = 0: under H0 each cluster's D_k is
    symmetric about 0. The p value is exact: enumeration of all 2^K flips when K <= exact_up_to,
    else the exact distribution of sum eps_k D_k by convolution (the D_k are integers: the
    clusters with |D_k| = v contribute v (2 Binomial(m_v, 1/2) - m_v)), which costs
    O(sum |D_k| log) whatever K; a tail below 1e-9, where the FFT's round-off (~1e-15) would
    dominate, is recomputed in log space (`_log_flip_tail`), so small p values keep their
    relative accuracy too (K = 3000 all of one sign: 2^-3000 is below a double's range and
    reported as the smallest double, 0.5^K's floor).
    exact=False (or non-integer D_k): `resamples` random flips from a generator seeded with
    `seed` (p = (hits + 1)/(R + 1)).
    alternative: "two-sided" (|sum|), "greater" (H1 sum D_k > 0: A better) or "less"."""
    dk = _arrays(b, c)
    k = len(dk)
    sign = {"two-sided": 0.0, "greater": 1.0, "less": -1.0}[alternative]
    total = float(np.sum(dk))
    observed = abs(total) if not sign else sign * total

    def stat(sums: np.ndarray) -> np.ndarray:
        return np.abs(sums) if not sign else sign * sums

    if k == 0 or (not sign and observed == 0):
        return ClusteredResult(observed, 1.0, "sign-flip", k)
    if k <= exact_up_to:
        signs = 1 - 2 * ((np.arange(2**k)[:, None] >> np.arange(k)) & 1)
        p = float(np.mean(stat(signs @ dk) >= observed - 1e-9))
        return ClusteredResult(observed, p, "sign-flip", k)
    if exact and np.all(dk == np.round(dk)):
        values, pmf = _flip_distribution(np.abs(dk).astype(np.int64))
        tail = float(np.sum(pmf[stat(values.astype(float)) >= observed - 1e-9]))
        if tail < FAR_TAIL:  # below the convolution's round-off: the tail in log space
            tail = _log_flip_tail(np.abs(dk).astype(np.int64), observed, sign)
        floor = (1.0 if sign else 2.0) * 0.5 ** np.count_nonzero(dk)  # the most extreme outcome
        return ClusteredResult(observed, min(1.0, max(tail, floor)), "sign-flip", k)
    rng = np.random.Generator(np.random.PCG64(seed))
    hits = 0
    block = max(1, min(resamples, 50_000_000 // max(k, 1)))  # bounded memory
    for start in range(0, resamples, block):
        signs = rng.choice(np.array([-1.0, 1.0]), size=(min(block, resamples - start), k))
        hits += int(np.sum(stat(signs @ dk) >= observed - 1e-9))
    return ClusteredResult(observed, (hits + 1) / (resamples + 1), "sign-flip", k, resamples)


def _flip_distribution(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(values, probabilities) of sum eps_k a_k for independent fair signs eps_k and integers
    a_k >= 0: a convolution, per distinct value v (m_v of them), of v (2 Bin(m_v, 1/2) - m_v)."""
    from scipy.signal import fftconvolve

    a = a[a != 0]
    pmf = np.ones(1)
    for v, m in zip(*np.unique(a, return_counts=True), strict=True):
        kernel = np.zeros(2 * int(v) * int(m) + 1)
        kernel[:: 2 * int(v)] = stats.binom.pmf(np.arange(m + 1), m, 0.5)
        small = len(pmf) * len(kernel) < 4_000_000
        pmf = np.convolve(pmf, kernel) if small else np.clip(fftconvolve(pmf, kernel), 0, None)
    half = (len(pmf) - 1) // 2
    return np.arange(-half, half + 1), pmf


FAR_TAIL = 1e-9  # an FFT convolution's tail below this is round-off (~1e-15 absolute)


def _log_flip_tail(a: np.ndarray, observed: float, sign: float) -> float:
    """The tail probability of `_flip_distribution` at `observed` (the statistic as in
    `sign_flip`), computed in log space so that a p value of 1e-53 is 1e-53 and not the 1e-15
    of round-off: each binomial's log pmf from log-gamma, convolved by shifted log-add-exp.
    Costs (number of clusters) x (sum |D_k|) operations."""
    from scipy.special import gammaln, logsumexp

    a = a[a != 0]
    total = int(np.sum(a))
    logp = np.full(2 * total + 1, -np.inf)  # positions -total .. total
    logp[0] = 0.0  # start: the empty sum at position -total + (sum of v m_v so far) ...
    span = 0  # ... its support so far: positions 0 .. 2 span
    for v, m in zip(*np.unique(a, return_counts=True), strict=True):
        v, m = int(v), int(m)
        x = np.arange(m + 1)
        lk = gammaln(m + 1) - gammaln(x + 1) - gammaln(m - x + 1) - m * math.log(2)
        new = np.full_like(logp, -np.inf)
        width = 2 * span + 1
        for j in range(m + 1):  # X = j of the m signs positive: a shift of 2 v j
            shift = 2 * v * j
            new[shift : shift + width] = np.logaddexp(
                new[shift : shift + width], logp[:width] + lk[j]
            )
        logp, span = new, span + v * m
    values = np.arange(-total, total + 1, dtype=float)
    stat = np.abs(values) if not sign else sign * values
    return float(np.exp(logsumexp(logp[stat >= observed - 1e-9])))


def sign_flip_min_p(n_clusters: int, alternative: str = "two-sided") -> float:
    """The smallest p the sign-flip test can give with K clusters (all D_k of one sign):
    2 / 2^K two-sided, 1 / 2^K one-sided (the test is exact for every K).
    With 5 scenes it is 1/16 = 0.0625: no outcome reaches alpha = 0.05."""
    if n_clusters <= 0:
        return 1.0
    return min(1.0, (2.0 if alternative == "two-sided" else 1.0) * 0.5**n_clusters)


def cluster_robust(
    successes: Counts, trials: Counts, confidence: float = 0.95
) -> tuple[float, float, float]:
    """A success rate over clusters (scenes) and its cluster-robust interval, for the scene
    population: the ratio estimate sum y_k / sum n_k with the CR1 sandwich variance
    K/(K-1) sum (y_k - p n_k)^2 / (sum n_k)^2 and a t interval with K - 1 degrees of freedom,
    clipped to [0, 1]. Trials of one scene are not independent draws from the population;
    Wilson's interval, which treats them so, covers far less than it claims (simulated in the
    tests). Returns (estimate, low, high): with one cluster (estimate, 0, 1), as there is no
    between-cluster variance to bound it; with none (nan, 0, 1)."""
    y, n = np.asarray(successes, dtype=float), np.asarray(trials, dtype=float)
    estimate, low, high = _ratio_interval(y, n, confidence)
    return estimate, max(0.0, low), min(1.0, high)


def cluster_robust_difference(
    success_a: Counts, success_b: Counts, trials: Counts, confidence: float = 0.95
) -> tuple[float, float, float]:
    """The paired difference (B - A) of success rates over clusters, sum (y_Bk - y_Ak) /
    sum n_k, with the same CR1 t interval as `cluster_robust`, clipped to [-1, 1]."""
    ya, yb = np.asarray(success_a, dtype=float), np.asarray(success_b, dtype=float)
    estimate, low, high = _ratio_interval(yb - ya, np.asarray(trials, dtype=float), confidence)
    return estimate, max(-1.0, low), min(1.0, high)


def _ratio_interval(y: np.ndarray, n: np.ndarray, confidence: float) -> tuple[float, float, float]:
    if y.shape != n.shape or y.ndim != 1 or (n <= 0).any():
        raise ValueError("need one positive trial count per cluster")
    k, total = len(y), float(np.sum(n))
    if k == 0:
        return float("nan"), -1.0, 1.0
    estimate = float(np.sum(y)) / total
    if k < 2:
        return estimate, -1.0, 1.0
    var = k / (k - 1) * float(np.sum((y - estimate * n) ** 2)) / total**2
    half = float(stats.t.ppf(1 - (1 - confidence) / 2, k - 1)) * math.sqrt(var)
    return estimate, estimate - half, estimate + half
