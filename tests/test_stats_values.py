"""Numbers, not presence: every value a user reads from the gate, the pooled clustered tests,
the one-sided McNemar variants, the cluster-robust difference, the planner and the sequential
monitor, checked against a reference computed here (plain enumeration, published formulas,
scipy, statsmodels), each chosen so that a plausible bug changes the value (issue 29: these
bugs survived the suite before)."""

from __future__ import annotations

import json
import math
import re
from itertools import product

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from evalharness.compare import Pairing, TableOptions, compare_pairing
from evalharness.gate import decide
from evalharness.stats.design import Effect, power

# -- references written here -----------------------------------------------------------------


def flip_counts(d: list[int]) -> dict[int, int]:
    """How many of the 2^K sign vectors give each value of sum eps_k d_k (exact integers)."""
    counts = {0: 1}
    for v in d:
        nxt: dict[int, int] = {}
        for s, n in counts.items():
            for t in (s + v, s - v):
                nxt[t] = nxt.get(t, 0) + n
        counts = nxt
    return counts


def flip_p(d: list[int], alternative: str) -> float:
    counts = flip_counts(d)
    total, observed = 2 ** len(d), sum(d)
    if alternative == "greater":
        hits = sum(n for s, n in counts.items() if s >= observed)
    elif alternative == "less":
        hits = sum(n for s, n in counts.items() if s <= observed)
    else:
        hits = sum(n for s, n in counts.items() if abs(s) >= abs(observed))
    return hits / total


def pairing(rows: list[tuple[str, int, bool, bool]], tasks: tuple[str, ...]) -> Pairing:
    """A Pairing of (task, episode, success_base, success_other) rows."""
    frame = pd.DataFrame(
        {
            "key": [f"{t}/{e}/{i}" for i, (t, e, _, _) in enumerate(rows)],
            "task": [r[0] for r in rows],
            "episode": [r[1] for r in rows],
            "trial": list(range(len(rows))),
            "success_base": [r[2] for r in rows],
            "success_other": [r[3] for r in rows],
        }
    )
    return Pairing(frame, tasks)


def p_of(reason: str) -> float:
    """The p value a check prints (4 significant digits)."""
    return float(re.search(r"\bp(?:_holm)?=([0-9.e+-]+)", reason).group(1))


def scene_outcomes(k: int, t: int, rate_a: float, rate_b: float, seed: int):
    """Per-scene outcomes of two policies with scene-level rates around rate_a / rate_b."""
    rng = np.random.default_rng(seed)
    pa = np.clip(rng.beta(2, 2, size=k) * 2 * rate_a, 0, 1)
    pb = np.clip(pa - (rate_a - rate_b), 0, 1)
    u = rng.random((k, t))
    return u < pa[:, None], rng.random((k, t)) < pb[:, None]


# -- the population gate: direction and value ---------------------------------------------------


def test_population_gate_fails_a_regression_and_passes_its_mirror():
    """40 scenes x 6 trials, the candidate far worse: `gate --inference population` must fail
    with the one-sided sign-flip p of "baseline better" (enumerated here), pass the mirror image
    (the candidate better), and show the improvement under --require improvement."""
    k, t = 40, 6
    ya, yb = scene_outcomes(k, t, 0.42, 0.12, seed=4)
    rate_a, rate_b = ya.mean(), yb.mean()
    assert rate_a - rate_b > 0.2  # a large regression: no gate may pass it
    rows = [("reach-v3", e, bool(ya[e, i]), bool(yb[e, i])) for e in range(k) for i in range(t)]
    mirror = [(task, e, b, a) for task, e, a, b in rows]
    d = [int((ya[e] & ~yb[e]).sum() - (~ya[e] & yb[e]).sum()) for e in range(k)]
    nonzero = [v for v in d if v]
    opts = TableOptions(inference="population")

    regression = decide(compare_pairing(pairing(rows, ("reach-v3",)), opts=opts), 0.05)
    pooled = next(c for c in regression.checks if c.name == "pooled")
    assert not regression.passed and "significant regression" in pooled.reason
    assert p_of(pooled.reason) == pytest.approx(flip_p(nonzero, "greater"), rel=1e-3)
    assert p_of(pooled.reason) < 1e-4

    better = compare_pairing(pairing(mirror, ("reach-v3",)), opts=opts)
    passed = decide(better, 0.05)
    assert passed.passed
    check = next(c for c in passed.checks if c.name == "pooled")
    # H1 "baseline better" is tested: with the candidate far better its p is near 1
    assert p_of(check.reason) == pytest.approx(flip_p([-v for v in nonzero], "greater"), rel=1e-3)
    assert p_of(check.reason) > 0.99
    shown = decide(better, 0.05, require="improvement")
    assert shown.passed and "significant improvement" in shown.summary
    assert not decide(compare_pairing(pairing(rows, ("reach-v3",)), opts=opts), 0.05,
                      require="improvement").passed  # fmt: skip
    # the two-sided rule: the same table, |sum| enumerated
    two = decide(compare_pairing(pairing(rows, ("reach-v3",)), opts=opts), 0.05,
                 alternative="two-sided")  # fmt: skip
    assert not two.passed
    pooled = next(c for c in two.checks if c.name == "pooled")
    assert p_of(pooled.reason) == pytest.approx(flip_p(nonzero, "two-sided"), rel=1e-3)


