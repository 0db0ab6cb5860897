"""Confidence intervals for a success rate, and for a paired difference of two rates."""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist


@dataclass(frozen=True, slots=True)
class Interval:
    """A two-sided interval [low, high] at `confidence`, with the `method` that produced it."""

    estimate: float
    low: float
    high: float
    confidence: float
    method: str


def _z(confidence: float) -> float:
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    return NormalDist().inv_cdf(1 - (1 - confidence) / 2)


def _check_counts(successes: int, n: int) -> None:
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"need 0 <= successes <= n, got {successes}/{n}")


def wilson(successes: int, n: int, confidence: float = 0.95) -> Interval:
    """Wilson score interval for a binomial proportion (no continuity correction).
    n = 0 gives the uninformative interval [0, 1]."""
    _check_counts(successes, n)
    if n == 0:
        return Interval(math.nan, 0.0, 1.0, confidence, "wilson")
    z = _z(confidence)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return Interval(p, low, high, confidence, "wilson")


def clopper_pearson(successes: int, n: int, confidence: float = 0.95) -> Interval:
    """Clopper-Pearson ("exact") interval from beta quantiles."""
    _check_counts(successes, n)
    if n == 0:
        return Interval(math.nan, 0.0, 1.0, confidence, "clopper-pearson")
    from scipy import stats  # imported here: the run command's table needs only wilson()

    alpha = 1 - confidence
    low = 0.0 if successes == 0 else float(stats.beta.ppf(alpha / 2, successes, n - successes + 1))
    high = 1.0 if successes == n else float(stats.beta.isf(alpha / 2, successes + 1, n - successes))
    return Interval(successes / n, low, high, confidence, "clopper-pearson")


def _check_table(a: int, b: int, c: int, d: int) -> int:
    if min(a, b, c, d) < 0:
        raise ValueError(f"table counts must be >= 0, got {(a, b, c, d)}")
    n = a + b + c + d
    if n == 0:
        raise ValueError("empty table")
    return n


def newcombe_paired(a: int, b: int, c: int, d: int, confidence: float = 0.95) -> Interval:
    """Newcombe's (1998) method 10 interval for the paired difference
    delta = p_A - p_B = (b - c) / n, for the table [[a, b], [c, d]] (a = both succeed,
    b = only A, c = only B, d = both fail): Wilson limits of each margin combined with the
    correlation phi, with Newcombe's adjustment phi* = max(ad - bc - n/2, 0) / sqrt(efgh) when
    ad > bc (as in his paper's worked examples, which this reproduces)."""
    n = _check_table(a, b, c, d)
    p1, p2 = (a + b) / n, (a + c) / n
    w1, w2 = wilson(a + b, n, confidence), wilson(a + c, n, confidence)
    denom = math.sqrt((a + b) * (c + d) * (a + c) * (b + d))
    cross: float = a * d - b * c
    if cross > 0:
        cross = max(cross - n / 2, 0.0)
    phi = cross / denom if denom > 0 else 0.0
    delta = (b - c) / n
    dl1, du1 = p1 - w1.low, w1.high - p1
    dl2, du2 = p2 - w2.low, w2.high - p2
    low = delta - math.sqrt(max(dl1**2 - 2 * phi * dl1 * du2 + du2**2, 0.0))
    high = delta + math.sqrt(max(du1**2 - 2 * phi * du1 * dl2 + dl2**2, 0.0))
    return Interval(delta, max(-1.0, low), min(1.0, high), confidence, "newcombe")


def _tango_z(delta0: float, b: int, c: int, n: int) -> float:
    """Tango's (1998) score statistic for H0: p_b - p_c = delta0, with the restricted MLE of
    the probability of the 'only B' cell."""
    big_a = 2.0 * n
    big_b = -b - c + (2.0 * n - b + c) * delta0
    big_c = -c * delta0 * (1.0 - delta0)
    disc = max(big_b * big_b - 4.0 * big_a * big_c, 0.0)
    q21 = (-big_b + math.sqrt(disc)) / (2.0 * big_a)
    var = n * (2.0 * q21 + delta0 * (1.0 - delta0))
    num = b - c - n * delta0
    if var <= 0:
        return math.copysign(math.inf, num) if num else 0.0
    return num / math.sqrt(var)


def tango(a: int, b: int, c: int, d: int, confidence: float = 0.95) -> Interval:
    """Tango's score interval for delta = (b - c) / n (table as in `newcombe_paired`).
    It excludes 0 exactly when the uncorrected McNemar chi-square test rejects."""
    from scipy.optimize import brentq

    n = _check_table(a, b, c, d)
    z = _z(confidence)
    delta = (b - c) / n
    edge = 1.0 - 1e-12

    def f(x: float, target: float) -> float:
        return _tango_z(x, b, c, n) - target

    low = -1.0 if f(-edge, z) <= 0 else brentq(f, -edge, delta, args=(z,), xtol=1e-12)
    high = 1.0 if f(edge, -z) >= 0 else brentq(f, delta, edge, args=(-z,), xtol=1e-12)
    return Interval(delta, float(low), float(high), confidence, "tango")
