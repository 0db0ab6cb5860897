"""Power planning and sequential monitoring: PROTOCOL vectors and seeded simulations."""

import numpy as np
import pytest

from evalharness.stats.group_sequential import look_positions, obf_bounds, spending
from evalharness.stats.group_sequential import simulate as gs_simulate
from evalharness.stats.mcnemar import mcnemar
from evalharness.stats.power import connor_pairs, exact_power, plan
from evalharness.stats.sequential import (
    EProcess,
    budget_for_power,
    e_value,
    monitor,
    operating,
    planned_share,
    stopping_cdf,
)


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


# -- the sequential designs (issue 25): closed forms, level, exact operating characteristics ----

DESIGNS = [
    EProcess(design, alternative, None if design == "mixture" else 0.75)
    for design in ("mixture", "planned", "hedged")
    for alternative in ("two-sided", "one-sided")
]


@pytest.mark.parametrize("k,n", [(0, 0), (3, 3), (7, 10), (12, 30), (25, 40), (60, 100)])
def test_one_sided_mixture_is_the_truncated_beta_prior_integrated(k, n):
    """E_n = int_{1/2}^1 (2q)^k (2(1-q))^(n-k) 2 Beta(q; 1/2, 1/2) dq, by quadrature; and the
    two-sided mixture is the same integral over (0, 1)."""
    from scipy import integrate
    from scipy.stats import beta

    def lr(q):
        return (2 * q) ** k * (2 * (1 - q)) ** (n - k) * beta.pdf(q, 0.5, 0.5)

    one = 2 * integrate.quad(lr, 0.5, 1, limit=200)[0]
    two = integrate.quad(lr, 0, 0.5, limit=200)[0] + one / 2
    assert EProcess("mixture", "one-sided").e(k, n) == pytest.approx(one, rel=1e-6)
    assert EProcess("mixture").e(k, n) == pytest.approx(two, rel=1e-6)
    assert e_value(k, n) == pytest.approx(two, rel=1e-6)


def test_planned_and_hedged_are_the_products_they_claim():
    """Brute force over one sequence: the running product of the per-pair likelihood ratios,
    both sides averaged two-sided; hedged is half mixture, half planned."""
    rng = np.random.default_rng(4)
    wins = rng.random(60) < 0.7
    q = planned_share(0.1, 0.2)
    assert q == pytest.approx(0.75)
    up = down = 1.0
    for n, won in enumerate(wins, start=1):
        up *= (q if won else 1 - q) / 0.5
        down *= (1 - q if won else q) / 0.5
        k = int(wins[:n].sum())
        assert EProcess("planned", "one-sided", q).e(k, n) == pytest.approx(up, rel=1e-10)
        assert EProcess("planned", "two-sided", q).e(k, n) == pytest.approx((up + down) / 2)
        for side in ("one-sided", "two-sided"):
            hedged = EProcess("hedged", side, q).e(k, n)
            mixed = EProcess("mixture", side).e(k, n)
            planned = EProcess("planned", side, q).e(k, n)
            assert hedged == pytest.approx((mixed + planned) / 2, rel=1e-10)


@pytest.mark.parametrize("process", DESIGNS, ids=lambda p: f"{p.design}-{p.alternative}")
def test_every_design_holds_its_level_over_many_looks(process):
    """Ville: under H0 (a fair coin per discordant pair), 1,000 looks, the rejection rate is
    <= alpha + 2 MC se; the one-sided designs also under a null where the candidate is better
    (q = 0.4, the composite null 'not worse')."""
    rng = np.random.default_rng(21)
    sims, looks, alpha = 2000, 1000, 0.05
    se = np.sqrt(alpha * (1 - alpha) / sims)
    nulls = (0.5, 0.4) if process.alternative == "one-sided" else (0.5,)
    for q in nulls:
        wins = rng.random((sims, looks)) < q
        log_e = process.log_e(np.cumsum(wins, axis=1), np.arange(1, looks + 1))
        rate = np.mean((log_e >= np.log(1 / alpha)).any(axis=1))
        assert rate <= alpha + 2 * se, (q, rate)