# -- pooled clustered tests: the clusters are (task, episode) -----------------------------------


def test_pooled_clustered_tests_use_task_and_episode_as_the_scene():
    """Two tasks with the same episode numbers: scene (reach, 0) is not scene (push, 0). The
    pooled Obuchowski, Durkalski and sign-flip p values are computed here from the published
    formulas over the 2 x 6 scenes; merging the tasks' episodes gives other values (checked, so
    that the test can tell the two apart)."""
    rng = np.random.default_rng(7)
    tasks = ("reach-v3", "push-v3")
    rows = []
    for task, shift in zip(tasks, (0.35, -0.25), strict=True):
        for e in range(6):
            pa = rng.uniform(0.3, 0.7)
            pb = float(np.clip(pa - shift + rng.normal(0, 0.1), 0, 1))
            for _ in range(8):
                rows.append((task, e, bool(rng.random() < pa), bool(rng.random() < pb)))

    def per_scene(key):
        b, c, n = {}, {}, {}
        for r in rows:
            s = key(r)
            b[s] = b.get(s, 0) + (r[2] and not r[3])
            c[s] = c.get(s, 0) + (r[3] and not r[2])
            n[s] = n.get(s, 0) + 1
        return [(b[s], c[s], n[s]) for s in b]

    def references(scenes):
        d = np.array([b - c for b, c, _ in scenes], dtype=float)
        k = len(d)
        x2_o = (k - 1) / k * d.sum() ** 2 / (d**2).sum()
        r = d / np.array([n for *_, n in scenes], dtype=float)
        x2_d = r.sum() ** 2 / (r**2).sum()
        return {
            "obuchowski": stats.chi2.sf(x2_o, 1),
            "durkalski": stats.chi2.sf(x2_d, 1),
            "sign-flip": flip_p([int(v) for v in d if v], "two-sided"),
        }

    right = references(per_scene(lambda r: (r[0], r[1])))
    merged = references(per_scene(lambda r: r[1]))
    pooled = compare_pairing(pairing(rows, tasks)).pooled
    assert pooled.n_clusters == 12
    for method, p in right.items():
        assert pooled.clustered_p(method) == pytest.approx(p, rel=1e-9), method
        assert abs(merged[method] - p) > 0.01, method  # the data tell the two apart
    assert pooled.p_clustered == pytest.approx(right["obuchowski"], rel=1e-9)
    per_task = {t.task: t for t in compare_pairing(pairing(rows, tasks)).tasks}
    assert per_task["push-v3"].n_clusters == 6


# -- one-sided McNemar: every method against its formula -----------------------------------------


@pytest.mark.parametrize(("b", "c"), [(9, 3), (3, 9), (14, 5), (6, 6), (30, 18), (1, 0)])
def test_one_sided_mid_p_and_chi_square_match_their_formulas(b, c):
    """mid-p: P(X > b) + P(X = b) / 2 with X ~ Bin(b + c, 1/2) for H1 b > c (Fagerland et al.
    2013); chi-square: P(Z >= (b - c) / sqrt(b + c)), no continuity correction. The gate's
    `--method midp|chi2` one-sided p values are these."""
    from evalharness.stats.mcnemar import mcnemar_one_sided

    n = b + c
    midp = stats.binom.sf(b, n, 0.5) + 0.5 * stats.binom.pmf(b, n, 0.5)
    midp_less = stats.binom.cdf(b - 1, n, 0.5) + 0.5 * stats.binom.pmf(b, n, 0.5)
    z = (b - c) / math.sqrt(n)
    got = {m: mcnemar_one_sided(b, c, "greater", m) for m in ("midp", "chi2")}
    assert got["midp"].p_value == pytest.approx(midp, rel=1e-12)
    assert got["chi2"].p_value == pytest.approx(stats.norm.sf(z), rel=1e-12)
    assert mcnemar_one_sided(b, c, "less", "midp").p_value == pytest.approx(midp_less, rel=1e-12)
    assert mcnemar_one_sided(b, c, "less", "chi2").p_value == pytest.approx(
        stats.norm.cdf(z), rel=1e-12
    )


