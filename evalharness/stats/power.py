"""Planning paired comparisons: how many pairs to detect a difference with McNemar's test.

Parameters: p10 = P(only A succeeds), p01 = P(only B succeeds); delta = p10 - p01 is the
difference in success rates, psi = p10 + p01 the discordance probability.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np
from scipy import stats

from evalharness.stats.mcnemar import DEFAULT_THRESHOLD, METHODS, half_binom_cdf


def _check(p10: float, p01: float) -> tuple[float, float]:
    if p10 < 0 or p01 < 0 or p10 + p01 > 1:
        raise ValueError(f"need p10, p01 >= 0 and p10 + p01 <= 1, got {p10}, {p01}")
    delta, psi = p10 - p01, p10 + p01
    if delta == 0:
        raise ValueError("p10 == p01: there is no difference to detect")
    return delta, psi


def connor_pairs(
    p10: float, p01: float, alpha: float = 0.05, power: float = 0.8, sides: int = 2
) -> float:
    """Connor (1987): n = (z_{a/2} sqrt(psi) + z_b sqrt(psi - delta^2))^2 / delta^2 pairs
    (not rounded; round up for a plan); z_a for a one-sided test with sides=1."""
    delta, psi = _check(p10, p01)
    z_a = NormalDist().inv_cdf(1 - alpha / sides)
    z_b = NormalDist().inv_cdf(power)
    return (z_a * math.sqrt(psi) + z_b * math.sqrt(psi - delta**2)) ** 2 / delta**2


def _tail(k: np.ndarray, n: int) -> np.ndarray:
    """P(X <= k) for X ~ Bin(n, 1/2), elementwise, accurate in the far tail (see
    mcnemar.half_binom_cdf)."""
    cdf = np.asarray(stats.binom.cdf(k, n, 0.5), dtype=float)
    tiny = (cdf <= 1e-250) & (k >= 0)
    if tiny.any():
        cdf[tiny] = [half_binom_cdf(int(x), n) for x in k[tiny]]
    return cdf


def _split(d: int, method: str, threshold: int) -> tuple[np.ndarray, np.ndarray, str]:
    """Every b in 0..d, its c = d - b, and the method the auto rule picks for d pairs."""
    b = np.arange(d + 1)
    used = ("exact" if d < threshold else "yates") if method == "auto" else method
    return b, d - b, used


def _p_values(d: int, method: str, threshold: int) -> np.ndarray:
    """Two-sided McNemar p values for every b in 0..d with b + c = d (vectorised)."""
    if d == 0:
        return np.ones(1)
    b, c, used = _split(d, method, threshold)
    if used in ("exact", "midp"):
        low = np.minimum(b, c)
        exact = np.minimum(1.0, 2 * _tail(low, d))
        if used == "exact":
            return exact
        point = stats.binom.pmf(b, d, 0.5)
        return np.where(b == c, 1 - point / 2, 2 * _tail(low - 1, d) + point)
    x2 = np.maximum(np.abs(b - c) - 1, 0) ** 2 / d if used == "yates" else (b - c) ** 2 / d
    return stats.chi2.sf(x2, 1)


def _one_sided_p_values(d: int, method: str, threshold: int) -> np.ndarray:
    """One-sided McNemar p values (H1 b > c: `mcnemar.mcnemar_one_sided` "greater") for every
    b in 0..d with b + c = d (vectorised; the same methods and auto rule)."""
    if d == 0:
        return np.ones(1)
    b, c, used = _split(d, method, threshold)
    if used == "exact":
        return np.minimum(1.0, _tail(c, d))  # P(X >= b) = P(X <= c) by symmetry
    if used == "midp":
        return np.minimum(1.0, _tail(c - 1, d) + 0.5 * stats.binom.pmf(c, d, 0.5))
    z = (b - c - (1 if used == "yates" else 0)) / math.sqrt(d)
    return np.minimum(1.0, stats.norm.sf(z))


def exact_power(
    n: int,
    p10: float,
    p01: float,
    alpha: float = 0.05,
    method: str = "auto",
    threshold: int = DEFAULT_THRESHOLD,
    alternative: str = "two-sided",
) -> float:
    """Power of the McNemar test (the method's own rejection region) with n pairs, by
    enumeration: D ~ Bin(n, psi) discordant pairs, b | D ~ Bin(D, p10 / psi). "two-sided":
    either direction rejects; "one-sided": the test of the planned direction (the gate's
    default: p10 > p01 plans a regression, "greater"; p10 < p01 an improvement)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}")
    if alternative not in ("two-sided", "one-sided"):
        raise ValueError(f"alternative must be 'two-sided' or 'one-sided', got {alternative!r}")
    _, psi = _check(p10, p01)
    share = p10 / psi
    p_d = stats.binom.pmf(np.arange(n + 1), n, psi)
    total = 0.0
    for d in range(n + 1):
        if p_d[d] < 1e-15:
            continue
        if alternative == "two-sided":
            reject = _p_values(d, method, threshold) < alpha
        else:
            one = _one_sided_p_values(d, method, threshold)  # H1 b > c
            reject = (one if p10 >= p01 else one[::-1]) < alpha  # b <-> c for "less"
        total += p_d[d] * float(np.sum(stats.binom.pmf(np.arange(d + 1), d, share)[reject]))
    return total


