"""Statistics, second round: which question each p answers, the gate's level, errors kept apart,
far-tail accuracy, cluster-robust intervals, the variance reference. Seeded simulations state
their Monte Carlo standard error; expected values come from R, closed forms or simulation, not
from the code under test."""

import csv
import io
import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pandas as pd
import pytest
from helpers import write_run
from scipy import stats

from evalharness.compare import Pairing, TableOptions, compare_pairing
from evalharness.gate import decide
from evalharness.stats.clustered import (
    cluster_robust,
    durkalski,
    obuchowski,
    sign_flip,
    sign_flip_min_p,
)
from evalharness.stats.intervals import wilson
from evalharness.stats.mcnemar import mcnemar, mcnemar_one_sided
from evalharness.stats.power import _p_values
from evalharness.variance import VarianceRow

SCENES = """
name = "scenes"
adapter = "metaworld"
seed = 1
episodes = {episodes}
trials = {trials}
horizon = 10
[[tasks]]
name = "reach-v3"
[[tasks]]
name = "push-v3"
"""


def mc_se(p, n):
    return math.sqrt(p * (1 - p) / n)


# -- (b), (c): the far tail, against R ------------------------------------------------------


def test_far_tail_exact_and_mid_p_agree_with_r():
    # R: binom.test(21, 1136)$p.value = 5.164492823e-298; the mid-p 2.630791987e-298
    assert mcnemar(21, 1115, "exact").p_value == pytest.approx(5.164492823e-298, rel=1e-8)
    midp = mcnemar(21, 1115, "midp").p_value
    assert midp > 0 and midp == pytest.approx(2.630791987e-298, rel=1e-8)
    assert _p_values(1136, "exact", 10_000)[21] == pytest.approx(5.164492823e-298, rel=1e-8)
    assert (_p_values(1136, "midp", 10_000) >= 0).all()
    # ordinary tables are unchanged (PROTOCOL vector [[59,6],[16,80]])
    assert mcnemar(6, 16, "exact").p_value == pytest.approx(0.052479, rel=1e-4)


def test_one_sided_mcnemar_matches_r_binom_test():
    # R: binom.test(12, 15, alternative = "greater")$p.value = 0.017578125
    assert mcnemar_one_sided(12, 3, "greater", "exact").p_value == pytest.approx(0.017578125)
    # binom.test(12, 15, alternative = "less")$p.value = 0.9963074
    assert mcnemar_one_sided(12, 3, "less", "exact").p_value == pytest.approx(0.9963074, 1e-6)
    # normal approximation with continuity: pnorm((12 - 3 - 1) / sqrt(15), lower = FALSE)
    assert mcnemar_one_sided(12, 3, "greater", "yates").p_value == pytest.approx(
        stats.norm.sf(8 / math.sqrt(15))
    )


# -- (e), (f): clustered edge cases and Obuchowski's level -------------------------------------


def test_one_cluster_gives_no_clustered_evidence():
    assert durkalski([3], [0], [5]).p_value == 1.0 == obuchowski([3], [0]).p_value


def test_obuchowski_is_conservative_with_few_scenes():
    """Under the strong null the chi-square form rejects at most alpha (MC error stated)."""
    rng = np.random.default_rng(11)
    reps = 4000
    for k in (5, 10):
        rejected = 0
        for _ in range(reps):
            n = 15
            disc = rng.binomial(n, 0.3, size=k)
            b = rng.binomial(disc, 0.5)
            rejected += obuchowski(b, disc - b).p_value < 0.05
        rate = rejected / reps
        assert rate <= 0.05 + 2 * mc_se(0.05, reps), (k, rate)


# -- the two questions: levels under their own nulls, and coverage -------------------------------


def _scene_rates(rng, k, mean=0.5, conc=4.0):
    return rng.beta(mean * conc, (1 - mean) * conc, size=k)


