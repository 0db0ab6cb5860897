"""`evalharness correlate`: a recorded per-trial metric against success, per episode, on real
runs: the oracle with action noise (success varies by episode; Meta-World's `obj_to_target`
metric), checked against scipy on the same per-episode table built here; the reference policy
whose geometric noise varies across episodes (`geom_noise_by_episode`: the dose and `geom_rmse`
recorded per trial); the intervals' coverage by seeded simulation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from conftest import run_cli
from scipy import stats

from evalharness.record.reader import read_run

SCENARIO = """
name = "corr"
adapter = "metaworld"
seed = 11
episodes = 12
trials = 2
horizon = {horizon}
[[tasks]]
name = "reach-v3"
"""


@pytest.fixture(scope="module")
def oracle_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("corr-oracle")
    suite = tmp / "corr.toml"
    suite.write_text(SCENARIO.format(horizon=100))
    out = tmp / "oracle.mcap"
    proc = run_cli(
        "run", "--policy", "plugin:oracle", "--policy-arg", "noise_std=1.5", "--suite",
        str(suite), "-o", str(out), "--quiet",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.fixture(scope="module")
def noisy_run(tiny_checkpoints, tmp_path_factory):
    ckpts, _ = tiny_checkpoints
    tmp = tmp_path_factory.mktemp("corr")
    suite = tmp / "corr.toml"
    suite.write_text(SCENARIO.format(horizon=60))
    out = tmp / "noisy.mcap"
    proc = run_cli(
        "run",
        "--policy",
        "plugin:early_fusion",
        "--checkpoint",
        str(ckpts / "early_fusion" / "epoch_2.pt"),
        "--policy-arg",
        "geom_noise_by_episode=[0.0, 0.01, 0.03, 0.1, 0.3, 1.0]",
        "--suite",
        str(suite),
        "-o",
        str(out),
        "--quiet",
    )
    assert proc.returncode == 0, proc.stderr
    return out


def test_spearman_and_kendall_match_scipy_on_the_episode_table(oracle_run, tmp_path):
    trials = read_run(oracle_run).trials
    table = trials.groupby(["task", "episode"]).agg(
        dist=("metric.obj_to_target", "mean"), success=("success", "mean")
    )
    assert table["success"].nunique() > 1  # the noise makes success vary by episode
    rho, p_rho = stats.spearmanr(table["dist"], table["success"])
    tau, p_tau = stats.kendalltau(table["dist"], table["success"])
    plot = tmp_path / "corr.png"
    proc = run_cli(
        "correlate", str(oracle_run), "--metric", "obj_to_target", "--json", "--plot", str(plot)
    )
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    assert got["n"] == 12 and got["by"] == "episode"
    spearman, kendall = got["coefficients"]
    assert spearman["value"] == pytest.approx(rho, abs=1e-12)
    assert spearman["p_value"] == pytest.approx(p_rho, rel=1e-9)
    assert kendall["value"] == pytest.approx(tau, abs=1e-12)
    assert kendall["p_value"] == pytest.approx(p_tau, rel=1e-9)
    # Fisher z with Bonett & Wright's standard error, from their paper's formula
    se = math.sqrt((1 + rho**2 / 2) / (12 - 3))
    z = math.atanh(rho)
    assert spearman["low"] == pytest.approx(math.tanh(z - 1.959963984540054 * se), abs=1e-9)
    assert spearman["high"] == pytest.approx(math.tanh(z + 1.959963984540054 * se), abs=1e-9)
    # and Kendall's: Fisher z with a leave-one-out jackknife standard error (ties: see below)
    x, y = table["dist"].to_numpy(), table["success"].to_numpy()
    zs = [math.atanh(stats.kendalltau(np.delete(x, i), np.delete(y, i)).statistic)
          for i in range(12)]  # fmt: skip
    se = math.sqrt(11 / 12 * sum((v - np.mean(zs)) ** 2 for v in zs))
    z = math.atanh(tau)
    assert kendall["low"] == pytest.approx(math.tanh(z - 1.959963984540054 * se), abs=1e-9)
    assert kendall["high"] == pytest.approx(math.tanh(z + 1.959963984540054 * se), abs=1e-9)
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = run_cli("correlate", str(oracle_run), "--metric", "obj_to_target", "--by", "trial")
    assert "per trial: n = 24" in text.stdout and "spearman" in text.stdout


def test_the_reference_policy_records_a_geometric_noise_dose_per_episode(noisy_run):
    trials = read_run(noisy_run).trials
    doses = trials.groupby("episode")["metric.geom_noise_std"].first()
    assert list(doses) == [0.0, 0.01, 0.03, 0.1, 0.3, 1.0] * 2  # cycling through the list
    rmse = trials.groupby("metric.geom_noise_std")["metric.geom_rmse"].mean()
    assert list(rmse.index) == sorted(rmse.index) and rmse.is_monotonic_increasing
    assert rmse.iloc[0] == 0.0 and rmse.iloc[-1] > 0.5  # the realised error follows the dose
    proc = run_cli("correlate", str(noisy_run), "--metric", "geom_rmse")
    if trials.groupby("episode")["success"].mean().nunique() == 1:  # a tiny model: all alike
        assert proc.returncode == 2 and "success is the same in every episode" in proc.stderr
    else:
        assert proc.returncode == 0 and "geom_rmse vs success, per episode" in proc.stdout


def test_the_intervals_cover_as_they_say():
    """Seeded simulation: bivariate normal with correlation 0.5, n = 40 as in the study's Fig.
    7a; the population values are 6/pi asin(r/2) (Spearman) and 2/pi asin(r) (Kendall); each
    95 % interval that `correlate` reports covers ~95 % (continuous data: what the two standard
    errors assume), from both sides."""
    from evalharness.analysis.correlate import coefficients

    rng = np.random.default_rng(2026)
    n, r, sims = 40, 0.5, 1200
    truth = {"rho": 6 / math.pi * math.asin(r / 2), "tau": 2 / math.pi * math.asin(r)}
    cover = {"rho": 0, "tau": 0}
    for _ in range(sims):
        x = rng.standard_normal(n)
        y = r * x + math.sqrt(1 - r * r) * rng.standard_normal(n)
        rho, tau = coefficients(x, y, 0.95)
        cover["rho"] += rho.low <= truth["rho"] <= rho.high
        cover["tau"] += tau.low <= truth["tau"] <= tau.high
    for name, hits in cover.items():
        assert 0.93 <= hits / sims <= 0.97, (name, hits / sims)


@pytest.mark.parametrize("slope, offset", [(0.5, 1.5), (0.3, 1.0)])
def test_kendalls_interval_covers_with_the_ties_of_episode_success_rates(slope, offset):
    """Episodes of 5 trials: the success rate takes 6 values, most pairs tied (the audit:
    Fieller's untied SE covered 0.90-0.94). The population tau-b from 300,000 episodes; the
    interval `correlate` reports must cover 0.95 +- 3 MC se."""
    from evalharness.analysis.correlate import coefficients

    rng = np.random.default_rng(7)

    def episodes(n):
        x = rng.standard_normal(n)
        return -x, rng.binomial(5, stats.norm.cdf(slope * x + offset)) / 5

    truth = stats.kendalltau(*episodes(300_000)).statistic
    sims, hits = 600, 0
    for _ in range(sims):
        x, y = episodes(40)
        tau = coefficients(x, y, 0.95)[1]
        hits += tau.low <= truth <= tau.high
    se = math.sqrt(0.95 * 0.05 / sims)
    assert abs(hits / sims - 0.95) <= 3 * se, hits / sims


def test_correlate_refuses_what_it_cannot_compute(oracle_run, tmp_path):
    cases = [
        (["--metric", "nope"], "no metric 'nope' recorded (its metrics: obj_to_target)"),
        (["--metric", "obj_to_target", "--plot", str(tmp_path / "x.jpg")], "--plot must end in"),
        (["--metric", "obj_to_target", "--confidence", "1.5"], "--confidence must be in"),
    ]
    for args, message in cases:
        proc = run_cli("correlate", str(oracle_run), *args)
        assert proc.returncode == 2 and message in proc.stderr, (args, proc.stderr)