@dataclass(frozen=True)
class Plan:
    """A sample-size plan: Connor's normal approximation and the exact check."""

    p10: float
    p01: float
    alpha: float
    power: float
    connor: float  # Connor's n (unrounded)
    pairs: int  # smallest n >= 1 whose exact power reaches `power`
    exact_power: float  # exact power at `pairs`
    method: str
    alternative: str = "two-sided"


def plan(
    p10: float,
    p01: float,
    alpha: float = 0.05,
    power: float = 0.8,
    method: str = "auto",
    threshold: int = DEFAULT_THRESHOLD,
    max_pairs: int = 20_000,
    alternative: str = "two-sided",
) -> Plan:
    """Pairs needed: Connor's formula, then the smallest n whose exact power (of `method`)
    reaches the target, searched upward from 0.8 x Connor's n (exact power is not monotone in
    n for discrete tests, so this is the first n in that search that reaches it)."""
    n0 = connor_pairs(p10, p01, alpha, power, 1 if alternative == "one-sided" else 2)
    n = max(1, int(0.8 * n0))
    while n <= max_pairs:
        pw = exact_power(n, p10, p01, alpha, method, threshold, alternative)
        if pw >= power:
            return Plan(p10, p01, alpha, power, n0, n, pw, method, alternative)
        n += 1
    raise ValueError(f"no n <= {max_pairs} reaches power {power}")


@dataclass(frozen=True)
class SequentialPlan:
    """One sequential design at equal power: the budget (--max-trials, in trial pairs) that
    reaches the target power under the planned effect, the power there, and the expected pairs
    fed under the effect and under no difference (the same discordance). `how`: "exact" (the
    e-processes, `stats.sequential.stopping_cdf`) or "simulated" (group-sequential, `reps`
    seeded studies)."""

    design: str
    looks: int | None
    budget: int
    power: float
    expected_h1: float
    expected_h0: float
    how: str

    def to_json(self) -> dict[str, object]:
        from dataclasses import asdict

        return asdict(self)


def sequential_plans(
    p10: float,
    p01: float,
    alpha: float = 0.05,
    power: float = 0.8,
    alternative: str = "two-sided",
    looks: tuple[int, ...] = (3, 5),
    reps: int = 20_000,
    seed: int = 0,
) -> list[SequentialPlan]:
    """Every design of `run --sequential-against` planned for the effect (p10, p01): the
    mixture, planned and hedged e-processes (planned for this effect; exact) and the
    group-sequential design with each number of `looks` (simulated). One-sided plans a
    regression (p10 > p01), the only direction the one-sided run tests."""
    from evalharness.stats import group_sequential as gs
    from evalharness.stats.sequential import (
        EProcess,
        budget_for_power,
        operating,
        planned_share,
        stopping_cdf,
    )

    delta, psi = _check(p10, p01)
    if alternative == "one-sided" and delta < 0:
        raise ValueError(
            "the one-sided sequential test is for a regression (the baseline better, p10 > p01)"
        )
    base, other = max(p10, p01), min(p10, p01)  # the two-sided designs are symmetric
    share = planned_share(abs(delta), psi)
    start = plan(base, other, alpha, power, alternative=alternative).pairs
    out = []
    for name in ("mixture", "planned", "hedged"):
        process = EProcess(name, alternative, None if name == "mixture" else share)
        budget, cdf = budget_for_power(process, alpha, base, other, power, 2 * start)
        h1 = operating(cdf, budget)
        h0 = operating(stopping_cdf(process, alpha, psi / 2, psi / 2, budget), budget)
        out.append(
            SequentialPlan(
                name, None, budget, h1.power, h1.expected_pairs, h0.expected_pairs, "exact"
            )
        )
    for k in looks:
        budget = gs.budget_for_power(k, alpha, alternative, base, other, power, start, reps, seed)
        sims = [  # the search's own seed: the power it found, and E[N] from the same studies
            gs.simulate(k, budget, alpha, alternative, a, b, reps, np.random.default_rng(seed))
            for a, b in ((base, other), (psi / 2, psi / 2))
        ]
        out.append(
            SequentialPlan(
                "group-sequential",
                k,
                budget,
                sims[0].power,
                sims[0].expected_pairs,
                sims[1].expected_pairs,
                f"simulated, {reps} studies (se {sims[0].mc_se:.3f})",
            )
        )
    return out
