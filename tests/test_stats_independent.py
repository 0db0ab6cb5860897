"""Statistics against independent implementations and simulated error rates."""

import numpy as np
import pytest
from statsmodels.stats.contingency_tables import mcnemar as sm_mcnemar
from statsmodels.stats.multitest import multipletests
from statsmodels.stats.proportion import proportion_confint

from evalharness.stats.clustered import durkalski, obuchowski, sign_flip
from evalharness.stats.intervals import clopper_pearson, tango, wilson
from evalharness.stats.mcnemar import mcnemar
from evalharness.stats.multiplicity import holm


def random_tables(n, seed):
    rng = np.random.default_rng(seed)
    scale = rng.choice([5, 30, 200, 2000], size=n)
    return rng.integers(0, scale[:, None] + 1, size=(n, 4))


def test_agrees_with_statsmodels_except_documented_edges():
    tables = random_tables(3000, seed=1)
    compared = 0
    for a, b, c, d in tables:
        table = [[a, b], [c, d]]
        ours_exact = mcnemar(b, c, "exact").p_value
        ours_yates = mcnemar(b, c, "yates")
        if b + c == 0:  # statsmodels: p = 0 or nan with the correction; we follow R (p = 1)
            assert ours_exact == 1 and ours_yates.p_value == 1
            continue
        sm_exact = sm_mcnemar(table, exact=True).pvalue
        if sm_exact == 0.0:  # statsmodels' binom.cdf underflows in the far tail; we do not
            assert ours_exact < 1e-250  # (0 only below the smallest double, 5e-324)
        else:
            assert ours_exact == pytest.approx(sm_exact, rel=1e-9, abs=1e-300)
        if b == c:  # statsmodels uses (|b-c|-1)^2 = 1 here; R (and we) clamp at 0 -> p = 1
            assert ours_yates.statistic == 0 and ours_yates.p_value == 1
            continue
        sm = sm_mcnemar(table, exact=False, correction=True)
        assert ours_yates.statistic == pytest.approx(sm.statistic, rel=1e-12)
        assert ours_yates.p_value == pytest.approx(sm.pvalue, rel=1e-9, abs=1e-300)
        sm_u = sm_mcnemar(table, exact=False, correction=False)
        assert mcnemar(b, c, "chi2").p_value == pytest.approx(sm_u.pvalue, rel=1e-9, abs=1e-300)
        compared += 1
    assert compared > 2500


def test_proportion_intervals_agree_with_statsmodels():
    rng = np.random.default_rng(2)
    for _ in range(500):
        n = int(rng.integers(1, 400))
        k = int(rng.integers(0, n + 1))
        lo, hi = proportion_confint(k, n, alpha=0.05, method="wilson")
        w = wilson(k, n)
        assert (w.low, w.high) == pytest.approx((lo, hi), abs=1e-12)
        lo, hi = proportion_confint(k, n, alpha=0.05, method="beta")
        cp = clopper_pearson(k, n)
        assert (cp.low, cp.high) == pytest.approx((lo, hi), abs=1e-9)


def test_tango_excludes_zero_exactly_when_uncorrected_mcnemar_rejects():
    for a, b, c, d in random_tables(1500, seed=3):
        if a + b + c + d == 0:
            continue
        ci = tango(a, b, c, d)
        rejects = mcnemar(b, c, "chi2").p_value < 0.05
        excludes = ci.low > 0 or ci.high < 0
        assert rejects == excludes, (a, b, c, d, ci)
        assert ci.low <= ci.estimate <= ci.high


def test_holm_matches_statsmodels():
    rng = np.random.default_rng(4)
    for _ in range(60):  # statsmodels' multipletests costs ~15 ms a call
        p = rng.uniform(0, 0.2, size=int(rng.integers(1, 12)))
        assert holm(p) == pytest.approx(list(multipletests(p, method="holm")[1]), abs=1e-12)
    assert np.isnan(holm([0.01, float("nan")])[1])


