"""Checkpoint sweeps and variance studies."""

import json
from pathlib import Path

import numpy as np
import pytest

from evalharness.record.reader import read_run
from evalharness.sweep import select_best
from evalharness.variance import VarianceRow


def test_winners_curse_guard_in_a_seeded_simulation():
    """15 equally good checkpoints (p = 0.5), 40 trials each: the best-of-15 estimate is
    biased upwards (PROTOCOL: about +0.14); re-evaluating the selected one on fresh trials is
    not."""
    rng = np.random.default_rng(7)
    sims, k, n, p = 2000, 15, 40, 0.5
    sweep_gap, confirm_gap = [], []
    for _ in range(sims):
        rates = rng.binomial(n, p, size=k) / n
        best = select_best(rates)
        sweep_gap.append(rates[best] - p)
        confirm_gap.append(rng.binomial(n, p) / n - p)  # the selected checkpoint, new seeds
    assert 0.10 < np.mean(sweep_gap) < 0.18
    assert abs(np.mean(confirm_gap)) < 0.01
    assert select_best([0.2, 0.7, 0.7, 0.1]) == 1  # ties: the earliest


def test_sweep_end_to_end(tiny_checkpoints, tmp_path, cli):
    out_dir, _ = tiny_checkpoints
    template = str(out_dir / "early_fusion" / "epoch_{epoch}.pt")
    args = [
        "sweep",
        "--policy",
        "plugin:early_fusion",
        "--checkpoints",
        template,
        "--suite",
        "metaworld-mt10",
        "--tasks",
        "reach-v3",
        "--episodes",
        "2",
        "--trials",
        "1",
        "--out-dir",
        str(tmp_path / "sweep"),
    ]
    missing = cli(*args[:-2], "--epochs", "1,2,7", "--out-dir", str(tmp_path / "none"))
    assert missing.returncode == 2 and "epoch_7.pt" in missing.stderr
    assert not (tmp_path / "none").exists()
    proc = cli(*args, "--epochs", "1,2")
    assert proc.returncode == 0, proc.stderr
    report = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    assert [e["epoch"] for e in report["epochs"]] == [1, 2]
    assert report["best_epoch"] in (1, 2) and report["confirmation"]["seed"] == 42 + 1000
    confirm = read_run(report["confirmation"]["run_file"])
    assert confirm.info["seed"] == 1042 and confirm.info["policy"]["checkpoint"].endswith(
        f"epoch_{report['best_epoch']}.pt"
    )
    assert (tmp_path / "sweep" / "sweep.png").stat().st_size > 1000
    assert "Confirmation on seed 1042" in (tmp_path / "sweep" / "sweep.md").read_text()
    again = cli(*args, "--epochs", "1,2")  # re-running resumes: nothing left to run
    assert again.returncode == 0 and again.stderr.count(": 0 of 2 trials to run") == 3


def test_sweep_picks_the_best_checkpoint_and_confirms_that_one(tmp_path, cli):
    """Checkpoints of known quality (`probe_policies.ScaledOracle`: the expert's actions scaled
    by the number in the file; 0 never moves): the sweep must name the one that succeeds, in
    the JSON, per task, and in the confirmation run."""
    suite = tmp_path / "reach.toml"
    suite.write_text(
        'name = "reach"\nadapter = "metaworld"\nseed = 42\nepisodes = 2\ntrials = 1\n'
        'horizon = 150\n[[tasks]]\nname = "reach-v3"\n'
    )
    for epoch, scale in ((1, "0"), (2, "1"), (3, "0")):
        (tmp_path / f"ckpt_{epoch}.txt").write_text(scale)
    policy = f"{Path(__file__).with_name('probe_policies.py')}:ScaledOracle"
    proc = cli("sweep", "--policy", policy, "--checkpoints", str(tmp_path / "ckpt_{epoch}.txt"),
               "--epochs", "1,2,3", "--suite", str(suite), "--out-dir", str(tmp_path / "sweep"))  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    report = json.loads((tmp_path / "sweep" / "sweep.json").read_text())
    rates = {e["epoch"]: e for e in report["epochs"]}
    assert report["best_epoch"] == 2 and report["best_per_task"] == {"reach-v3": 2}
    assert report["sweep_estimate"] == 1.0
    confirm = read_run(report["confirmation"]["run_file"])
    assert confirm.info["policy"]["checkpoint"].endswith("ckpt_2.txt")
    assert bool(confirm.trials["success"].all()) and len(rates) == 3