def test_population_test_holds_its_level_where_mcnemar_does_not():
    """Scenes drawn from a population on which A and B are equal on average, but each scene
    favours one of them: McNemar (a test of these scenes) rejects far more than alpha for the
    population question; the cluster sign-flip test holds it (40 scenes)."""
    rng = np.random.default_rng(3)
    reps, k, t = 600, 40, 15
    mcn = flip = 0
    for _ in range(reps):
        pa = _scene_rates(rng, k)
        pb = _scene_rates(rng, k)  # independent draws: equal in distribution, not per scene
        ya = rng.random((k, t)) < pa[:, None]
        yb = rng.random((k, t)) < pb[:, None]
        bk, ck = (ya & ~yb).sum(1), (~ya & yb).sum(1)
        mcn += mcnemar(int(bk.sum()), int(ck.sum())).p_value < 0.05
        flip += sign_flip(bk, ck, seed=1, resamples=2000).p_value < 0.05
    se = mc_se(0.05, reps)
    assert flip / reps <= 0.05 + 3 * se
    assert mcn / reps > 0.15  # not valid for new scenes (the audit measured 0.19-0.36)


def test_mcnemar_holds_its_level_on_fixed_scenes():
    """These scenes fixed, per-scene rates differ but the two policies are equal on each
    (fixed-scene weak null with common rates): McNemar's rejection rate <= alpha."""
    rng = np.random.default_rng(4)
    reps, k, t = 2000, 40, 15
    pa = _scene_rates(rng, k)
    rejected = 0
    for _ in range(reps):
        ya = rng.random((k, t)) < pa[:, None]
        yb = rng.random((k, t)) < pa[:, None]
        rejected += mcnemar(int((ya & ~yb).sum()), int((~ya & yb).sum())).p_value < 0.05
    assert rejected / reps <= 0.05 + 2 * mc_se(0.05, reps)


def test_cluster_robust_interval_covers_the_population_rate():
    """Beta(2, 2) scenes, 15 trials each: Wilson's interval treats trials as independent draws
    from the population and covers ~2/3 of the time; the cluster-robust t interval ~95 %."""
    rng = np.random.default_rng(5)
    reps, k, t = 2000, 40, 15
    cover_cr = cover_wilson = 0
    for _ in range(reps):
        p = rng.beta(2, 2, size=k)
        y = rng.binomial(t, p)
        _, lo, hi = cluster_robust(y, np.full(k, t))
        cover_cr += lo <= 0.5 <= hi
        w = wilson(int(y.sum()), k * t)
        cover_wilson += w.low <= 0.5 <= w.high
    se = mc_se(0.95, reps)
    assert abs(cover_cr / reps - 0.95) < 3 * se + 0.01
    assert cover_wilson / reps < 0.8


def test_sign_flip_minimum_p_is_what_the_test_can_give():
    for k in (1, 3, 5, 8):
        extreme = sign_flip([2] * k, [0] * k).p_value
        assert extreme == pytest.approx(sign_flip_min_p(k)) == pytest.approx(2 / 2**k)
        one = sign_flip([2] * k, [0] * k, alternative="greater").p_value
        assert one == pytest.approx(sign_flip_min_p(k, "greater"))


# -- the gate's level and sidedness --------------------------------------------------------------


def _pairing(ya, yb, episodes, ok_b=None):
    frame = pd.DataFrame(
        {
            "key": [f"k{i}" for i in range(len(ya))],
            "task": "reach-v3",
            "episode": episodes,
            "trial": 0,
            "success_base": ya,
            "success_other": yb,
        }
    )
    return Pairing(frame, ("reach-v3",))


