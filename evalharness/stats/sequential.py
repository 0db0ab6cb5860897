"""Valid sequential monitoring of a paired comparison (anytime-valid).

Re-running McNemar after every new pair and stopping at p < alpha inflates the false-positive
rate, and more so the more often it looks (an independent audit measured 0.343 over 400
looks and 0.461 over 2,000; PROTOCOL section 4 quotes 0.34). Under H0 each discordant pair
favours A with probability 1/2. With k wins of A among n discordant pairs, the Beta(1/2,
1/2)-mixture likelihood ratio

    E_n = B(1/2 + k, 1/2 + n - k) / B(1/2, 1/2) * 2^n

is a test martingale: stopping the first time E_n >= 1/alpha keeps the type-I error below alpha
at any stopping time (Ville's inequality).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from scipy.special import betaln


def e_value(k: int | np.ndarray, n: int | np.ndarray) -> np.ndarray | float:
    """E_n for k wins of A among n discordant pairs (arrays broadcast)."""
    k_arr, n_arr = np.asarray(k, dtype=float), np.asarray(n, dtype=float)
    log_e = betaln(0.5 + k_arr, 0.5 + n_arr - k_arr) - betaln(0.5, 0.5) + n_arr * math.log(2)
    out = np.exp(log_e)
    return float(out) if out.ndim == 0 else out


@dataclass(frozen=True)
class SequentialResult:
    """rejected: E reached 1/alpha. stopped_at: the number of discordant pairs seen when it did
    (or all of them). e_value: E at that point. wins_a: k at that point."""

    rejected: bool
    stopped_at: int
    e_value: float
    wins_a: int
    alpha: float


def monitor(discordant: Iterable[bool], alpha: float = 0.05) -> SequentialResult:
    """Feed discordant pairs in arrival order (True = A won, False = B won); stop at the first
    E_n >= 1/alpha. Concordant pairs carry no information and are not passed."""
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    k = n = 0
    e = 1.0
    for a_won in discordant:
        n += 1
        k += bool(a_won)
        e = float(e_value(k, n))
        if e >= 1 / alpha:
            return SequentialResult(True, n, e, k, alpha)
    return SequentialResult(False, n, e, k, alpha)
