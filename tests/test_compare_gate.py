"""`evalharness compare` and `gate` on real run files, in real subprocesses."""

import json
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pandas as pd
import pytest
from helpers import SCENARIO, write_run

from evalharness.compare import Pairing, TableOptions, compare_pairing
from evalharness.gate import decide


def make(path, rate, seed=0, **kwargs):
    """A run whose trial outcomes are Bernoulli(rate), seeded per trial key."""

    def outcome(trial):
        rng = np.random.default_rng([seed, trial.key.episode, trial.key.trial, len(trial.key.task)])
        return bool(rng.random() < rate), "ok"

    write_run(path, kwargs.pop("outcome", outcome), **kwargs)
    return path


@pytest.fixture
def runs(tmp_path):
    return {
        "base": make(tmp_path / "base.mcap", 0.9, seed=1),
        "same": make(tmp_path / "same.mcap", 0.9, seed=1),
        "worse": make(tmp_path / "worse.mcap", 0.2, seed=2),
        "better": make(tmp_path / "better.mcap", 1.0, seed=3),
    }


def test_compare_json_has_the_documented_fields(runs, cli):
    proc = cli("compare", str(runs["base"]), str(runs["worse"]), "--format", "json")
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    assert data["baseline"]["label"] == "base"
    comp = data["comparisons"][0]
    assert [t["task"] for t in comp["tasks"]] == ["reach-v3", "push-v3"]
    for row in [*comp["tasks"], comp["pooled"]]:
        for field in (
            "task",
            "n",
            "a",
            "b",
            "c",
            "d",
            "success_baseline",
            "success_other",
            "p_value",
            "method",
            "p_holm",
            "p_clustered",
        ):
            assert field in row
        assert row["a"] + row["b"] + row["c"] + row["d"] == row["n"]
    pooled = comp["pooled"]
    assert pooled["task"] == "pooled" and pooled["n"] == 24
    # the pooled row is the test of the pooled table, not a mean of per-task p values
    b = sum(t["b"] for t in comp["tasks"])
    c = sum(t["c"] for t in comp["tasks"])
    assert (pooled["b"], pooled["c"]) == (b, c)
    assert pooled["success_baseline"] > pooled["success_other"]


def test_compare_formats(runs, cli, tmp_path):
    table = cli("compare", str(runs["base"]), str(runs["worse"]), str(runs["better"]))
    assert table.returncode == 0 and table.stdout.count("\npooled ") == 2
    assert "stages:" in table.stdout and "each stage rate is conditional" in table.stdout
    md = cli("compare", str(runs["base"]), str(runs["worse"]), "--format", "md")
    assert md.stdout.count("| pooled |") == 1
    latex = cli(
        "compare",
        str(runs["base"]),
        str(runs["worse"]),
        str(runs["better"]),
        "--format",
        "latex",
        "-o",
        str(tmp_path / "t.tex"),
    )
    tex = (tmp_path / "t.tex").read_text()
    assert latex.returncode == 0 and r"\toprule" in tex and r"\bottomrule" in tex
    better_row = next(line for line in tex.splitlines() if line.startswith("better"))
    assert r"\textbf{100.0}" in better_row and r"\scriptsize" in better_row
    assert r"\underline" in next(line for line in tex.splitlines() if line.startswith("base"))
    html = cli("compare", str(runs["base"]), str(runs["worse"]), "--format", "html")
    # the comparison, the highlighted results, the stages and the stage tests; the provenance
    assert html.returncode == 0 and html.stdout.count("<table>") == 4
    assert html.stdout.count("<table class='prov'>") == 1
    assert "<td>pooled</td>" in html.stdout
    csv = cli("compare", str(runs["base"]), str(runs["worse"]), "--format", "csv")
    frame = pd.read_csv(pd.io.common.StringIO(csv.stdout))
    assert list(frame["task"]) == ["reach-v3", "push-v3", "pooled"]