def _variance(cli, tmp_path, name, *extra):
    out = tmp_path / name
    suite = tmp_path / "pick-place.toml"  # a short horizon: the noisy oracle often fails
    suite.write_text(
        'name = "pp"\nadapter = "metaworld"\nseed = 42\nepisodes = 2\ntrials = 1\n'
        'horizon = 120\n[[tasks]]\nname = "pick-place-v3"\n'
    )
    proc = cli(
        "variance",
        "--policy",
        "plugin:oracle",
        "--policy-arg",
        "noise_std=1.5",
        "--suite",
        str(suite),
        "--trials-per-episode",
        "1,3",
        "--repeats",
        "3",
        "--out-dir",
        str(out),
        *extra,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads((out / "variance.json").read_text()), out


def test_variance_fixed_noise_is_exactly_zero_and_varied_noise_is_not(tmp_path, cli):
    varied, out = _variance(cli, tmp_path, "varied")
    fixed, fixed_out = _variance(cli, tmp_path, "fixed", "--fixed-noise")
    assert all(row["std"] == 0.0 for row in fixed["rows"])
    # identical repeats bound no spread: said, not printed as an interval [0, 0]
    assert all(row["std_ci95"] is None for row in fixed["rows"])
    assert "not estimable (repeats agree)" in (fixed_out / "variance.md").read_text()
    assert any(row["std"] > 0 for row in varied["rows"])
    assert varied["ddof"] == 1 and (out / "variance.png").exists()
    # repeats share scenes, not noise
    a, b = read_run(out / "tpe3_repeat0.mcap").trials, read_run(out / "tpe3_repeat1.mcap").trials
    assert list(a["scene_seed"]) == list(b["scene_seed"])
    assert not set(a["noise_seed"]) & set(b["noise_seed"])
    for row in varied["rows"]:
        assert row["std"] == np.std(row["rates"], ddof=1)
        assert row["binomial_std"] == np.sqrt(row["mean"] * (1 - row["mean"]) / row["trials"])


def test_variance_row_statistics():
    row = VarianceRow(10, 40, (0.5, 0.6, 0.4))
    assert row.mean == pytest.approx(0.5) and row.std == pytest.approx(0.1)
    assert row.binomial_std == pytest.approx(np.sqrt(0.25 / 40))
    # 2 repeats: the chi-square upper bound is 31.9 x the std; a rate's std is at most 0.5
    two = VarianceRow(10, 40, (0.2, 0.8))
    from scipy import stats

    assert two.std * np.sqrt(1 / stats.chi2.ppf(0.025, 1)) > 0.5
    assert two.std_interval()[1] == 0.5
    same = VarianceRow(10, 40, (0.3, 0.3, 0.3))
    assert not same.std_estimable and all(np.isnan(same.std_interval()))


def _sweep_result(tasks, epochs=(1, 2, 3)):
    from evalharness.analysis.summary import summarize
    from evalharness.sweep import SweepPoint, SweepResult

    def point(epoch, shift):
        outcomes = [
            (task, "ok", (i + shift + j) % 3 == 0) for j, task in enumerate(tasks) for i in range(6)
        ]
        return SweepPoint(
            epoch, f"ckpts/p/epoch_{epoch}.pt", Path("x.mcap"), tuple(summarize(outcomes, tasks))
        )

    points = tuple(point(e, k) for k, e in enumerate(epochs))
    return SweepResult(
        points, epochs[-1], {t: epochs[-1] for t in tasks}, point(epochs[-1], 7), 1042
    )


def test_sweep_figure_integer_ticks_title_confirmation_interval_and_small_multiples():
    from evalharness.report.studies import sweep_figure

    fig = sweep_figure(_sweep_result(["reach-v3", "push-v3"], epochs=(1, 2, 5)), "plugin:p")
    (ax,) = fig.axes
    assert [t.get_text() for t in ax.get_xticklabels()] == ["1", "2", "5"]  # no 1.5
    title = fig._suptitle.get_text()
    assert "N = 12 trials per checkpoint" in title and "ckpts/p/epoch_5.pt" in title
    assert "plugin:p" in title and "confirmation on seed 1042" in title
    assert ax.containers, "the confirmation has an error bar"
    legend = ax.get_legend()
    assert legend is not None and legend.get_bbox_to_anchor().x0 > ax.bbox.x1 - 1  # outside
    many = sweep_figure(_sweep_result([f"task-{i}" for i in range(10)]))
    titled = [a.get_title() for a in many.axes if a.get_title()]
    assert len(titled) == 11 and titled[-1] == "pooled"  # a panel per task and the pooled one


def test_variance_figure_starts_at_zero_with_error_bars_even_when_all_zero():
    from evalharness.report.studies import variance_figure
    from evalharness.variance import VarianceRow

    rows = [VarianceRow(n, 40 * n, (0.0, 0.0, 0.0), ((0, 2 * n),) * 20) for n in (1, 2, 4)]
    fig = variance_figure(rows, "plugin:p @ ckpt.pt")
    (ax,) = fig.axes
    low, high = ax.get_ylim()
    assert low == 0 and high > 0
    assert all(t >= 0 for t in ax.get_yticks() if low <= t <= high)  # no negative std ticks
    assert "plugin:p @ ckpt.pt" in ax.get_title() and "3 repeats" in ax.get_title()
    assert [t.get_text() for t in ax.get_xticklabels()] == ["1", "2", "4"]
    rows = [VarianceRow(n, 40 * n, (0.50, 0.60, 0.40), ((10, 20),) * 20) for n in (1, 2)]
    (ax,) = variance_figure(rows).axes
    assert ax.get_ylim()[0] == 0 and ax.containers  # a spread from 0, with its interval