def test_exact_operating_characteristics_reproduce_the_audit_and_a_simulation():
    """Issue 25's audit at equal power 0.80 (two-sided, gap 0.10, discordance 0.20): max pairs,
    E[N|H1], E[N|H0] of the three e-processes, from the exact computation (the audit's were
    simulated, so within 1.5 pairs); and a seeded
    pair-level simulation of the hedged design at its budget agrees within 3 MC se."""
    gap, psi = 0.10, 0.20
    p10, p01 = (psi + gap) / 2, (psi - gap) / 2
    q = planned_share(gap, psi)
    audit = {"mixture": (267, 154, 262), "planned": (207, 128, 204), "hedged": (227, 135, 223)}
    for name, (pairs, h1, h0) in audit.items():
        process = EProcess(name, "two-sided", None if name == "mixture" else q)
        budget, cdf = budget_for_power(process, 0.05, p10, p01, 0.8, 300)
        under_h0 = operating(stopping_cdf(process, 0.05, psi / 2, psi / 2, budget), budget)
        assert budget == pairs  # the audit simulated: its E[N] carry a pair of MC error
        assert operating(cdf, budget).expected_pairs == pytest.approx(h1, abs=1.5)
        assert under_h0.expected_pairs == pytest.approx(h0, abs=1.5)
    process = EProcess("hedged", "two-sided", q)
    budget, cdf = budget_for_power(process, 0.05, p10, p01, 0.8, 300)
    exact = operating(cdf, budget)
    rng = np.random.default_rng(8)
    sims = 3000
    u = rng.random((sims, budget))
    k, n = np.cumsum(u < p10, axis=1), np.cumsum(u < psi, axis=1)
    hit = process.log_e(k, n) >= np.log(20)
    rejected = hit.any(axis=1)
    stops = np.where(rejected, hit.argmax(axis=1) + 1, budget)
    assert abs(rejected.mean() - exact.power) <= 3 * np.sqrt(0.16 / sims)
    assert abs(stops.mean() - exact.expected_pairs) <= 3 * stops.std() / np.sqrt(sims)


def test_the_one_sided_designs_stop_sooner_for_a_regression():
    """At the planned regression the one-sided version needs a smaller budget for 80 % power
    than the two-sided one, for each design."""
    p10, p01 = 0.15, 0.05
    for name in ("mixture", "planned", "hedged"):
        share = None if name == "mixture" else 0.75
        two, _ = budget_for_power(EProcess(name, "two-sided", share), 0.05, p10, p01, 0.8, 300)
        one, _ = budget_for_power(EProcess(name, "one-sided", share), 0.05, p10, p01, 0.8, 300)
        assert one < 0.9 * two, (name, one, two)


def test_designs_refuse_what_they_cannot_mean():
    with pytest.raises(ValueError, match="needs a planned share"):
        EProcess("planned")
    with pytest.raises(ValueError, match="takes no planned share"):
        EProcess("mixture", share=0.7)
    with pytest.raises(ValueError, match=r"in \(1/2, 1\)"):
        EProcess("hedged", share=0.4)
    with pytest.raises(ValueError, match="planned gap"):
        planned_share(0.3, 0.2)


# -- group-sequential: Lan-DeMets O'Brien-Fleming -----------------------------------------------


@pytest.mark.parametrize(
    "looks,published",
    [(3, (3.7103, 2.5114, 1.9930)), (5, (4.8769, 3.3569, 2.6803, 2.2898, 2.0310))],
)
def test_obf_bounds_match_the_published_values(looks, published):
    """Two-sided alpha 0.05, equally spaced looks (Lan & DeMets 1983; the values of R's
    ldbounds / gsDesign sfLDOF): within 0.001; the one-sided bounds at alpha 0.025 are the same
    to 0.001 (the lower tail barely interacts)."""
    bounds = obf_bounds(looks, 0.05)
    assert bounds == pytest.approx(published, abs=1e-3)
    assert obf_bounds(looks, 0.025, "one-sided") == pytest.approx(published, abs=1e-3)


