"""Valid sequential monitoring of a paired comparison (anytime-valid e-processes).

Re-running McNemar after every new pair and stopping at p < alpha inflates the false-positive
rate, and more so the more often it looks (an independent audit measured 0.343 over 400
looks and 0.461 over 2,000; PROTOCOL section 4 quotes 0.34). Only discordant pairs carry
evidence: with k wins of the baseline among n discordant pairs, under H0 each discordant pair
favours the baseline with probability 1/2, and under an effect with probability
q = p10 / (p10 + p01) (p10 = P(only the baseline succeeds), p01 = P(only the candidate does)).

Each design below is a likelihood ratio of Bernoulli(q) against Bernoulli(1/2), mixed over q
by a prior: a test martingale under H0, so stopping the first time E_n >= 1/alpha keeps the
type-I error below alpha at any stopping time (Ville's inequality).

* "mixture" (PROTOCOL section 4, today's default): the Beta(1/2, 1/2) prior,
  ``E_n = B(1/2 + k, 1/2 + n - k) / B(1/2, 1/2) * 2^n``. Quick to stop for any large effect,
  costly at a small planned one.
* "planned": the two-point prior at the planned share q (and 1 - q two-sided, half each),
  ``E_n = (2q)^k (2(1 - q))^(n - k)``: the fastest at the planned effect (Wald's SPRT without
  its lower boundary).
* "hedged": 0.5 mixture + 0.5 planned (a mixture of e-processes is one).

Two-sided answers "does either policy do better?"; "one-sided" answers the gate's default
question for ``--require no-regression``, "is the baseline better?" (a regression), with the
prior restricted to q > 1/2: for the mixture the Beta(1/2, 1/2) prior truncated to (1/2, 1)
and renormalised,

    E_n = 2 * 2^n * B(1/2 + k, 1/2 + n - k) / B(1/2, 1/2) * P(Q > 1/2),
    Q ~ Beta(1/2 + k, 1/2 + n - k),

and for the planned design its q > 1/2 side alone. Each of its components is a supermartingale
under every q <= 1/2 (E[(2q')^X (2(1 - q'))^(1 - X)] = 1 + (2q' - 1)(2q - 1) <= 1 for q' > 1/2),
so the one-sided test holds its level for the composite null "the candidate is not worse".

`stopping_cdf` computes a design's operating characteristics exactly (dynamic programming over
the discordant pairs, then the binomial number of discordant pairs among the trial pairs);
the group-sequential alternative is in `stats.group_sequential`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from scipy import stats
from scipy.special import betainc, betaln

DESIGNS = ("mixture", "planned", "hedged")
ALTERNATIVES = ("two-sided", "one-sided")  # the gate's words; one-sided: the baseline better


def _log_mixture(k: np.ndarray, n: np.ndarray) -> np.ndarray:
    return betaln(0.5 + k, 0.5 + n - k) - betaln(0.5, 0.5) + n * math.log(2)


def _float(out: np.ndarray) -> np.ndarray | float:
    return float(out) if out.ndim == 0 else out


def e_value(k: int | np.ndarray, n: int | np.ndarray) -> np.ndarray | float:
    """E_n of the two-sided Beta(1/2, 1/2) mixture for k wins of one side among n discordant
    pairs (arrays broadcast)."""
    k_arr, n_arr = np.asarray(k, dtype=float), np.asarray(n, dtype=float)
    return _float(np.exp(_log_mixture(k_arr, n_arr)))


def log_e_mixture(k: np.ndarray, n: np.ndarray, alternative: str = "two-sided") -> np.ndarray:
    """log E_n of the Beta(1/2, 1/2) mixture; k = the baseline's wins among n discordant pairs.
    "one-sided": the prior truncated to q > 1/2 (see the module doc)."""
    log_e = _log_mixture(k, n)
    if alternative == "two-sided":
        return log_e
    with np.errstate(divide="ignore"):  # P(Q > 1/2) underflows to 0 when the candidate leads
        return log_e + math.log(2) + np.log(betainc(0.5 + n - k, 0.5 + k, 0.5))


def log_e_planned(
    k: np.ndarray, n: np.ndarray, share: float, alternative: str = "two-sided"
) -> np.ndarray:
    """log E_n of the two-point design at the planned share q = P(the baseline wins | a
    discordant pair): one-sided ``k log 2q + (n - k) log 2(1 - q)``; two-sided the average of
    the q and 1 - q versions."""
    up = k * math.log(2 * share) + (n - k) * math.log(2 * (1 - share))
    if alternative == "one-sided":
        return up
    down = k * math.log(2 * (1 - share)) + (n - k) * math.log(2 * share)
    return np.logaddexp(up, down) - math.log(2)


@dataclass(frozen=True)
class EProcess:
    """One anytime-valid design: its name (DESIGNS), sidedness (ALTERNATIVES) and, for
    "planned" and "hedged", the planned share q = P(the baseline wins | discordant) > 1/2."""

    design: str = "mixture"
    alternative: str = "two-sided"
    share: float | None = None

    def __post_init__(self) -> None:
        if self.design not in DESIGNS:
            raise ValueError(f"design must be one of {DESIGNS}, got {self.design!r}")
        if self.alternative not in ALTERNATIVES:
            raise ValueError(f"alternative must be one of {ALTERNATIVES}, got {self.alternative!r}")
        if (self.share is None) != (self.design == "mixture"):
            need = "needs a" if self.share is None else "takes no"
            raise ValueError(f"the {self.design} design {need} planned share")
        if self.share is not None and not 0.5 < self.share < 1:
            raise ValueError(f"the planned share must be in (1/2, 1), got {self.share}")

    def log_e(self, k: int | np.ndarray, n: int | np.ndarray) -> np.ndarray:
        """log E_n for k baseline wins among n discordant pairs (arrays broadcast)."""
        k_arr, n_arr = np.asarray(k, dtype=float), np.asarray(n, dtype=float)
        if self.design == "mixture":
            return log_e_mixture(k_arr, n_arr, self.alternative)
        assert self.share is not None
        planned = log_e_planned(k_arr, n_arr, self.share, self.alternative)
        if self.design == "planned":
            return planned
        return np.logaddexp(log_e_mixture(k_arr, n_arr, self.alternative), planned) - math.log(2)

    def e(self, k: int | np.ndarray, n: int | np.ndarray) -> np.ndarray | float:
        """E_n for k baseline wins among n discordant pairs."""
        return _float(np.exp(self.log_e(k, n)))


def planned_share(gap: float, discordance: float) -> float:
    """q = p10 / (p10 + p01) for a planned gap p10 - p01 (the baseline better) and discordance
    psi = p10 + p01: q = (psi + gap) / (2 psi)."""
    if not 0 < gap < discordance <= 1:
        raise ValueError(
            f"the planned gap must be in (0, discordance) and the discordance in (0, 1], got"
            f" gap {gap}, discordance {discordance}"
        )
    return (discordance + gap) / (2 * discordance)


def crossing_probabilities(
    process: EProcess, alpha: float, share: float, discordant: int
) -> np.ndarray:
    """P(E first reaches 1/alpha at the j-th discordant pair), j = 0..`discordant` (index 0 is
    0), when each discordant pair favours the baseline with probability `share`: exact, by
    dynamic programming over the baseline's wins of the paths not yet stopped."""
    out = np.zeros(discordant + 1)
    alive = np.ones(1)  # P(k wins and not stopped), k = 0..d
    threshold = -math.log(alpha)
    for d in range(1, discordant + 1):
        step = np.zeros(d + 1)
        step[1:] += alive * share
        step[:-1] += alive * (1 - share)
        hit = process.log_e(np.arange(d + 1), d) >= threshold - 1e-12
        out[d] = step[hit].sum()
        step[hit] = 0.0
        alive = step
    return out


