"""Valid early stopping inside `run`: the seeded random order, the e-process's level under the
nulls it claims (and its failure in scene order), real Meta-World runs that stop, and what
compare and gate say about a sequential run."""

import json
import math

import numpy as np
import pytest
from conftest import _in_process, run_cli

from evalharness.record.reader import read_run
from evalharness.seeding import trial_order
from evalharness.sequential import SequentialMonitor
from evalharness.stats.sequential import e_value

ALPHA = 0.05


def in_process(*args):
    return _in_process(args, None, None)


def first_rejection(a, b):
    """Index of the first pair at which the e-process (fed these paired outcomes in this order)
    reaches 1/alpha, or None: the same computation as SequentialMonitor, vectorised."""
    disc = a != b
    k, n = np.cumsum(a & disc), np.cumsum(disc)
    e = np.where(n > 0, e_value(k, np.maximum(n, 1)), 1.0)
    hit = np.flatnonzero(e >= 1 / ALPHA)
    return int(hit[0]) if len(hit) else None


def test_the_monitor_is_the_e_process_fed_in_the_run_order():
    rng = np.random.default_rng(1)
    keys = [f"k{i}" for i in range(300)]
    a = rng.random(300) < 0.8
    b = rng.random(300) < 0.55
    order = trial_order(42, 300)
    monitor = SequentialMonitor(
        [keys[i] for i in order],
        {k: ("ok", bool(x)) for k, x in zip(keys, a, strict=True)},
        ALPHA,
        None,
        "b",
        "d",
    )
    decision = None
    for i in rng.permutation(300):  # completion order differs from the run order
        decision = monitor.add(keys[i], "ok", bool(b[i])) or decision
    expected = first_rejection(a[order], b[order])
    assert decision["decision"] == "rejected" and decision["direction"] == "baseline better"
    assert decision["trials"] == expected + 1
    assert trial_order(42, 300) == order and trial_order(43, 300) != order  # seeded, not random


def _scenes(rng, k, t, gap_per_scene):
    """Fixed scenes: per-scene rates for A and B (B = A - gap_k), the plan's keys in scene order."""
    pa = rng.uniform(0.3, 0.7, size=k)
    pb = np.clip(pa - gap_per_scene, 0, 1)
    scene = np.repeat(np.arange(k), t)
    return pa[scene], pb[scene]


@pytest.mark.parametrize("null", ["strong", "fixed-scene weak"])
def test_level_in_random_order_under_the_nulls(null):
    """Looks after every pair, in the seeded random order: rejection rate <= alpha + 2 MC SE."""
    rng = np.random.default_rng(2)
    k, t, reps = 40, 15, 1500
    gap = np.zeros(k) if null == "strong" else np.where(np.arange(k) % 2 == 0, 0.25, -0.25)
    pa, pb = _scenes(rng, k, t, gap)
    rejected = 0
    for rep in range(reps):
        a, b = rng.random(k * t) < pa, rng.random(k * t) < pb
        order = trial_order(rep, k * t)
        rejected += first_rejection(a[order], b[order]) is not None
    se = math.sqrt(ALPHA * (1 - ALPHA) / reps)
    assert rejected / reps <= ALPHA + 2 * se


