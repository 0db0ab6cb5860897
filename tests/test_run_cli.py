"""End to end: `evalharness run` in real subprocesses on real Meta-World, real run files."""

import subprocess
import sys

import pytest

from evalharness.executors.local import LocalExecutor, WorkerSpec
from evalharness.record.reader import read_run
from evalharness.scenarios import load_scenario

ORACLE = ["--policy", "plugin:oracle", "--policy-arg", "noise_std=0.8", "--suite", "smoke"]


def outcomes(path):
    frame = read_run(path).trials
    return {row.key: (bool(row.success), int(row.steps), row.status) for row in frame.itertuples()}


@pytest.fixture(scope="module")
def two_worker_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "w2.mcap"
    proc = subprocess.run(
        [sys.executable, "-m", "evalharness", "run", *ORACLE, "--workers", "2", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    return out, proc


def test_run_writes_every_trial_and_prints_the_table(two_worker_run):
    out, proc = two_worker_run
    run = read_run(out)
    assert run.complete and len(run.trials) == 8 == run.info["suite"]["n_trials"]
    assert sorted(run.trials["key"]) == sorted(str(t.key) for t in load_scenario("smoke").trials())
    code = run.info["policy"].pop("code")
    assert run.info["policy"] == {
        "spec": "plugin:oracle",
        "args": {"noise_std": 0.8},
        "checkpoint": None,
        "checkpoint_digest": None,
    }
    assert code["distribution"] == "evalharness" and code["entry_point"].startswith("evalharness")
    assert {"scipy", "statsmodels"} <= set(code["frameworks"])
    for task in ("reach-v3", "drawer-close-v3", "pooled"):
        assert task in proc.stdout
    assert "95% CI (Wilson)" in proc.stdout and "run file:" in proc.stdout


def test_outcomes_do_not_depend_on_workers_or_order(two_worker_run, tmp_path, cli):
    out2, _ = two_worker_run
    out1 = tmp_path / "w1.mcap"
    proc = cli("run", *ORACLE, "--workers", "1", "--out", str(out1), "--quiet")
    assert proc.returncode == 0, proc.stderr
    reference = outcomes(out1)
    assert reference == outcomes(out2)
    assert len({s for s, _, _ in reference.values()}) == 2, "want both outcomes in the sample"
    # same trials, scheduled in reverse order on two workers, in-process executor API
    trials = load_scenario("smoke").trials()[::-1]
    got = {}
    spec = WorkerSpec("metaworld", "plugin:oracle", None, {"noise_std": 0.8})
    LocalExecutor(spec, workers=2).run(
        trials, lambda r: got.__setitem__(str(r.key), (r.success, r.steps, r.status))
    )
    assert got == reference


def test_a_trial_alone_matches_the_full_run(two_worker_run, tmp_path, cli):
    out2, _ = two_worker_run
    alone = tmp_path / "alone.mcap"
    proc = cli(
        "run",
        *ORACLE,
        "--tasks",
        "drawer-close-v3",
        "--episodes",
        "2",
        "--trials",
        "1",
        "--workers",
        "1",
        "--out",
        str(alone),
        "--quiet",
    )
    assert proc.returncode == 0, proc.stderr
    full = outcomes(out2)
    single = outcomes(alone)
    assert set(single) == {"smoke/drawer-close-v3/0/0", "smoke/drawer-close-v3/1/0"}
    for key, value in single.items():
        assert full[key] == value
    assert read_run(alone).info["suite"]["overrides"] == {
        "tasks": ["drawer-close-v3"],
        "episodes": 2,
        "trials": 1,
    }


def test_third_party_plugin_end_to_end(tmp_path, cli):
    out = tmp_path / "tp.mcap"
    proc = cli(
        "run",
        "--policy",
        "plugin:testplugin_noise",
        "--policy-arg",
        "scale=0.2",
        "--suite",
        "smoke",
        "--episodes",
        "1",
        "--trials",
        "1",
        "--out",
        str(out),
        "--quiet",
    )
    assert proc.returncode == 0, proc.stderr
    frame = read_run(out).trials
    assert len(frame) == 2 and (frame["status"] == "ok").all()
    assert (frame["steps"] == 120).all()  # random actions never solve it: horizon reached
    assert frame["metric.mean_abs_action"].between(0.05, 0.5).all()


def test_help_does_not_import_simulators():
    code = (
        "import sys\nfrom evalharness.cli import cli\n"
        "try:\n    cli.main(['--help'], standalone_mode=False)\nexcept SystemExit:\n    pass\n"
        "heavy = [m for m in ('mujoco', 'metaworld', 'robosuite', 'torch', 'pandas') "
        "if m in sys.modules]\nassert not heavy, heavy\nprint('light')"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0 and "light" in proc.stdout, proc.stderr


@pytest.mark.parametrize(
    "args,message",
    [
        (["--suite", "nosuch"], "unknown suite 'nosuch'"),
        (["--suite", "smoke", "--tasks", "reach-v9"], "unknown task 'reach-v9'"),
        (["--suite", "smoke", "--trials", "-2"], "Invalid value for '--trials'"),
        (["--suite", "smoke", "--workers", "0"], "Invalid value for '--workers'"),
        (["--suite", "smoke", "--policy-arg", "noise_std=-1"], "noise_std must be a number >= 0"),
        (["--suite", "smoke", "--checkpoint", "/nonexistent/ck.pt"], "checkpoint not found"),
        (["--suite", "smoke", "--checkpoint", __file__], "plugin 'oracle' takes no checkpoint"),
    ],
)
def test_bad_input_exits_2_with_one_line(args, message, tmp_path, cli):
    proc = cli("run", "--policy", "plugin:oracle", *args, "--out", str(tmp_path / "x.mcap"))
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (tmp_path / "x.mcap").exists()


def test_existing_output_is_never_overwritten(tmp_path, cli):
    out = tmp_path / "keep.mcap"
    out.write_bytes(b"precious")
    proc = cli("run", *ORACLE, "--out", str(out))
    assert proc.returncode == 2 and "already exists" in proc.stderr
    assert out.read_bytes() == b"precious"


def test_listing_commands(cli):
    proc = cli("policies")
    assert proc.returncode == 0
    assert "plugin:testplugin_broken  broken" in proc.stdout
    assert "plugin:testplugin_noise   ok" in proc.stdout
    proc = cli("suites")
    assert proc.returncode == 0 and "metaworld-mt10" in proc.stdout and "smoke" in proc.stdout


def test_default_run_file_names_carry_the_plan_size():
    """Two plan sizes of one policy on one suite never share a default run file (a second run
    with --trials 2 would otherwise be refused as the first one's file)."""
    from pathlib import Path

    from evalharness.runner import default_out
    from evalharness.scenarios import parse_scenario

    root = Path(__file__).resolve().parents[1]
    suite = parse_scenario((root / "scenarios" / "metaworld-mt10.toml").read_text(), "mt10")
    names = {
        default_out("plugin:oracle", suite),
        default_out("plugin:oracle", suite.narrow(None, None, 1, None)),
        default_out("plugin:oracle", suite.narrow(None, None, 2, None)),
        default_out("plugin:oracle", suite.narrow(None, 2, 2, None)),
        default_out("plugin:oracle", suite.narrow(["reach-v3"], 2, 2, None)),
        default_out("plugin:oracle", suite.narrow(["push-v3"], 2, 2, None)),
    }
    assert len(names) == 6
    assert default_out("plugin:oracle", suite) == Path("runs/metaworld-mt10-oracle-seed42.mcap")
    assert default_out("plugin:oracle", suite.narrow(["reach-v3"], 2, 3, None)).name.startswith(
        "metaworld-mt10-oracle-seed42-e2-t3-1tasks"
    )