def test_gate_level_is_alpha_one_sided_and_half_of_it_two_sided():
    """Strong null (identical policies, discordance 30 %), 60 pairs: the one-sided gate fails
    about alpha of the time, never more; the paper's two-sided rule about alpha / 2."""
    rng = np.random.default_rng(6)
    reps, n = 1500, 60
    fails = {"one-sided": 0, "two-sided": 0}
    episodes = np.arange(n) // 6
    for _ in range(reps):
        disc = rng.random(n) < 0.3
        base_wins = rng.random(n) < 0.5
        ya = np.where(disc, base_wins, True)
        yb = np.where(disc, ~base_wins, True)
        comparison = compare_pairing(_pairing(ya, yb, episodes), opts=TableOptions(clustered=False))
        for alt in fails:
            fails[alt] += decide(comparison, 0.05, alternative=alt).verdict == "FAIL"
    se = mc_se(0.05, reps)
    assert fails["one-sided"] / reps <= 0.05 + 2 * se
    assert fails["one-sided"] / reps > 0.02  # exact test: somewhat conservative, not alpha / 2
    assert fails["two-sided"] / reps <= 0.025 + 2 * mc_se(0.025, reps)


def test_per_task_holm_family_includes_the_pooled_check(tmp_path, cli):
    base = tmp_path / "a.mcap"
    write_run(base, lambda t: (True, "ok"), SCENES.format(episodes=4, trials=5))
    worse = tmp_path / "b.mcap"
    write_run(
        worse,
        lambda t: (t.key.task == "push-v3" or t.key.trial > 1, "ok"),
        SCENES.format(episodes=4, trials=5),
    )
    proc = cli("gate", str(base), str(worse), "--per-task")
    assert proc.returncode == 1
    pooled = next(line for line in proc.stdout.splitlines() if "pooled:" in line and "FAIL" in line)
    # pooled b = 8 of 8 discordant: one-sided exact p = 2^-8; Holm over 3 checks = 3 x 2^-8
    assert f"p_holm={3 * 2**-8:.4g}" in pooled


# -- errors are an infrastructure check, not a regression ---------------------------------------


def test_timeouts_are_not_counted_as_a_regression(tmp_path, cli):
    text = SCENES.format(episodes=5, trials=4)
    base = tmp_path / "base.mcap"
    write_run(base, lambda t: (True, "ok"), text)
    cand = tmp_path / "cand.mcap"
    write_run(cand, lambda t: (True, "timeout" if t.key.trial == 0 else "ok"), text)
    junit = tmp_path / "g.xml"
    proc = cli("gate", str(base), str(cand), "--junit", str(junit))
    assert proc.returncode == 1
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("FAIL: infrastructure")
    assert "10 in the candidate (25.0%)" in lines[0] and "0 in the baseline" in lines[0]
    assert any("ok" in x and "no significant regression" in x for x in lines)
    cases = {c.get("name"): c for c in ET.parse(junit).getroot().iter("testcase")}
    assert cases["no-regression[infrastructure]"].find("failure") is not None
    assert cases["no-regression[pooled]"].find("failure") is None
    tolerant = cli("gate", str(base), str(cand), "--max-error-rate", "0.3", "--margin", "10")
    assert tolerant.returncode == 0, tolerant.stdout
    counted = cli("gate", str(base), str(cand), "--errors", "fail", "--max-error-rate", "0.3")
    assert counted.returncode == 1 and "significant regression" in counted.stdout
    shown = cli("compare", str(base), str(cand), "--format", "json")
    errors = json.loads(shown.stdout)["comparisons"][0]["errors"]
    assert errors == {"baseline": 0, "other": 10, "excluded_pairs": 0}


# -- (a), (d), (g), (h) and the question in every format -------------------------------------


@pytest.fixture
def pair(tmp_path):
    text = SCENES.format(episodes=3, trials=4)
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_run(a, lambda t: (True, "ok"), text)
    write_run(b, lambda t: (not (t.key.task == "push-v3" and t.key.trial < 3), "ok"), text)
    return a, b


