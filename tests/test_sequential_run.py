"""Valid early stopping inside `run`: the seeded random order, the e-process's level under the
nulls it claims (and its failure in scene order), real Meta-World runs that stop, and what
compare and gate say about a sequential run."""

import json
import math

import numpy as np
import pytest

from evalharness.record.reader import read_run
from evalharness.seeding import trial_order
from evalharness.sequential import SequentialMonitor
from evalharness.stats.sequential import e_value

ALPHA = 0.05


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
                   ["--alternative", "two-sided"], ["--min-discordant", "3"]):  # fmt: skip
        refused = cli("gate", str(base), str(noisy), *option)
        assert refused.returncode == 2 and f"which {option[0]} cannot change" in refused.stderr
    again = cli("run", "--policy", "plugin:oracle", *common, "--sequential-against", str(base),
                "--max-trials", "30", "-o", str(same), "--resume")  # fmt: skip
    assert again.returncode == 0 and "0 to run" in again.stderr  # decided: nothing more to run
    other = tmp_path / "other.mcap"
    assert cli("run", "--policy", "plugin:random", *common, "-o", str(other)).returncode == 0
    wrong = cli("gate", str(other), str(noisy))
    assert wrong.returncode == 2 and "says nothing about this baseline" in wrong.stderr