def stopping_cdf(
    process: EProcess, alpha: float, p10: float, p01: float, horizon: int
) -> np.ndarray:
    """P(the design rejects within t trial pairs), t = 0..horizon, when a pair is discordant
    with probability psi = p10 + p01 and favours the baseline with p10 / psi: the crossing
    index J of `crossing_probabilities`, and P(Bin(t, psi) >= j) that the j-th discordant pair
    has arrived by pair t. Exact (to float rounding)."""
    psi = p10 + p01
    if not 0 < psi <= 1:
        raise ValueError(f"need 0 < p10 + p01 <= 1, got {p10}, {p01}")
    most = min(horizon, int(horizon * psi + 8 * math.sqrt(horizon * psi * (1 - psi)) + 20))
    jumps = crossing_probabilities(process, alpha, p10 / psi, most)
    j = np.flatnonzero(jumps > 1e-16)
    t = np.arange(horizon + 1)
    if not len(j):
        return np.zeros(horizon + 1)
    arrived = stats.binom.sf(j[None, :] - 1, t[:, None], psi)  # P(Bin(t, psi) >= j)
    return np.asarray(arrived @ jumps[j], dtype=float)


@dataclass(frozen=True)
class Operating:
    """A design's operating characteristics at a budget of `budget` trial pairs: P(reject)
    and the expected number of pairs fed, E[min(T, budget)]."""

    budget: int
    power: float
    expected_pairs: float


def operating(cdf: np.ndarray, budget: int) -> Operating:
    """From `stopping_cdf` (horizon >= budget): power P(T <= budget) and E[min(T, budget)] =
    sum over t < budget of P(T > t)."""
    return Operating(budget, float(cdf[budget]), float(np.sum(1 - cdf[:budget])))


def budget_for_power(
    process: EProcess, alpha: float, p10: float, p01: float, power: float, start: int
) -> tuple[int, np.ndarray]:
    """The smallest budget (trial pairs) at which the design rejects with probability `power`
    under (p10, p01), searched over horizons doubling from `start`; and its `stopping_cdf`."""
    horizon = max(1, start)
    while horizon <= 10**6:
        cdf = stopping_cdf(process, alpha, p10, p01, horizon)
        reached = np.flatnonzero(cdf >= power)
        if len(reached):
            return int(reached[0]), cdf
        horizon *= 2
    raise ValueError(f"no budget up to 10^6 pairs reaches power {power}")


@dataclass(frozen=True)
class SequentialResult:
    """rejected: E reached 1/alpha. stopped_at: the number of discordant pairs seen when it did
    (or all of them). e_value: E at that point. wins_a: k at that point."""

    rejected: bool
    stopped_at: int
    e_value: float
    wins_a: int
    alpha: float


def monitor(
    discordant: Iterable[bool], alpha: float = 0.05, process: EProcess | None = None
) -> SequentialResult:
    """Feed discordant pairs in arrival order (True = A won, False = B won); stop at the first
    E_n >= 1/alpha (the two-sided mixture unless `process`; one-sided: A is the baseline).
    Concordant pairs carry no information and are not passed."""
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    process = process or EProcess()
    k = n = 0
    e = 1.0
    for a_won in discordant:
        n += 1
        k += bool(a_won)
        e = float(process.e(k, n))
        if e >= 1 / alpha:
            return SequentialResult(True, n, e, k, alpha)
    return SequentialResult(False, n, e, k, alpha)