def test_every_format_says_which_question_and_the_real_confidence(pair, cli):
    a, b = pair
    table = cli("compare", str(a), str(b), "--alpha", "0.01").stdout
    assert "diff pts [99% Tango]" in table and "[99% Wilson]" in table and "95%" not in table
    assert "p (these scenes)" in table and "p answers these scenes" in table
    assert "inverts the uncorrected score test, not the exact or Yates p" in table
    pop = cli("compare", str(a), str(b), "--inference", "population").stdout
    assert "p (population)" in pop and "CR-t" in pop and "n/a (3 scenes)" in pop
    assert "needs at least 6 scenes" in pop
    data = json.loads(cli("compare", str(a), str(b), "--format", "json").stdout)
    assert data["inference"] == "scenes" and "these scenes" in data["question"]
    assert data["comparisons"][0]["pooled"]["question"].startswith("these scenes")
    html = cli("compare", str(a), str(b), "--format", "html").stdout
    assert "p answers these scenes" in html
    latex = cli("compare", str(a), str(b), "--format", "latex").stdout
    assert r"\caption{" in latex and "these scenes" in latex and r"$p_{Holm}$" in latex
    assert r"{\scriptsize [" in latex  # intervals under the rates
    rows = list(
        csv.DictReader(io.StringIO(cli("compare", str(a), str(b), "--format", "csv").stdout))
    )
    for field in (
        "ci_baseline_low",
        "diff_low",
        "p_holm",
        "p_obuchowski",
        "p_signflip",
        "inference",
    ):
        assert field in rows[0]


def test_stars_follow_holm_not_the_raw_p(tmp_path, cli):
    text = SCENES.format(episodes=2, trials=4)
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_run(a, lambda t: (True, "ok"), text)
    # push-v3: 6 of 8 lost (raw exact p = 0.031), reach-v3 0 of 8: Holm doubles push's p
    write_run(
        b,
        lambda t: (not (t.key.task == "push-v3" and (t.key.episode, t.key.trial) < (1, 2)), "ok"),
        text,
    )
    lines = cli("compare", str(a), str(b)).stdout.splitlines()
    push = next(x for x in lines if x.startswith("push-v3"))
    assert "0.0312" in push and "0.0312*" not in push  # raw p < alpha, Holm p = 0.0625 is not
    assert "0.0625" in push


def test_tango_and_the_printed_p_can_disagree_and_are_labelled(tmp_path, cli):
    # PROTOCOL-style table [[7, 0], [4, 8]]: exact p = 0.125 while Tango excludes 0
    text = 'name = "t"\nadapter = "metaworld"\nseed = 1\nepisodes = 1\ntrials = 19\nhorizon = 5\n[[tasks]]\nname = "reach-v3"\n'
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_run(a, lambda t: (t.key.trial < 11, "ok"), text)
    write_run(b, lambda t: (t.key.trial < 7, "ok"), text)
    out = cli("compare", str(a), str(b), "--format", "json").stdout
    pooled = json.loads(out)["comparisons"][0]["pooled"]
    assert (pooled["a"], pooled["b"], pooled["c"], pooled["d"]) == (7, 4, 0, 8)
    assert pooled["p_value"] == pytest.approx(0.125)
    assert pooled["diff_ci"][1] < 0 and pooled["diff_ci_method"] == "tango"


# -- (8): the variance study's reference for fixed scenes -------------------------------------


def test_conditional_variance_reference_for_fixed_scenes():
    rng = np.random.default_rng(8)
    p = np.array([0.05, 0.2, 0.5, 0.8, 0.95] * 2)  # fixed scenes
    t, repeats = 10, 400
    rates, counts = [], np.zeros((len(p), 2), int)
    for _ in range(repeats):
        y = rng.binomial(t, p)
        rates.append(y.sum() / (t * len(p)))
        counts[:, 0] += y
        counts[:, 1] += t
    row = VarianceRow(t, t * len(p), tuple(rates), tuple(map(tuple, counts)))
    truth = math.sqrt(np.sum(t * p * (1 - p))) / (t * len(p))
    assert row.conditional_std == pytest.approx(truth, rel=0.02)
    assert row.std == pytest.approx(truth, rel=0.1)  # what the repeats show ...
    assert row.binomial_std > 1.2 * truth  # ... is well below the pooled binomial spread
    lo, hi = VarianceRow(t, 100, (0.1, 0.2, 0.15, 0.3, 0.25)).std_interval()
    s = np.std([0.1, 0.2, 0.15, 0.3, 0.25], ddof=1)
    assert lo == pytest.approx(s * math.sqrt(4 / stats.chi2.ppf(0.975, 4)))
    assert hi == pytest.approx(s * math.sqrt(4 / stats.chi2.ppf(0.025, 4)))


