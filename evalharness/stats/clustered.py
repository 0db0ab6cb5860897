"""Clustered McNemar tests: trials nested in episodes (scenes).

Input per cluster k (an episode): b_k, c_k (discordant pairs) and n_k (pairs). With
D_k = b_k - c_k, the plain McNemar test assumes all pairs independent; these tests treat the
cluster as the unit, which is what a claim about the population of scenes needs.
"""

from __future__ import annotations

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
    exact enumeration, else the number of random sign flips."""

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
    """Durkalski et al. (2003): X2 = (sum D_k / n_k)^2 / sum (D_k / n_k)^2 against chi2(1)."""
    dk = _arrays(b, c)
    nk = np.asarray(n, dtype=float)
    if nk.shape != dk.shape or (nk <= 0).any():
        raise ValueError("n must hold a positive pair count per cluster")
    r = dk / nk
    ss = float(np.sum(r**2))
    if ss == 0:
        return ClusteredResult(0.0, 1.0, "durkalski", len(dk))
    x2 = float(np.sum(r)) ** 2 / ss
    return ClusteredResult(x2, float(stats.chi2.sf(x2, 1)), "durkalski", len(dk))


def sign_flip(
    b: Counts,
    c: Counts,
    seed: int = 0,
    resamples: int = 20_000,
    exact_up_to: int = 16,
) -> ClusteredResult:
    """Cluster sign-flip permutation test of sum D_k = 0: under H0 each cluster's D_k is
    symmetric about 0. Exact enumeration of all 2^K flips when K <= exact_up_to, else
    `resamples` random flips from a generator seeded with `seed` (p = (hits + 1)/(R + 1))."""
    dk = _arrays(b, c)
    k = len(dk)
    observed = abs(float(np.sum(dk)))
    if k == 0 or observed == 0:
        return ClusteredResult(observed, 1.0, "sign-flip", k)
    if k <= exact_up_to:
        signs = 1 - 2 * ((np.arange(2**k)[:, None] >> np.arange(k)) & 1)
        sums = np.abs(signs @ dk)
        p = float(np.mean(sums >= observed - 1e-9))
        return ClusteredResult(observed, p, "sign-flip", k)
    rng = np.random.Generator(np.random.PCG64(seed))
    signs = rng.choice(np.array([-1.0, 1.0]), size=(resamples, k))
    hits = int(np.sum(np.abs(signs @ dk) >= observed - 1e-9))
    return ClusteredResult(observed, (hits + 1) / (resamples + 1), "sign-flip", k, resamples)