def test_gate_method_midp_and_chi2_report_the_one_sided_p():
    """Through the gate: 14 pairs for the baseline alone, 5 for the candidate alone."""
    rows = [("reach-v3", i // 5, True, False) for i in range(14)]
    rows += [("reach-v3", i // 5, False, True) for i in range(5)]
    rows += [("reach-v3", i // 5, True, True) for i in range(11)]
    n = 19
    expected = {
        "midp": stats.binom.sf(14, n, 0.5) + 0.5 * stats.binom.pmf(14, n, 0.5),
        "chi2": stats.norm.sf(9 / math.sqrt(n)),
        "exact": stats.binom.sf(13, n, 0.5),
    }
    for method, p in expected.items():
        opts = TableOptions(method=method, clustered=False)
        decision = decide(compare_pairing(pairing(rows, ("reach-v3",)), opts=opts), 0.05)
        pooled = next(c for c in decision.checks if c.name == "pooled")
        assert p_of(pooled.reason) == pytest.approx(p, rel=1e-3), method  # printed to 4 digits
        assert decision.passed == bool(p >= 0.05), method


# -- the cluster-robust difference: its width ---------------------------------------------------


def test_cluster_robust_difference_matches_statsmodels_cluster_ols():
    """The CR1 interval of the paired difference is the OLS intercept of the per-trial
    differences with statsmodels' cluster-robust covariance (G/(G-1) correction), t with G - 1
    degrees of freedom: an independent implementation, to 1e-10."""
    import statsmodels.api as sm

    from evalharness.stats.clustered import cluster_robust, cluster_robust_difference

    rng = np.random.default_rng(11)
    k = 25
    n = rng.integers(3, 9, size=k)
    scene = np.repeat(np.arange(k), n)
    pa = rng.uniform(0.2, 0.8, size=k)
    ya = rng.random(scene.size) < pa[scene]
    yb = rng.random(scene.size) < np.clip(pa[scene] + 0.1, 0, 1)
    q = stats.t.ppf(0.975, k - 1)
    for y, got in (
        (yb.astype(float) - ya, cluster_robust_difference(
            np.bincount(scene, ya), np.bincount(scene, yb), n)),
        (ya.astype(float), cluster_robust(np.bincount(scene, ya), n)),
    ):  # fmt: skip
        fit = sm.OLS(y, np.ones(len(y))).fit(cov_type="cluster", cov_kwds={"groups": scene})
        est, se = float(fit.params[0]), float(fit.bse[0])
        assert got[0] == pytest.approx(est, abs=1e-12)
        assert got[1] == pytest.approx(est - q * se, abs=1e-10)
        assert got[2] == pytest.approx(est + q * se, abs=1e-10)


# -- the planner's population test ----------------------------------------------------------------


def test_the_planners_sign_flip_is_the_harness_test():
    """The planner simulates the harness's own two-sided sign-flip: up to 16 scenes its p values
    equal `clustered.sign_flip` exactly; above, its random flips stay within Monte Carlo error of
    the exact p."""
    from evalharness.stats.clustered import sign_flip
    from evalharness.stats.design import _sign_flip_p

    rng = np.random.default_rng(5)
    for k in (6, 12, 16):
        d = rng.integers(-3, 4, size=(40, k))
        d[:, 0] = np.abs(d[:, 0]) + 1  # some lean, none all zero
        got = _sign_flip_p(d.astype(float), rng, 1000)
        want = [sign_flip(np.maximum(r, 0), np.maximum(-r, 0)).p_value for r in d]
        np.testing.assert_allclose(got, want, rtol=1e-12)
    d = rng.integers(-2, 3, size=(40, 30)) + (rng.random((40, 1)) < 0.5)
    resamples = 4000
    got = _sign_flip_p(d.astype(float), rng, resamples)
    want = np.array([sign_flip(np.maximum(r, 0), np.maximum(-r, 0)).p_value for r in d])
    tolerance = 4 * np.sqrt(want * (1 - want) / resamples) + 2 / resamples
    assert np.all(np.abs(got - want) <= tolerance)


def test_the_planners_population_level_is_alpha_two_sided():
    """No difference between the policies (the population null): the planned population test
    rejects at most alpha (+3 MC se) and not far below it; a one-sided test would double it."""
    from evalharness.stats.design import Effect, power

    for scenes in (12, 30):
        level = power(Effect(0.5, 0.5, dispersion=0.2), scenes, 6, "population", sims=4000,
                      seed=3)  # fmt: skip
        se = math.sqrt(0.05 * 0.95 / 4000)
        assert 0.025 <= level.power <= 0.05 + 3 * se, (scenes, level.power)


# -- the sequential monitor: errors carry no evidence -------------------------------------------


def e_reference(k: int, n: int) -> float:
    """The Beta(1/2, 1/2) mixture likelihood ratio, from its formula (lgamma)."""

    def log_beta(a: float, b: float) -> float:
        return math.lgamma(a) + math.lgamma(b) - math.lgamma(a + b)

    return math.exp(log_beta(0.5 + k, 0.5 + n - k) - log_beta(0.5, 0.5) + n * math.log(2))


@pytest.mark.parametrize("status", ["error", "timeout"])
def test_the_sequential_monitor_skips_error_and_timeout_pairs(status):
    """A candidate whose every other trial is an error (or timeout) while the baseline succeeds:
    those pairs are excluded, not baseline wins; the e-process moves only on the real
    discordant pairs, to the value of its formula."""
    from evalharness.sequential import SequentialMonitor

    keys = [f"k{i}" for i in range(60)]
    baseline = {k: ("ok", True) for k in keys}
    monitor = SequentialMonitor(keys, baseline, 0.05, None, "base.mcap", "sha256:x")
    decision = None
    for i, key in enumerate(keys):
        # odd trials fail on the infrastructure; of the real pairs the candidate fails 1 in 10
        decision = monitor.add(key, status, False) if i % 2 else monitor.add(key, "ok", i % 20 != 0)
    assert decision is not None
    assert decision["excluded"] == 30 and decision["discordant"] == 3
    assert decision["baseline_wins"] == 3
    assert decision["decision"] == "completed"
    assert decision["e_value"] == pytest.approx(e_reference(3, 3), rel=1e-12)
    # and on the baseline's side
    monitor = SequentialMonitor(keys, {k: (status, False) for k in keys}, 0.05, None, "b", "d")
    for key in keys:
        decision = monitor.add(key, "ok", True)
    assert decision["discordant"] == 0 and decision["excluded"] == 60
    assert decision["e_value"] == 1.0


def test_the_e_value_matches_its_formula_and_rejects_on_the_right_side():
    from evalharness.sequential import SequentialMonitor
    from evalharness.stats.sequential import e_value

    for k, n in product((0, 3, 10, 17), (17, 25, 40)):
        if k <= n:
            assert e_value(k, n) == pytest.approx(e_reference(k, n), rel=1e-10)
    keys = [f"k{i}" for i in range(40)]
    monitor = SequentialMonitor(keys, {k: ("ok", True) for k in keys}, 0.05, None, "b", "d")
    decision = None
    for key in keys:
        decision = monitor.add(key, "ok", False)
        if decision:
            break
    # all discordant pairs favour the baseline: E first reaches 20 at the smallest such n
    first = next(n for n in range(1, 41) if e_reference(n, n) >= 20)
    assert decision["decision"] == "rejected" and decision["direction"] == "baseline better"
    assert decision["discordant"] == first


def test_the_sequential_budget_stops_at_exactly_max_trials():
    """--max-trials N: the decision comes after exactly N trials fed, errors included (a
    mutant that counted two per trial, or stopped one late, survived the suite)."""
    from evalharness.sequential import SequentialMonitor

    keys = [f"k{i}" for i in range(30)]
    baseline = {k: ("ok", i % 2 == 0) for i, k in enumerate(keys)}
    monitor = SequentialMonitor(keys, baseline, 0.05, 10, "b", "d")
    decisions = [
        monitor.add(k, "error" if i == 3 else "ok", i % 3 == 0) for i, k in enumerate(keys)
    ]
    first = next(i for i, d in enumerate(decisions) if d is not None)
    assert first == 9  # the tenth trial
    decision = decisions[first]
    assert decision["decision"] == "budget" and decision["trials"] == 10
    assert decision["excluded"] == 1
    pairs = [(i % 2 == 0, i % 3 == 0) for i in range(10) if i != 3]
    assert decision["discordant"] == sum(a != b for a, b in pairs)
    assert decision["baseline_wins"] == sum(a and not b for a, b in pairs)


def test_the_sign_flips_far_tail_keeps_its_relative_accuracy():
    """Beyond 16 scenes the p value comes from a convolution whose round-off is ~1e-15; a tail
    far below that must still be right (the audit's K = 3000: 1.17e-15 against ~1e-53).
    Checked against scipy's binomial tail and an exact big-integer count of sign patterns."""
    from fractions import Fraction

    from scipy.stats import binom

    from evalharness.stats.clustered import sign_flip

    b = np.ones(3000, int)
    c = np.zeros(3000, int)
    b[:1000], c[:1000] = 0, 1  # D = +1 in 2000 scenes, -1 in 1000: sum 1000
    got = sign_flip(b, c).p_value
    assert got == pytest.approx(2 * binom.sf(1999, 3000, 0.5), rel=1e-9, abs=0)
    assert got < 1e-70
    # mixed sizes: D = +1 x 150, +2 x 30, -1 x 20 (sum 190), one-sided and two-sided
    d = [1] * 150 + [2] * 30 + [-1] * 20
    counts = {0: 1}  # number of sign patterns giving each sum, exactly
    for v in d:
        nxt: dict[int, int] = {}
        for total, ways in counts.items():
            for s in (total + abs(v), total - abs(v)):
                nxt[s] = nxt.get(s, 0) + ways
        counts = nxt
    observed = sum(d)
    patterns = 2 ** len(d)
    two = Fraction(sum(w for s, w in counts.items() if abs(s) >= observed), patterns)
    one = Fraction(sum(w for s, w in counts.items() if s >= observed), patterns)
    bb = [max(v, 0) for v in d]
    cc = [max(-v, 0) for v in d]
    assert sign_flip(bb, cc).p_value == pytest.approx(float(two), rel=1e-9, abs=0)
    assert sign_flip(bb, cc, alternative="greater").p_value == pytest.approx(
        float(one), rel=1e-9, abs=0
    )
    assert float(two) < 1e-30
    # large enough for the FFT: |D| = 1 in 1000 scenes (700 positive), |D| = 2 in 1000 (650
    # positive); sum 1000. P(S >= 1000) by conditioning on the |D| = 2 binomial (scipy's log
    # tails), doubled: the distribution is symmetric
    from scipy.special import logsumexp

    d = [1] * 700 + [-1] * 300 + [2] * 650 + [-2] * 350
    x2 = np.arange(1001)
    s2 = 2 * (2 * x2 - 1000)
    need = np.ceil((2000 - s2) / 2).astype(int)  # X1 >= need
    log_tail = logsumexp(binom.logpmf(x2, 1000, 0.5) + binom.logsf(need - 1, 1000, 0.5))
    want = 2 * np.exp(log_tail)
    bb = [max(v, 0) for v in d]
    cc = [max(-v, 0) for v in d]
    assert sign_flip(bb, cc).p_value == pytest.approx(want, rel=1e-6, abs=0)
    assert want < 1e-40


def test_an_underflowed_p_is_printed_as_below_1e_300_not_as_zero():
    """1600 pairs, all won by the baseline: McNemar's p (Yates' chi-square 1598 on 1 df) is
    about 1e-348, below a double's range (0.0 in floating point, never 0 in fact); every
    printed form says < 1e-300."""
    from evalharness.report.cells import fmt_p
    from evalharness.report.compare import _row

    rows = [("reach-v3", i // 10, True, False) for i in range(1600)]
    comparison = compare_pairing(pairing(rows, ("reach-v3",)), opts=TableOptions(clustered=False))
    assert comparison.pooled.p_value == 0.0  # the underflow this guards against
    assert fmt_p(comparison.pooled.p_value) == "< 1e-300"
    decision = decide(comparison, 0.05)
    assert decision.verdict == "FAIL" and "p < 1e-300" in decision.summary
    assert "0.00e+00" not in decision.summary
    cells = _row(comparison.pooled, 0.05, pooled=True)  # the table row compare prints
    assert "< 1e-300" in cells and "0.00e+00" not in cells


def test_cluster_robust_with_one_cluster_or_none_is_as_documented():
    from evalharness.stats.clustered import cluster_robust

    assert cluster_robust([3], [5]) == (0.6, 0.0, 1.0)  # one scene: no variance to bound it
    estimate, low, high = cluster_robust([], [])
    assert math.isnan(estimate) and (low, high) == (0.0, 1.0)


def _independent_scene_power(rate_a, rate_b, phi, sd, disc, k, t, sims, seed):
    """The plan's scene model simulated from its description alone (README / module doc):
    Beta scenes, a shift solved so that E[pB_k] = rate_b (bisection on a sample of our own),
    a shared uniform with the probability that makes E[P(A != B)] = disc; the pooled McNemar
    (exact below 25 discordant pairs, Yates above), two-sided. Returns power, mean rates,
    discordance."""
    rng = np.random.default_rng(seed)
    conc = 1 / phi - 1
    big = rng.beta(rate_a * conc, (1 - rate_a) * conc, 400_000)
    noise = rng.normal(0, sd, big.size)
    lo, hi = -1.0, 1.0
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if np.clip(big + mid + noise, 0, 1).mean() < rate_b else (lo, mid)
    shift = (lo + hi) / 2
    pb_big = np.clip(big + shift + noise, 0, 1)
    together = np.abs(big - pb_big).mean()
    apart = (big * (1 - pb_big) + pb_big * (1 - big)).mean()
    rho = 0.0 if disc is None else (apart - disc) / (apart - together)
    rejected, wins, disagree = 0, np.zeros(2), 0
    for _ in range(sims):
        pa = rng.beta(rate_a * conc, (1 - rate_a) * conc, k)
        pb = np.clip(pa + shift + rng.normal(0, sd, k), 0, 1)
        u = rng.random((k, t))
        v = np.where(rng.random((k, t)) < rho, u, rng.random((k, t)))
        ya, yb = u < pa[:, None], v < pb[:, None]
        b, c = int((ya & ~yb).sum()), int((~ya & yb).sum())
        if b + c < 25:
            p = stats.binomtest(min(b, c), b + c, 0.5).pvalue if b + c else 1.0
        else:
            p = stats.chi2.sf((abs(b - c) - 1) ** 2 / (b + c), 1)
        rejected += p < 0.05
        wins += ya.sum(), yb.sum()
        disagree += b + c
    n = sims * k * t
    return rejected / sims, wins / n, disagree / n


@pytest.mark.parametrize(
    "rates, phi, sd, disc, k, t",
    [((0.85, 0.90), 0.3, 0.1, None, 40, 15), ((0.7, 0.8), 0.2, 0.05, 0.15, 20, 10),
     ((0.5, 0.6), 0.4, 0.0, 0.2, 30, 4)],
)  # fmt: skip
def test_the_plan_simulates_the_gap_and_discordance_it_prints(rates, phi, sd, disc, k, t):
    """Near 0 and 1 the clip shrank the simulated gap (0.85 -> 0.90: +0.016 instead of
    +0.05), and the discordance was solved at the mean rates (0.146 simulated for 0.2
    requested): the simulated means and discordance must be the planned ones, and the power
    the one an independent simulation of the stated model gives."""
    effect = Effect(rates[0], rates[1], phi, sd, disc)
    got = power(effect, k, t, "scenes", sims=2000, seed=4)
    assert got.simulated_rate_a == pytest.approx(rates[0], abs=0.005)
    assert got.simulated_rate_b == pytest.approx(rates[1], abs=0.005)
    if disc is not None:
        assert got.simulated_discordance == pytest.approx(disc, abs=0.004)
    want, means, disagree = _independent_scene_power(*rates, phi, sd, disc, k, t, 2000, 11)
    assert means == pytest.approx(rates, abs=0.005)
    assert got.simulated_discordance == pytest.approx(disagree, abs=0.004)
    se = math.hypot(got.mc_se, math.sqrt(want * (1 - want) / 2000))
    assert abs(got.power - want) < 4 * se, (got.power, want)


def test_the_one_sided_plan_is_the_power_of_the_gates_test():
    """`plan --alternative one-sided`: the exact power of the one-sided test in the planned
    direction, recomputed here by enumerating (b, c) with scipy's one-sided binomial test
    (the exact method at every n), and never more pairs than two-sided."""
    from evalharness.stats.power import exact_power, plan

    p10, p01, n = 0.3, 0.05, 40
    want = 0.0
    for b in range(n + 1):
        for c in range(n + 1 - b):
            prob = stats.multinomial.pmf([b, c, n - b - c], n, [p10, p01, 1 - p10 - p01])
            if b + c and stats.binomtest(b, b + c, 0.5, alternative="greater").pvalue < 0.05:
                want += prob
    got = exact_power(n, p10, p01, 0.05, "exact", 10**6, "one-sided")
    assert got == pytest.approx(want, abs=1e-9)
    one, two = plan(p10, p01, alternative="one-sided"), plan(p10, p01)
    assert one.pairs < two.pairs and one.alternative == "one-sided"
    improvement = exact_power(n, p01, p10, 0.05, "exact", 10**6, "one-sided")
    assert improvement == pytest.approx(got, abs=1e-12)  # the mirror: the test of "less"
    # the README's example: the pairs plan prints for p10 0.05, p01 0.45, each sidedness
    from pathlib import Path

    readme = " ".join((Path(__file__).resolve().parents[1] / "README.md").read_text().split())
    one, two = plan(0.05, 0.45, alternative="one-sided"), plan(0.05, 0.45)
    assert f"{one.pairs} instead of {two.pairs} for p10 = 0.05, p01 = 0.45" in readme


def test_plan_warns_on_a_thin_pilot_and_plans_conservatively(tmp_path, cli):
    """The new user's pilot: b = 4, c = 0 gave p01 = 0 and power 1.000. The plan warns, and
    --conservative plans for the end of the gap's interval nearest 0 (less power)."""
    from helpers import SCENARIO, write_run

    text = SCENARIO.replace("episodes = 3", "episodes = 5").replace("trials = 4", "trials = 2")
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_run(a, lambda t: (True, "ok"), text)
    write_run(b, lambda t: (not (t.key.task == "reach-v3" and t.key.episode < 4 and t.key.trial == 0), "ok"), text)  # fmt: skip
    design = ["plan", "--pilot", str(a), str(b), "--scenes", "20", "--trials-per-scene", "10",
              "--inference", "scenes", "--sims", "400", "--json"]  # fmt: skip
    plain = cli(*design)
    assert plain.returncode == 0, plain.stderr
    assert "warning: the pilot has 4 discordant pairs (b=4 c=0)" in plain.stderr
    assert "on a boundary" in plain.stderr and "--conservative" in plain.stderr
    careful = cli(*design, "--conservative")
    assert careful.returncode == 0, careful.stderr
    optimistic, cautious = json.loads(plain.stdout), json.loads(careful.stdout)
    assert cautious["pilot"]["conservative_gap"] < 0  # still a regression, but a smaller one
    assert abs(cautious["pilot"]["conservative_gap"]) < 0.2  # the estimate: -4 / 20 pairs
    assert cautious["scenes"]["power"] < optimistic["scenes"]["power"]
    shown = cli("plan", "--p10", "0.3", "--p01", "0.05")
    assert "diff (candidate - baseline, as compare) = p01 - p10 = -0.2500" in shown.stdout
    refused = cli("plan", "--rates", "0.6,0.5", "--scenes", "10", "--trials-per-scene", "5",
                  "--alternative", "one-sided")  # fmt: skip
    assert refused.returncode == 2 and "planned for pairs" in refused.stderr


# -- the monitor's designs (issue 25) ------------------------------------------------------------


def _feed(monitor, baseline, candidate):
    """Feed paired outcomes in order; the first decision and the trial it came at."""
    for i, success in enumerate(candidate):
        decision = monitor.add(f"k{i}", "ok", bool(success))
        if decision is not None:
            return decision, i + 1
    return None, len(candidate)


@pytest.mark.parametrize(
    "design,alternative",
    [("planned", "one-sided"), ("hedged", "two-sided"), ("mixture", "one-sided")],
)
def test_the_monitor_runs_the_design_it_was_given_and_records_it(design, alternative):
    """The monitor stops at the first pair where the chosen e-process (checked against its own
    formula, fed the same pairs) reaches 1/alpha, and its decision records the design."""
    from evalharness.sequential import SequentialDesign, SequentialMonitor
    from evalharness.stats.sequential import EProcess

    rng = np.random.default_rng(31)
    n = 400
    base = rng.random(n) < 0.7
    cand = np.where(base, rng.random(n) < 0.8, rng.random(n) < 0.25)  # a regression
    keys = [f"k{i}" for i in range(n)]
    planned = (0.1, 0.2) if design != "mixture" else (None, None)
    chosen = SequentialDesign(design, alternative, *planned)
    monitor = SequentialMonitor(
        keys, {k: ("ok", bool(b)) for k, b in zip(keys, base, strict=True)}, 0.05, None, "b", "d",
        chosen,
    )  # fmt: skip
    decision, at = _feed(monitor, base, cand)
    process = EProcess(design, alternative, None if design == "mixture" else 0.75)
    disc = base != cand
    e = process.e(np.cumsum(base & disc), np.cumsum(disc))
    expected = int(np.flatnonzero((e >= 20) & disc)[0]) + 1
    assert decision["decision"] == "rejected" and at == expected == decision["trials"]
    assert decision["direction"] == "baseline better"
    assert decision["e_value"] == pytest.approx(e[expected - 1])
    assert decision["design"] == design and decision["alternative"] == alternative
    if design != "mixture":
        assert decision["planned_gap"] == 0.1 and decision["planned_share"] == pytest.approx(0.75)


def test_a_one_sided_monitor_never_stops_for_the_candidate():
    from evalharness.sequential import SequentialDesign, SequentialMonitor

    keys = [f"k{i}" for i in range(200)]
    baseline = {k: ("ok", False) for k in keys}  # the candidate wins every pair
    one = SequentialMonitor(
        keys, baseline, 0.05, None, "b", "d", SequentialDesign(alternative="one-sided")
    )
    decision, _ = _feed(one, [False] * 200, [True] * 200)
    assert decision["decision"] == "completed" and decision["e_value"] < 0.01
    two = SequentialMonitor(keys, baseline, 0.05, None, "b", "d")
    decision, at = _feed(two, [False] * 200, [True] * 200)
    assert decision["direction"] == "candidate better" and at < 10


def test_the_group_sequential_monitor_tests_at_its_looks_only():
    """3 looks over 60 trials (at 20, 40, 60): 12 straight baseline wins cross every bound on
    the way (Z = 3.46 at 12), but the monitor does not look there; by look 1 the candidate has
    won some back (Z below 3.71), by look 2 the regression crosses 2.51: it stops at exactly 40
    and records its looks, bounds and Z."""
    from evalharness.sequential import SequentialDesign, SequentialMonitor

    keys = [f"k{i}" for i in range(100)]
    base = [True] * 12 + [False] * 8 + [True] * 10 + [False] * 70
    cand = [False] * 12 + [True, True, True, False, False, False, False, False]
    cand += [False] * 10 + [False] * 70
    monitor = SequentialMonitor(
        keys, {k: ("ok", b) for k, b in zip(keys, base, strict=True)}, 0.05, 60, "b", "d",
        SequentialDesign("group-sequential", "two-sided", looks=3),
    )  # fmt: skip
    assert monitor.look_at == (20, 40, 60)
    decision, at = _feed(monitor, base, cand)
    assert at == 40 and decision["decision"] == "rejected" and decision["trials"] == 40
    assert decision["direction"] == "baseline better" and decision["looked"] == 2
    assert decision["z"] == pytest.approx(19 / math.sqrt(25))  # b = 22, c = 3
    assert decision["look_at"] == [20, 40, 60] and decision["bounds"][1] == pytest.approx(
        2.5114, abs=1e-3
    )
    assert decision["e_value"] is None and decision["design"] == "group-sequential"
    # no difference at any look: to the budget, exactly at the last look
    base = [i % 3 != 0 for i in range(100)]
    monitor = SequentialMonitor(
        keys, {k: ("ok", b) for k, b in zip(keys, base, strict=True)}, 0.05, 60, "b", "d",
        SequentialDesign("group-sequential", "two-sided", looks=3),
    )  # fmt: skip
    decision, at = _feed(monitor, base, [i % 4 != 0 for i in range(100)])
    assert at == 60 and decision["decision"] == "budget" and decision["looked"] == 3
    assert (decision["baseline_wins"], decision["discordant"]) == (10, 25)
    assert decision["z"] == pytest.approx(-1.0)


def test_design_options_refuse_bad_combinations():
    from evalharness.errors import EvalHarnessError
    from evalharness.sequential import SequentialDesign, design_from_options

    assert design_from_options(None, "two-sided", None, None, None, None) == SequentialDesign()
    assert design_from_options(None, "two-sided", None, None, None, 50).is_default
    bad = [
        (("planned", "two-sided", None, None, None, None), "needs the planned effect"),
        (("hedged", "two-sided", 0.1, None, None, None), "needs the planned effect"),
        (("mixture", "two-sided", 0.1, 0.2, None, None), "apply to --sequential-design planned"),
        ((None, "two-sided", 0.1, 0.2, None, None), "apply to --sequential-design planned"),
        (("planned", "two-sided", 0.3, 0.2, None, None), "below --planned-discordance"),
        ((None, "two-sided", None, None, 3, None), "give --max-trials"),
        (("hedged", "two-sided", 0.1, 0.2, 3, 100), "drop --sequential-design"),
        ((None, "one-sided", 0.1, 0.2, 3, 100), "takes its budget from --max-trials"),
        ((None, "two-sided", None, None, 9, 5), "--max-trials >= 9"),
    ]
    for args, message in bad:
        with pytest.raises(EvalHarnessError, match=message):
            design_from_options(*args)