# -- (4): planning with scenes -------------------------------------------------------------------


def test_simulated_power_agrees_with_the_exact_power_of_the_pairs_formula():
    """One homogeneous scene, independent trials: the simulation of the harness's McNemar must
    reproduce the exact power computed by enumeration (stats.power.exact_power)."""
    from evalharness.stats.design import Effect, power
    from evalharness.stats.power import exact_power

    effect = Effect(0.7, 0.5)
    p10, p01 = 0.7 * 0.5, 0.5 * 0.3
    sim = power(effect, 1, 80, "scenes", sims=4000, seed=3)
    exact = exact_power(80, p10, p01, 0.05, "auto")
    assert abs(sim.power - exact) < 3 * sim.mc_se + 1e-9


def test_at_600_rollouts_more_scenes_beat_the_5_by_15_layout_for_population_claims():
    from evalharness.stats.design import Effect, power

    effect = Effect(0.6, 0.5, dispersion=0.2, effect_sd=0.15)
    study = power(effect, 40, 15, "population", sims=1000, seed=1)  # 8 tasks x 5 scenes x 15
    wide = power(effect, 120, 5, "population", sims=1000, seed=1)
    widest = power(effect, 300, 2, "population", sims=1000, seed=1)
    assert wide.power > study.power + 3 * math.hypot(wide.mc_se, study.mc_se)
    assert widest.power >= wide.power - 3 * math.hypot(wide.mc_se, widest.mc_se)
    per_task = power(effect, 5, 15, "population", sims=200, seed=1)
    assert per_task.power == 0.0  # 5 scenes: the sign-flip test cannot reach 0.05


def test_plan_cli_rates_pilot_search_and_json(tmp_path, cli):
    classic = cli("plan", "--p10", "0.35", "--p01", "0.15", "--json")
    via_rates = cli("plan", "--rates", "0.7,0.5", "--json")  # independent: p10 .35, p01 .15
    assert json.loads(classic.stdout)["exact_pairs"] == json.loads(via_rates.stdout)["exact_pairs"]
    searched = json.loads(
        cli("plan", "--rates", "0.6,0.5", "--dispersion", "0.2", "--effect-sd", "0.15",
            "--budget", "600", "--inference", "population", "--sims", "300", "--json").stdout
    )  # fmt: skip
    designs = searched["search_population"]["designs"]
    assert all(d["rollouts"] <= 600 for d in designs) and searched["search_population"]["cheapest"]
    text = SCENES.format(episodes=6, trials=5)
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_run(a, lambda t: (t.key.trial < 4, "ok"), text)  # 80 % on every scene
    write_run(b, lambda t: (t.key.trial < 2 + t.key.episode % 2 * 2, "ok"), text)  # 40 / 80 %
    pilot = json.loads(
        cli("plan", "--pilot", str(a), str(b), "--scenes", "20", "--trials-per-scene", "5",
            "--sims", "200", "--json").stdout
    )  # fmt: skip
    assert pilot["pilot"]["rate_a"] == pytest.approx(0.8)
    assert pilot["pilot"]["rate_b"] == pytest.approx(0.6)
    assert pilot["pilot"]["effect_sd"] > 0.1  # the gap is 0 on half the scenes, 40 on the rest
    assert 0 <= pilot["scenes"]["power"] <= 1 and "population" in pilot
    bad = cli("plan", "--rates", "0.7")
    assert bad.returncode == 2 and "--rates takes two success rates" in bad.stderr