def test_gate_exit_codes_junit_and_step_summary(runs, cli, tmp_path):
    summary = tmp_path / "summary.md"
    env = {"GITHUB_STEP_SUMMARY": str(summary)}
    junit = tmp_path / "gate.xml"
    worse = cli(
        "gate",
        "--baseline",
        str(runs["base"]),
        "--candidate",
        str(runs["worse"]),
        "--junit",
        str(junit),
        env=env,
    )
    assert worse.returncode == 1, worse.stderr
    assert worse.stdout.startswith("FAIL: significant regression")
    root = ET.parse(junit).getroot()
    assert root.find("testsuite").get("failures") == "1"
    assert "evalharness gate: FAILED" in summary.read_text()
    same = cli("gate", "--baseline", str(runs["base"]), "--candidate", str(runs["same"]))
    assert same.returncode == 0 and same.stdout.startswith("PASS")
    improve = cli(
        "gate",
        "--baseline",
        str(runs["base"]),
        "--candidate",
        str(runs["same"]),
        "--require",
        "improvement",
    )
    assert improve.returncode == 1 and "improvement not shown" in improve.stdout
    per_task = cli(
        "gate", "--baseline", str(runs["base"]), "--candidate", str(runs["worse"]), "--per-task"
    )
    assert per_task.returncode == 1 and per_task.stdout.count("FAIL") >= 2


def test_runs_that_cannot_be_paired_exit_2(runs, cli, tmp_path):
    other_seed = make(
        tmp_path / "seed.mcap", 0.9, scenario_text=SCENARIO.replace("seed = 1", "seed = 2")
    )
    proc = cli("compare", str(runs["base"]), str(other_seed))
    assert proc.returncode == 2 and "seed 1 vs 2" in proc.stderr
    fewer = make(
        tmp_path / "fewer.mcap", 0.9, scenario_text=SCENARIO.replace("episodes = 3", "episodes = 2")
    )
    proc = cli("compare", str(runs["base"]), str(fewer))
    assert proc.returncode == 2 and "different trial sets" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    proc = cli("compare", str(runs["base"]), str(fewer), "--allow-partial", "--format", "json")
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)["comparisons"][0]
    assert data["paired"] == 16 and data["dropped"] == {"baseline": 8, "other": 0}
    proc = cli("gate", "--baseline", str(runs["base"]), "--candidate", str(tmp_path / "nope.mcap"))
    assert proc.returncode == 2 and "cannot open run file" in proc.stderr


def test_errors_fail_or_exclude(tmp_path, cli):
    base = make(tmp_path / "b.mcap", 1.0)
    flaky = make(
        tmp_path / "f.mcap", 1.0, outcome=lambda t: (True, "error" if t.key.trial == 0 else "ok")
    )
    as_fail = json.loads(cli("compare", str(base), str(flaky), "--format", "json").stdout)
    pooled = as_fail["comparisons"][0]["pooled"]
    assert as_fail["comparisons"][0]["errors"]["other"] == 6 and pooled["b"] == 6
    excl = json.loads(
        cli("compare", str(base), str(flaky), "--format", "json", "--errors", "exclude").stdout
    )
    assert excl["comparisons"][0]["pooled"]["n"] == 18
    assert excl["comparisons"][0]["errors"]["excluded_pairs"] == 6


def test_compare_and_gate_need_no_simulator(runs, tmp_path):
    """Block every simulator import: compare and gate still work on core dependencies."""
    import subprocess

    code = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in ('mujoco', 'metaworld', 'robosuite', 'gymnasium', 'torch'):\n"
        "            raise ImportError('blocked ' + name)\n"
        "sys.meta_path.insert(0, Block())\n"
        "from evalharness.cli import cli\n"
        "cli.main(sys.argv[1:])\n"
    )
    for args in (
        ["compare", str(runs["base"]), str(runs["worse"])],
        ["gate", "--baseline", str(runs["base"]), "--candidate", str(runs["same"])],
    ):
        proc = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True)
        assert proc.returncode == 0, proc.stderr


def test_gate_false_positive_rate_under_the_null():
    """Seeded simulation: both arms share each trial's success probability. The no-regression
    gate (auto McNemar, alpha 0.05) must fail at most 0.05 + Monte-Carlo error of the time."""
    rng = np.random.default_rng(20261213)
    sims, alpha, failures = 1500, 0.05, 0
    tasks, episodes, trials = 4, 5, 10
    task = np.repeat([f"t{i}" for i in range(tasks)], episodes * trials)
    episode = np.tile(np.repeat(np.arange(episodes), trials), tasks)
    opts = TableOptions(clustered=False)
    for _ in range(sims):
        p = np.repeat(rng.beta(0.8, 0.8, size=tasks * episodes), trials)
        frame = pd.DataFrame(
            {
                "task": task,
                "episode": episode,
                "success_base": rng.random(p.size) < p,
                "success_other": rng.random(p.size) < p,
            }
        )
        pairing = Pairing(frame, tuple(f"t{i}" for i in range(tasks)))
        failures += not decide(compare_pairing(pairing, opts=opts), alpha).passed
    assert failures / sims <= alpha + 3 * np.sqrt(alpha * (1 - alpha) / sims)
