"""Power planning and sequential monitoring: PROTOCOL vectors and seeded simulations."""

import numpy as np
import pytest

from evalharness.stats.mcnemar import mcnemar
from evalharness.stats.power import connor_pairs, exact_power, plan
from evalharness.stats.sequential import e_value, monitor


def test_connor_vectors():
    assert connor_pairs(0.05, 0.45) == pytest.approx(22.01, abs=0.005)
    assert int(np.ceil(connor_pairs(0.05, 0.45))) == 23
    # delta = 0.05, psi = 0.2
    assert int(np.ceil(connor_pairs(0.125, 0.075))) == 626


def test_exact_power_agrees_with_simulating_the_test():
    """Independent check: draw paired tables, run the real mcnemar(), count rejections."""
    rng = np.random.default_rng(11)
    n, p10, p01, sims = 40, 0.25, 0.05, 4000
    cells = rng.multinomial(n, [p10, p01, 1 - p10 - p01], size=sims)
    rejections = np.mean([mcnemar(int(b), int(c)).p_value < 0.05 for b, c, _ in cells])
    exact = exact_power(n, p10, p01)
    assert abs(rejections - exact) < 4 * np.sqrt(exact * (1 - exact) / sims)


def test_plan_reaches_the_power_it_reports():
    result = plan(0.05, 0.45)
    assert result.pairs >= 1 and result.exact_power >= 0.8
    assert exact_power(result.pairs, 0.05, 0.45) == result.exact_power
    assert exact_power(result.pairs - 1, 0.05, 0.45) < 0.8
    with pytest.raises(ValueError):
        plan(0.2, 0.2)


@pytest.mark.parametrize(
    "k,n,expected",
    [(10, 10, 180.43), (15, 20, 2.4045), (20, 25, 19.485), (30, 40, 23.444), (60, 100, 0.5961)],
)
def test_e_value_vectors(k, n, expected):
    assert e_value(k, n) == pytest.approx(expected, rel=5e-5)


def test_sequential_monitoring_is_valid_where_naive_peeking_is_not():
    """Under H0 (each discordant pair a fair coin), 2,000 looks: stopping at the first
    McNemar p < 0.05 rejects far too often; the e-process at 1/alpha does not."""
    rng = np.random.default_rng(12)
    sims, looks, alpha = 400, 2000, 0.05
    wins = rng.random((sims, looks)) < 0.5
    k = np.cumsum(wins, axis=1)
    n = np.arange(1, looks + 1)
    e = e_value(k, n)
    valid_rate = np.mean((e >= 1 / alpha).any(axis=1))
    # naive: exact/Yates McNemar p after every pair (chi-square approximation for speed)
    b, c = k, n - k
    x2 = np.maximum(np.abs(b - c) - 1, 0) ** 2 / n
    from scipy import stats

    naive_rate = np.mean((stats.chi2.sf(x2, 1) < alpha).any(axis=1))
    assert valid_rate <= alpha + 3 * np.sqrt(alpha * (1 - alpha) / sims)
    assert naive_rate > 0.2
    result = monitor(iter(wins[0]), alpha)
    assert result.stopped_at <= looks and result.alpha == alpha
    assert monitor([True] * 10).rejected  # 10 straight wins: E = 180 >= 20