def test_intervals_cover_what_their_question_targets():
    """Coverage of every interval under the question it answers (seeded, MC se stated):
    on fixed scenes Wilson and Tango cover the rate and the gap of these scenes; over a scene
    population the cluster-robust t intervals cover the population rate and gap."""
    from evalharness.stats.clustered import cluster_robust_difference
    from evalharness.stats.intervals import tango

    rng = np.random.default_rng(9)
    reps, k, t = 1500, 40, 10
    fixed_a = rng.beta(2, 2, size=k)
    fixed_b = np.clip(fixed_a - 0.1, 0, 1)
    cover = {"wilson": 0, "tango": 0, "cr_rate": 0, "cr_diff": 0}
    big = rng.beta(2, 2, 400_000)  # the population gap (clipping makes it not exactly -0.1)
    truth_gap = float(np.mean(np.clip(big - 0.1 + rng.normal(0, 0.1, big.size), 0, 1))) - 0.5
    for _ in range(reps):
        ya = rng.random((k, t)) < fixed_a[:, None]
        yb = rng.random((k, t)) < fixed_b[:, None]
        w = wilson(int(ya.sum()), k * t)
        cover["wilson"] += w.low <= fixed_a.mean() <= w.high
        a, b = int((ya & yb).sum()), int((ya & ~yb).sum())
        c, d = int((~ya & yb).sum()), int((~ya & ~yb).sum())
        g = tango(a, c, b, d)
        cover["tango"] += g.low <= fixed_b.mean() - fixed_a.mean() <= g.high
        pa = rng.beta(2, 2, size=k)  # a fresh population sample of scenes
        pb = np.clip(pa - 0.1 + rng.normal(0, 0.1, size=k), 0, 1)
        za, zb = rng.binomial(t, pa), rng.binomial(t, pb)
        _, lo, hi = cluster_robust(za, np.full(k, t))
        cover["cr_rate"] += lo <= 0.5 <= hi
        _, lo, hi = cluster_robust_difference(za, zb, np.full(k, t))
        cover["cr_diff"] += lo <= truth_gap <= hi
    se = mc_se(0.95, reps)
    for name, hits in cover.items():  # from both sides: an interval too wide is wrong too
        assert 0.95 - 3 * se - 0.01 <= hits / reps <= 0.95 + 3 * se + 0.01, (name, hits / reps)


def test_population_gate_holds_its_level():
    """--inference population, one-sided: scenes whose gap varies around 0 (the population null),
    40 scenes: the gate fails at most alpha of the time (+ 3 MC se), and not far below it."""
    rng = np.random.default_rng(10)
    reps, k, t = 1500, 40, 6
    fails = 0
    episodes = np.repeat(np.arange(k), t)
    for _ in range(reps):
        pa = rng.beta(2, 2, size=k)
        pb = np.clip(pa + rng.normal(0, 0.15, size=k), 0, 1)
        u = rng.random(k * t)
        ya, yb = u < pa[episodes], rng.random(k * t) < pb[episodes]
        comparison = compare_pairing(
            _pairing(ya, yb, episodes), opts=TableOptions(inference="population")
        )
        fails += decide(comparison, 0.05).verdict == "FAIL"
    assert 0.02 <= fails / reps <= 0.05 + 3 * mc_se(0.05, reps), fails / reps


def test_footnote_no_longer_calls_obuchowski_optimistic(tmp_path, cli):
    text = SCENES.format(episodes=2, trials=2)
    a = tmp_path / "a.mcap"
    write_run(a, lambda t: (True, "ok"), text)
    out = cli("compare", str(a), str(a)).stdout
    assert "optimistic" not in out and "conservative with few scenes" in out
