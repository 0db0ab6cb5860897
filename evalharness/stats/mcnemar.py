"""McNemar's test for paired binary outcomes.

Inputs are the discordant counts of a paired 2x2 table [[a, b], [c, d]]: b = pairs where only A
succeeds, c = pairs where only B succeeds (a and d carry no information about the difference).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import stats
from scipy.special import gammaln, logsumexp

Method = Literal["auto", "exact", "yates", "chi2", "midp"]
METHODS: tuple[str, ...] = ("auto", "exact", "yates", "chi2", "midp")
DEFAULT_THRESHOLD = 25


@dataclass(frozen=True, slots=True)
class McNemarResult:
    """Result of McNemar's test.

    b, c: discordant counts. statistic: the chi-square statistic for `yates` / `chi2`, the count
    min(b, c) for `exact` / `midp`, None when b + c = 0. p_value: two-sided.
    method: the method actually used ('exact', 'midp', 'yates', 'chi2', or 'none' when there
    is no discordant pair and p = 1 by definition). requested: the method asked for.
    """

    b: int
    c: int
    statistic: float | None
    p_value: float
    method: str
    requested: str

    @property
    def n_discordant(self) -> int:
        return self.b + self.c


_TINY = 1e-250  # below this, the binomial tail is summed in log space (binom.cdf underflows)


def half_binom_cdf(k: int, n: int) -> float:
    """P(X <= k) for X ~ Bin(n, 1/2), accurate into the far tail: scipy's cdf returns 0 for
    P(X <= 21 | n = 1136) = 2.58e-298; there the pmf terms are summed with logsumexp."""
    if k < 0:
        return 0.0
    value = float(stats.binom.cdf(k, n, 0.5))
    if value > _TINY:
        return value
    i = np.arange(k + 1)
    log_pmf = gammaln(n + 1) - gammaln(i + 1) - gammaln(n - i + 1) - n * math.log(2)
    return float(np.exp(logsumexp(log_pmf)))


def _exact_p(b: int, c: int) -> float:
    n = b + c
    return min(1.0, 2.0 * half_binom_cdf(min(b, c), n))


def mcnemar(
    b: int, c: int, method: str = "auto", threshold: int = DEFAULT_THRESHOLD
) -> McNemarResult:
    """McNemar's test on discordant counts b, c.

    auto (the study's rule): p = 1 when b + c = 0; exact binomial when b + c < threshold;
    Yates-corrected chi-square otherwise. exact: 2 * P(X <= min(b, c)), X ~ Bin(b + c, 1/2),
    capped at 1. midp: exact - P(X = b) (1 - P(X = b)/2 when b = c; Fagerland et al. 2013).
    yates: max(|b - c| - 1, 0)^2 / (b + c), R's convention at b = c. chi2: (b - c)^2 / (b + c).
    Chi-square p values use the survival function (no underflow to 0).
    """
    for name, value in (("b", b), ("c", c)):
        if isinstance(value, bool) or int(value) != value or value < 0:
            raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    b, c = int(b), int(c)
    if method not in METHODS:
        raise ValueError(f"unknown McNemar method {method!r}; choose from {', '.join(METHODS)}")
    if threshold < 1:
        raise ValueError(f"threshold must be >= 1, got {threshold}")
    n = b + c
    if n == 0:
        return McNemarResult(b, c, None, 1.0, "none", method)
    used = method
    if method == "auto":
        used = "exact" if n < threshold else "yates"
    if used == "exact":
        return McNemarResult(b, c, float(min(b, c)), _exact_p(b, c), used, method)
    if used == "midp":
        point = float(stats.binom.pmf(b, n, 0.5))
        # 2 P(X < min) + P(X = min): the exact p minus the point mass, without the cancellation
        # that makes "exact - point" negative in the far tail
        p = 1.0 - point / 2 if b == c else 2.0 * half_binom_cdf(min(b, c) - 1, n) + point
        return McNemarResult(b, c, float(min(b, c)), min(1.0, p), used, method)
    x2 = max(abs(b - c) - 1, 0) ** 2 / n if used == "yates" else (b - c) ** 2 / n
    return McNemarResult(b, c, float(x2), float(stats.chi2.sf(x2, 1)), used, method)


def smallest_p(
    n_discordant: int,
    method: str = "auto",
    threshold: int = DEFAULT_THRESHOLD,
    alternative: str = "two-sided",
) -> float:
    """The smallest p value the test can give with `n_discordant` = b + c pairs (at the most
    extreme split b = n, c = 0). When it is >= alpha no outcome can be significant: a test that
    could never reject says nothing about a regression."""
    if alternative == "two-sided":
        return mcnemar(n_discordant, 0, method, threshold).p_value
    return mcnemar_one_sided(n_discordant, 0, "greater", method, threshold).p_value


def min_discordant(
    alpha: float,
    method: str = "auto",
    threshold: int = DEFAULT_THRESHOLD,
    limit: int = 10_000,
    alternative: str = "two-sided",
) -> int:
    """The fewest discordant pairs with which the test can reach p < alpha."""
    for n in range(1, limit + 1):
        if smallest_p(n, method, threshold, alternative) < alpha:
            return n
    raise ValueError(f"no number of discordant pairs up to {limit} reaches p < {alpha}")


def mcnemar_one_sided(
    b: int, c: int, alternative: str, method: str = "auto", threshold: int = DEFAULT_THRESHOLD
) -> McNemarResult:
    """One-sided McNemar: alternative "greater" is H1 b > c (A succeeds alone more often than
    B: B is worse), "less" is H1 b < c. The same methods and auto rule as `mcnemar`:
    exact P(X >= b) with X ~ Bin(b + c, 1/2); midp P(X > b) + P(X = b)/2; yates
    z = (b - c - 1)/sqrt(b + c); chi2 z = (b - c)/sqrt(b + c), p = P(Z >= z). A one-sided test at
    alpha has level alpha for its direction; "two-sided p < alpha and the right sign" has alpha/2.
    """
    if alternative not in ("greater", "less"):
        raise ValueError(f"alternative must be 'greater' or 'less', got {alternative!r}")
    two = mcnemar(b, c, method, threshold)  # validates, resolves auto
    hi, lo = (b, c) if alternative == "greater" else (c, b)
    n = b + c
    if n == 0:
        return McNemarResult(b, c, None, 1.0, "none", method)
    used = two.method
    if used == "exact":
        p = half_binom_cdf(lo, n)
    elif used == "midp":
        p = half_binom_cdf(lo - 1, n) + 0.5 * float(stats.binom.pmf(lo, n, 0.5))
    else:
        z = (hi - lo - (1 if used == "yates" else 0)) / math.sqrt(n)
        p = float(stats.norm.sf(z))
    return McNemarResult(b, c, two.statistic, min(1.0, p), used, method)