def test_clustered_formulas_on_a_hand_computed_example():
    b, c, n = [3, 0, 2, 1], [0, 1, 0, 1], [5, 5, 10, 5]
    # D = [3, -1, 2, 0]: sum 4, sum of squares 14, K = 4 -> X2 = 3/4 * 16 / 14
    assert obuchowski(b, c).statistic == pytest.approx(0.75 * 16 / 14)
    # D/n = [0.6, -0.2, 0.2, 0]: sum 0.6, squares 0.44
    assert durkalski(b, c, n).statistic == pytest.approx(0.36 / 0.44)
    # exact sign flips of [3, -1, 2, 0]: |sum| >= 4 in 2 * 2 of the 16 patterns (zero cluster
    # flips freely): {3,1,2}=6, {3,-1,2}=4 and their negatives -> 8/16
    assert sign_flip(b, c).p_value == pytest.approx(8 / 16)
    assert obuchowski([0, 0], [0, 0]).p_value == 1


def test_sign_flip_monte_carlo_is_seeded_and_close_to_exact():
    rng = np.random.default_rng(5)
    b, c = rng.integers(0, 6, size=14), rng.integers(0, 6, size=14)
    exact = sign_flip(b, c).p_value
    mc = sign_flip(b, c, seed=7, exact_up_to=0, exact=False)
    assert mc.resamples > 0 and mc == sign_flip(b, c, seed=7, exact_up_to=0, exact=False)
    assert mc.p_value == pytest.approx(exact, abs=0.02)


@pytest.mark.parametrize("alternative", ["two-sided", "greater", "less"])
def test_sign_flip_convolution_is_the_exact_enumeration(alternative):
    """Past 16 clusters the p value comes from the exact distribution of sum eps_k D_k by
    convolution; on K <= 16 it must equal brute-force enumeration of all 2^K sign patterns (an
    independent computation), and agree with random flips on a large K."""
    rng = np.random.default_rng(11)
    for k in (1, 2, 5, 9, 13, 16):
        for _ in range(5):
            b, c = rng.integers(0, 5, size=k), rng.integers(0, 5, size=k)
            enumerated = sign_flip(b, c, alternative=alternative).p_value
            convolved = sign_flip(b, c, alternative=alternative, exact_up_to=0).p_value
            assert convolved == pytest.approx(enumerated, abs=1e-12), (k, b, c)
    b, c = rng.integers(0, 4, size=300), rng.integers(0, 4, size=300)
    b[:40] += 1  # a modest effect, so that the p value is not tiny
    exact = sign_flip(b, c, alternative=alternative)
    mc = sign_flip(b, c, alternative=alternative, exact=False, resamples=40_000, seed=3)
    assert exact.resamples == 0 and exact.p_value == pytest.approx(mc.p_value, abs=0.01)
    # 10^5 scenes: exact, in well under a second, without a 10^5 x 20000 sign matrix
    b, c = rng.integers(0, 3, size=100_000), rng.integers(0, 3, size=100_000)
    big = sign_flip(b, c, alternative=alternative)
    assert 0 < big.p_value <= 1 and big.n_clusters == 100_000


def test_auto_false_positive_rate_is_controlled():
    """Both arms drawn from the same per-trial success probabilities (trials of one scene
    share a probability): the two-sided auto McNemar rejects at most alpha + MC error."""
    rng = np.random.default_rng(6)
    sims, alpha, rejections = 4000, 0.05, 0
    for _ in range(sims):
        p = np.repeat(rng.beta(0.7, 0.7, size=8), 10)  # 8 scenes x 10 trials
        a, b = rng.random(80) < p, rng.random(80) < p
        rejections += mcnemar(int(np.sum(a & ~b)), int(np.sum(~a & b))).p_value < alpha
    bound = alpha + 3 * np.sqrt(alpha * (1 - alpha) / sims)
    assert rejections / sims <= bound