@pytest.mark.parametrize("alternative", ["two-sided", "one-sided"])
def test_obf_bounds_spend_alpha_as_planned_on_a_brownian_motion(alternative):
    """Seeded Brownian motion at the looks: P(first crossing at look k) is the spending
    function's increment, within 4 MC se."""
    looks, alpha, sims = 4, 0.05, 400_000
    rng = np.random.default_rng(9)
    t = np.arange(1, looks + 1) / looks
    z = np.cumsum(rng.normal(size=(sims, looks)) * np.sqrt(1 / looks), axis=1) / np.sqrt(t)
    bounds = np.array(obf_bounds(looks, alpha, alternative))
    hit = (np.abs(z) if alternative == "two-sided" else z) >= bounds
    first = np.where(hit.any(axis=1), hit.argmax(axis=1), -1)
    tails = 2 if alternative == "two-sided" else 1
    planned = tails * np.diff(spending(t, alpha / tails), prepend=0)
    for k in range(looks):
        observed = np.mean(first == k)
        assert abs(observed - planned[k]) <= 4 * np.sqrt(planned[k] / sims) + 1e-4


@pytest.mark.parametrize("alternative", ["two-sided", "one-sided"])
def test_group_sequential_level_on_binomial_pairs(alternative):
    """The design as the run applies it (McNemar's Z at the looks, multinomial pairs): its level
    at no difference is within 2 MC se of alpha or below, for 3 and 5 looks (measured
    0.045-0.052 over discordances 0.1-0.46 and budgets 50-377, 40,000 studies each)."""
    rng = np.random.default_rng(10)
    sims = 20_000
    se = np.sqrt(0.05 * 0.95 / sims)
    for looks, budget, psi in ((3, 170, 0.2), (5, 175, 0.2), (3, 60, 0.1)):
        level = gs_simulate(looks, budget, 0.05, alternative, psi / 2, psi / 2, sims, rng)
        assert 0.03 <= level.power <= 0.05 + 2 * se, (looks, budget, level.power)


def test_looks_are_equally_spaced_and_end_at_the_budget():
    assert look_positions(3, 170) == (57, 114, 170)
    assert look_positions(5, 175) == (35, 70, 105, 140, 175)
    assert look_positions(1, 9) == (9,)
    with pytest.raises(ValueError):
        look_positions(4, 3)


def test_plan_sequential_gives_every_design_at_equal_power_and_recommends_hedged():
    """`plan --sequential`: each design's budget reaches the power (the e-processes exactly,
    the group-sequential ones by their own simulation), E[N] under the effect and under no
    difference as the bench measures them, and a recommendation with run options that `run`
    accepts (they parse into the design they name)."""
    import json

    from conftest import _in_process

    from evalharness.sequential import design_from_options
    from evalharness.stats.power import sequential_plans

    designs = {(d.design, d.looks): d for d in sequential_plans(0.15, 0.05, reps=4000)}
    assert designs[("hedged", None)].budget == 227 and designs[("planned", None)].budget == 207
    for d in designs.values():
        assert d.power >= 0.8 and d.expected_h1 < d.budget and d.expected_h0 <= d.budget
    assert 140 <= designs[("group-sequential", 3)].budget <= 160  # the bench: 150
    one = {d.design: d for d in sequential_plans(0.15, 0.05, alternative="one-sided", looks=())}
    assert one["hedged"].budget == 189 and one["mixture"].budget == 228
    with pytest.raises(ValueError, match="for a regression"):
        sequential_plans(0.05, 0.15, alternative="one-sided")
    proc = _in_process(
        ["plan", "--p10", "0.15", "--p01", "0.05", "--sequential", "--alternative", "one-sided",
         "--json"], None, None,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    options = out["recommended"]["run_options"]
    assert options[options.index("--max-trials") + 1] == "189"
    assert [d["design"] for d in out["sequential"]][:3] == ["mixture", "planned", "hedged"]
    given = dict(zip(options[::2], options[1::2], strict=True))
    design = design_from_options(
        given["--sequential-design"], given["--alternative"], float(given["--planned-gap"]),
        float(given["--planned-discordance"]), None, int(given["--max-trials"]),
    )  # fmt: skip
    assert design.process.share == pytest.approx(0.75) and design.alternative == "one-sided"