def test_scene_by_scene_order_breaks_the_level():
    """The same weak null fed scene by scene (what an evaluator looping over scenes does)
    rejects far above alpha: why the run order is randomized."""
    rng = np.random.default_rng(3)
    k, t, reps = 40, 15, 800
    # the first half of the scenes favour A, the second half B: equal on average
    gap = np.where(np.arange(k) < k // 2, 0.3, -0.3)
    pa, pb = _scenes(rng, k, t, gap)
    rejected = sum(
        first_rejection(rng.random(k * t) < pa, rng.random(k * t) < pb) is not None
        for _ in range(reps)
    )
    assert rejected / reps > 0.2


def test_real_runs_stop_early_or_run_to_the_budget(tmp_path, cli):
    base = tmp_path / "oracle.mcap"
    common = ["--suite", "smoke", "--episodes", "5", "--trials", "4", "--quiet", "--workers", "2"]
    assert cli("run", "--policy", "plugin:oracle", *common, "-o", str(base)).returncode == 0
    noisy = tmp_path / "noisy.mcap"
    proc = cli(
        "run", "--policy", "plugin:oracle", "--policy-arg", "noise_std=2.0", *common,
        "--sequential-against", str(base), "-o", str(noisy),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "sequential (alpha=0.05): stopped: baseline better" in proc.stdout
    run = read_run(noisy)
    assert run.sequential["decision"] == "rejected" and run.sequential["trials"] < 40
    assert len(run.trials) < 40 and run.info["sequential"]["against"] == str(base)
    assert "stopped sequentially (rejected)" in cli("inspect", str(noisy)).stdout
    gate = cli("gate", str(base), str(noisy))
    assert gate.returncode == 1 and "significant regression: sequential" in gate.stdout
    shown = cli("compare", str(base), str(noisy), "--format", "json")
    data = json.loads(shown.stdout)["comparisons"][0]
    assert data["sequential"]["decision"] == "rejected"
    assert data["pooled"]["p_value"] is None  # no fixed-n p for a run that stopped early
    table = cli("compare", str(base), str(noisy)).stdout
    assert "SEQUENTIAL:" in table and " seq " in table
    same = tmp_path / "same.mcap"
    proc = cli(
        "run", "--policy", "plugin:oracle", *common, "--sequential-against", str(base),
        "--max-trials", "30", "-o", str(same),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    decided = read_run(same).sequential
    assert decided["decision"] == "budget" and decided["trials"] == 30
    undecided = cli("gate", str(base), str(same))  # no evidence either way: not a pass
    assert undecided.returncode == 1 and undecided.stdout.startswith("INCONCLUSIVE")
    assert cli("gate", str(base), str(same), "--allow-inconclusive").returncode == 0
    for option in (["--per-task"], ["--inference", "population"], ["--margin", "2"],
                   ["--alternative", "two-sided"], ["--min-discordant", "3"],
                   ["--fail-underpowered"], ["--method", "exact"]):  # fmt: skip
        refused = cli("gate", str(base), str(noisy), *option)
        assert refused.returncode == 2 and f"which {option[0]} cannot change" in refused.stderr
    again = cli("run", "--policy", "plugin:oracle", *common, "--sequential-against", str(base),
                "--max-trials", "30", "-o", str(same), "--resume")  # fmt: skip
    assert again.returncode == 0 and "0 to run" in again.stderr  # decided: nothing more to run
    other = tmp_path / "other.mcap"
    assert cli("run", "--policy", "plugin:random", *common, "-o", str(other)).returncode == 0
    wrong = cli("gate", str(other), str(noisy))
    assert wrong.returncode == 2 and "says nothing about this baseline" in wrong.stderr


COMMON = ["--suite", "smoke", "--episodes", "10", "--trials", "4", "--quiet", "--workers", "2"]
NOISY = ["--policy", "plugin:oracle", "--policy-arg", "noise_std=2.0", *COMMON]


@pytest.fixture(scope="module")
def oracle_run(tmp_path_factory):
    base = tmp_path_factory.mktemp("designs") / "oracle.mcap"
    proc = run_cli("run", "--policy", "plugin:oracle", *COMMON, "-o", str(base))
    assert proc.returncode == 0, proc.stderr
    return base


def test_a_one_sided_hedged_run_is_recorded_and_gated_as_recorded(oracle_run, tmp_path, cli):
    """`run --sequential-design hedged --alternative one-sided`: the decision records design,
    sidedness and planned effect; gate names the question it answers, accepts --alternative
    one-sided for a one-sided run and refuses (exit 2, one line) what it cannot answer."""
    base, hedged = oracle_run, tmp_path / "hedged.mcap"
    proc = cli(
        "run", *NOISY, "--sequential-against", str(base), "--alternative", "one-sided",
        "--sequential-design", "hedged", "--planned-gap", "0.3", "--planned-discordance", "0.5",
        "-o", str(hedged),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    seq = read_run(hedged).sequential
    assert (seq["design"], seq["alternative"], seq["planned_gap"]) == ("hedged", "one-sided", 0.3)
    assert seq["planned_share"] == pytest.approx(0.8) and seq["decision"] == "rejected"
    assert read_run(hedged).info["sequential"]["design"] == "hedged"
    gate = in_process("gate", str(base), str(hedged), "--alternative", "one-sided")
    assert gate.returncode == 1 and "significant regression" in gate.stdout
    assert "one-sided, is the candidate worse than the baseline?" in gate.stdout
    for option in (["--alternative", "two-sided"], ["--require", "improvement"]):
        refused = in_process("gate", str(base), str(hedged), *option)
        assert refused.returncode == 2 and len(refused.stderr.strip().splitlines()) == 1


def test_a_group_sequential_run_looks_where_it_says_and_keeps_its_design(oracle_run, tmp_path, cli):
    """`--looks 2 --max-trials 30`: the decision comes at a look (15 or 30 trials) and records
    them; gate says it is the group-sequential test's decision; a resume with the same design
    is accepted (decided: nothing to run), with another refused."""
    base, group = oracle_run, tmp_path / "group.mcap"
    args = [
        "run",
        *NOISY,
        "--sequential-against",
        str(base),
        "--max-trials",
        "30",
        "-o",
        str(group),
    ]
    proc = cli(*args, "--looks", "2")
    assert proc.returncode == 0, proc.stderr
    seq = read_run(group).sequential
    assert seq["design"] == "group-sequential" and seq["look_at"] == [15, 30]
    assert seq["trials"] in (15, 30) and seq["e_value"] is None
    assert "looks after 15, 30 trials" in proc.stdout
    gate = in_process("gate", str(base), str(group))
    assert "group-sequential test's decision (at its looks): two-sided" in gate.stdout
    assert "0 to run" in cli(*args, "--looks", "2", "--resume").stderr  # the same design: kept
    changed = in_process(*args, "--looks", "3", "--resume")
    assert changed.returncode == 2 and "sequential design" in changed.stderr


def test_run_refuses_sequential_options_that_mean_nothing(tmp_path):
    against = ["--sequential-against", str(tmp_path / "base.mcap")]
    too_large = ["--planned-gap", "0.3", "--planned-discordance", "0.2"]
    bad = [
        ["--looks", "3"],  # no --sequential-against
        ["--alternative", "one-sided"],
        [*against, "--looks", "3"],  # no budget
        [*against, "--sequential-design", "planned"],  # no planned effect
        [*against, "--planned-gap", "0.1", "--planned-discordance", "0.2"],  # the mixture
        [*against, "--max-trials", "9", "--looks", "3", "--sequential-design", "hedged"],
        [*against, "--sequential-design", "planned", *too_large],  # gap above discordance
    ]
    for extra in bad:
        refused = in_process("run", "--policy", "plugin:oracle", *COMMON, *extra)
        assert refused.returncode == 2, extra
        assert refused.stderr.count("\n") == 1 and refused.stderr.startswith("error: ")


def test_a_sequential_run_is_reported_with_confidence_sequences_in_every_format(
    oracle_run, tmp_path, cli
):
    """compare and report print, for a sequential run, the anytime-valid confidence sequences
    of `stats.confseq` at the recorded table (not Wilson/Tango), say so, print no fixed-n p
    (LaTeX: seq; stage tests: not valid) and show the decision in full on the HTML pages."""
    from evalharness.report.cells import NOT_VALID, SEQUENTIAL_INTERVALS
    from evalharness.stats.confseq import (
        DIFF_METHOD,
        RATE_METHOD,
        difference_bounds,
        rate_bounds,
    )

    base, noisy = oracle_run, tmp_path / "noisy.mcap"
    proc = cli("run", *NOISY, "--sequential-against", str(base), "-o", str(noisy))
    assert proc.returncode == 0, proc.stderr
    decision = read_run(noisy).sequential
    data = json.loads(cli("compare", str(base), str(noisy), "--format", "json").stdout)
    comparison = data["comparisons"][0]
    for t in [*comparison["tasks"], comparison["pooled"]]:
        assert (t["ci_method"], t["diff_ci_method"]) == (RATE_METHOD, DIFF_METHOD)
        n, a, b, c = t["n"], t["a"], t["b"], t["c"]
        assert t["ci_baseline"] == pytest.approx([float(x) for x in rate_bounds(a + b, n)])
        assert t["ci_other"] == pytest.approx([float(x) for x in rate_bounds(a + c, n)])
        assert t["diff_ci"] == pytest.approx([float(x) for x in difference_bounds(n, b + c, b)])
    pooled = comparison["pooled"]
    table = cli("compare", str(base), str(noisy)).stdout
    assert "baseline % [95% CS]" in table and "diff pts [95% CS]" in table
    assert "Wilson]" not in table and "Tango]" not in table
    assert SEQUENTIAL_INTERVALS in " ".join(table.split())
    assert "Wilson intervals" not in table and "Tango's score interval" not in table  # none shown
    low, high = pooled["ci_other"]
    assert f"{100 * pooled['success_other']:.1f} [{100 * low:.1f}, {100 * high:.1f}]" in table
    for stage in data["stage_tests"][0]["reached"] + data["stage_tests"][0]["chain"]:
        assert stage["p_value"] is None and stage["valid"] is False
    stage_lines = table[table.index("stage tests:") :].splitlines()[3:5]
    assert all(NOT_VALID in line and "(exact)" not in line for line in stage_lines)
    md = cli("compare", str(base), str(noisy), "--format", "md").stdout
    assert "[95% CS]" in md and NOT_VALID in md
    csv_text = cli("compare", str(base), str(noisy), "--format", "csv").stdout
    assert RATE_METHOD in csv_text and "wilson" not in csv_text
    latex = cli("compare", str(base), str(noisy), "--format", "latex").stdout
    cells = latex.split(r"\midrule")[1]
    assert cells.count("$p$: seq") == len(comparison["tasks"]) and "$p$=" not in latex
    assert "anytime-valid confidence sequences" in latex
    page = tmp_path / "page.html"
    assert cli("report", str(base), str(noisy), "-o", str(page)).returncode == 0
    compared = cli("compare", str(base), str(noisy), "--format", "html").stdout
    for html in (page.read_text(), compared):
        assert "sequential decision" in html and "anytime-valid confidence sequence" in html
        for label, value in [
            ("decision", decision["decision"]),
            ("direction", decision["direction"]),
            ("E", f"{decision['e_value']:.4g}"),
            ("alpha", f"{decision['alpha']:g}"),
            ("sidedness", "two-sided"),
            ("trials fed", str(decision["trials"])),
            ("discordant pairs", str(decision["discordant"])),
            ("baseline wins", str(decision["baseline_wins"])),
            ("excluded (error/timeout)", str(decision["excluded"])),
        ]:
            assert f"<td>{label}</td><td>{value}</td>" in html, label
        assert "<td>design</td><td>mixture" in html
        assert NOT_VALID in html
