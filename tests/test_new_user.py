"""What a new user hit in their first hour (issue 10), one test per defect: exit codes, visible
errors, option typos, resume holes, what is printed, and the command line's vocabulary. Real
subprocesses, real simulations, real run files."""

import json
import os
import shlex
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from helpers import SCENARIO, write_run
from markdown_it import MarkdownIt

from evalharness.analysis.summary import summarize
from evalharness.compare import stage_rows
from evalharness.record.reader import read_run

HERE = Path(__file__).parent
ROOT = HERE.parent
FAULTS = str(HERE / "fault_policies.py")
SMOKE = ["--suite", "smoke", "--quiet"]


def one_line_error(proc, code=2):
    assert proc.returncode == code, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    return lines[0]


def synthetic(path, outcome=lambda t: (True, "ok"), **kwargs):
    write_run(path, outcome, **kwargs)
    return path


# 1. Output paths in missing directories are created, as `run --output` does.
def test_every_output_path_creates_its_directory(tmp_path, cli):
    a = synthetic(tmp_path / "a.mcap")
    b = synthetic(tmp_path / "b.mcap", lambda t: (t.key.trial % 2 == 0, "ok"))
    html = tmp_path / "missing" / "dir" / "x.html"
    assert cli("compare", str(a), str(b), "--format", "html", "-o", str(html)).returncode == 0
    assert html.read_text().startswith("<!doctype html>")
    junit = tmp_path / "j" / "k" / "gate.xml"
    summary = tmp_path / "s" / "t" / "summary.md"
    gate = cli(
        "gate", str(a), str(b), "--junit", str(junit), env={"GITHUB_STEP_SUMMARY": str(summary)}
    )
    assert gate.returncode in (0, 1) and "Traceback" not in gate.stderr
    assert ET.parse(junit).getroot().tag == "testsuites"
    assert summary.read_text().startswith("## evalharness gate")
    repaired = tmp_path / "r" / "s" / "fixed.mcap"
    assert cli("inspect", str(a), "--repair", str(repaired)).returncode == 0
    assert len(read_run(repaired).trials) == len(read_run(a).trials)


def test_unwritable_report_paths_are_exit_2_not_a_verdict(tmp_path, cli):
    a = synthetic(tmp_path / "a.mcap")
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    bad = str(blocker / "sub" / "out")
    for args, env in (
        (["compare", str(a), str(a), "-o", bad], None),
        (["gate", str(a), str(a), "--junit", bad], None),
        (["gate", str(a), str(a)], {"GITHUB_STEP_SUMMARY": bad}),
        (["inspect", str(a), "--repair", bad], None),
    ):
        proc = cli(*args, env=env)
        assert "cannot create output directory" in one_line_error(proc), args
        assert "PASS" not in proc.stdout  # no verdict printed before the failure


# 2. Ctrl-C during sweep or variance: exit 130, the resume hint, no traceback.
def _interrupt_after(args, watch, cwd):
    proc = subprocess.Popen(
        [sys.executable, "-m", "evalharness", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        cwd=cwd,
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        files = list(watch.glob("*.mcap")) if watch.exists() else []
        if files and any(len(read_run(f).trials) >= 2 for f in files if f.stat().st_size):
            break
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    return proc.returncode, err


@pytest.mark.parametrize("study", ["sweep", "variance"])
def test_ctrl_c_during_a_study_exits_130_with_the_resume_hint(study, tmp_path, cli):
    for e in (1, 2):
        (tmp_path / f"ck_{e}.txt").write_text("not used by the policy")
    common = ["--policy", f"{FAULTS}:Slow", "--policy-arg", "delay=0.01", *SMOKE, "--workers", "1"]
    common += ["--tasks", "reach-v3"]  # 4 trials a run: interrupted in the first, then resumed
    out = tmp_path / "study"
    if study == "sweep":
        args = [
            "sweep",
            *common,
            "--checkpoints",
            str(tmp_path / "ck_{epoch}.txt"),
            "--epochs",
            "1,2",
        ]
    else:
        args = ["variance", *common, "--trials-per-episode", "2", "--repeats", "2"]
    args += ["--out-dir", str(out), "--force"]
    code, err = _interrupt_after(args, out, tmp_path)
    assert code == 130, err
    assert "Traceback" not in err and "resume with:" in err
    hint = err.strip().splitlines()[-1].strip()
    assert hint.startswith(f"evalharness {study} ") and "--force" not in hint
    resumed = cli(*shlex.split(hint)[1:], cwd=tmp_path)  # the printed command continues the study
    assert resumed.returncode == 0, resumed.stderr
    assert "report:" in resumed.stdout


# 3. --errors exclude that empties everything, or one task.
def test_errors_exclude_that_empties_the_table_or_a_task(tmp_path, cli):
    base = synthetic(tmp_path / "base.mcap")
    all_bad = synthetic(tmp_path / "bad.mcap", lambda t: (False, "error"))
    push_bad = synthetic(
        tmp_path / "push.mcap", lambda t: (True, "error" if t.key.task == "push-v3" else "ok")
    )
    line = one_line_error(cli("compare", str(base), str(all_bad), "--errors", "exclude"))
    assert "every one of the 24 paired trials has an error or timeout" in line
    one_line_error(cli("gate", str(base), str(all_bad), "--errors", "exclude"))
    shown = cli("compare", str(base), str(push_bad), "--errors", "exclude")
    assert shown.returncode == 0
    assert "NOT TESTED: task push-v3: all its 12 pairs excluded" in shown.stdout
    assert "task push-v3 is not tested" in shown.stderr
    gate = cli("gate", str(base), str(push_bad), "--errors", "exclude")
    assert gate.returncode == 1 and "task push-v3 is not tested" in gate.stdout
    assert gate.stdout.startswith("FAIL: infrastructure")  # the errors fail their own check
    tolerant = cli(
        "gate", str(base), str(push_bad), "--max-error-rate", "1", "--allow-inconclusive"
    )  # 12 identical pairs cannot rule out 5 points
    assert tolerant.returncode == 0 and "task push-v3 is not tested" in tolerant.stdout
    junit = tmp_path / "per-task.xml"
    per_task = cli(
        "gate", str(base), str(push_bad), "--per-task", "--max-error-rate", "1",
        "--junit", str(junit),
    )  # fmt: skip
    assert per_task.returncode == 1  # a task that could not be tested cannot pass
    assert "push-v3: not tested: all its 12 pairs were excluded" in per_task.stdout
    cases = {c.get("name"): c for c in ET.parse(junit).getroot().iter("testcase")}
    assert cases["no-regression[push-v3]"].find("failure") is not None
    assert cases["no-regression[reach-v3]"].find("failure") is None


# 4. Every subcommand, bad inputs and unwritable outputs: a documented exit code, no traceback.
def _bad_invocations(tmp_path):
    good = synthetic(tmp_path / "good.mcap")
    notmcap = tmp_path / "notes.mcap"
    notmcap.write_text("notes\n")
    future = synthetic(tmp_path / "future.mcap", info_extra={"schema_version": 99})
    truncated = tmp_path / "cut.mcap"
    truncated.write_bytes(good.read_bytes()[:700])
    blocker = tmp_path / "blocker"
    blocker.write_text("x")
    unwritable = str(blocker / "x" / "out")
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text(SCENARIO.replace("horizon", "horizn"))
    run = ["run", "--policy", "plugin:oracle", "--suite", "smoke", "--quiet"]
    rows = {
        "run": [
            ["run", "--policy", "plugin:oracle", "--suite", "smoke", "--executor", "spark"],
            ["run", "--policy", "plugin:oracle", *SMOKE, "--policy-gpus", "-1"],
            ["run", "--policy", "plugin:oracle", *SMOKE, "--reply-timeout", "5"],
            ["run", "--policy", "plugin:oracle", *SMOKE, "--policy-instances", "2"],
            ["run", "--policy", "plugin:oracle", *SMOKE, "--reply-timeout", "0"],
            ["run", "--policy", "plugin:oracle", *SMOKE, "--executor", "ray", "--ray-address", "x"],
            [
                "run",
                "--policy",
                "plugin:oracle",
                *SMOKE,
                "--executor",
                "ray",
                "--ray-address",
                "127.0.0.1:1",
            ],
            [*run[:-3], "--suite", "nope"],
            [*run, "--tasks", ""],
            [*run, "--tasks", ","],
            [*run, "--episodes", "0"],
            [*run, "--workers", "0"],
            [*run, "--trial-timeout", "-1"],
            [*run, "--trial-timeout", "nan"],
            [*run, "--max-errors", "-1"],
            [*run, "--ray-address", "127.0.0.1:6379"],  # no --executor ray: refused, not local
            [*run, "--policy-gpus", "1"],
            [*run, "--max-batch", "4"],
            [*run, "--seed", "-5"],
            [*run, "--trials", "x"],
            [*run, "-o", unwritable],
            [*run, "-o", str(tmp_path)],
            [*run, "--resume", "--force"],
            [*run, "--retry-errors", "--force"],
            [*run, "--policy-arg", "=3"],
            [*run, "--checkpoint", str(tmp_path / "none.pt")],
            ["run", "--policy", "plugin:nope", "--suite", "smoke"],
            ["run", "--policy", "plugin:oracle", "--suite", str(bad_toml)],
            ["run", "--suite", "smoke"],
            ["run", "--bogus"],
        ],
        "compare": [
            ["compare", str(good)],
            ["compare", str(good), str(notmcap)],
            ["compare", str(good), str(future)],
            ["compare", str(good), str(tmp_path / "missing.mcap")],
            ["compare", str(good), str(good), "--alpha", "0"],
            ["compare", str(good), str(good), "--alpha", "1.5"],
            ["compare", str(good), str(good), "--threshold", "0"],
            ["compare", str(good), str(good), "--format", "docx"],
            ["compare", str(good), str(good), "--label", "one"],
            ["compare", str(good), str(good), "-o", unwritable],
            ["compare", str(good), str(good), "-o", str(tmp_path)],
            ["compare", str(good), str(truncated)],
        ],
        "gate": [
            ["gate", str(good)],
            ["gate", str(good), str(good), str(good)],
            ["gate", str(good), "--candidate", str(good), "--baseline", str(good)],
            ["gate", str(notmcap), str(good)],
            ["gate", str(good), str(good), "--alpha", "-1"],
            ["gate", str(good), str(good), "--min-discordant", "-2"],
            ["gate", str(good), str(good), "--junit", unwritable],
            ["gate", str(good), str(good), "--junit", str(tmp_path)],
            ["gate", str(good), str(good), "--require", "perfection"],
        ],
        "inspect": [
            ["inspect"],
            ["inspect", str(notmcap)],
            ["inspect", str(future)],
            ["inspect", str(tmp_path / "missing.mcap")],
            ["inspect", str(good), "--repair", unwritable],
            ["inspect", str(good), "--repair", str(good)],
        ],
        "plan": [
            ["plan", "--p10", "0.05", "--p01", "0.45", "--power", "1.2"],
            ["plan", "--p10", "0.05", "--p01", "0.45", "--alpha", "0"],
            ["plan", "--p10", "-0.1", "--p01", "0.45"],
            ["plan", "--p10", "0.6", "--p01", "0.6"],
            ["plan", "--p10", "0.2", "--p01", "0.2"],
            ["plan", "--p10", "x", "--p01", "0.2"],
            ["plan", "--p10", "nan", "--p01", "0.4"],
            ["plan", "--p10", "0.1", "--p01", "0.4", "--power", "nan"],
            ["plan", "--p10", "0.1", "--p01", "0.4", "--alpha", "inf"],
        ],
        "sweep": [
            ["sweep", "--policy", "plugin:oracle", "--suite", "smoke", "--checkpoints", "x.pt"],
            [
                "sweep",
                "--policy",
                "plugin:oracle",
                "--suite",
                "smoke",
                "--checkpoints",
                "{epoch}.pt",
            ],
            [
                "sweep",
                "--policy",
                "plugin:oracle",
                "--suite",
                "smoke",
                "--checkpoints",
                "c{epoch}",
                "--epochs",
                "a,b",
            ],
            [
                "sweep",
                "--policy",
                "plugin:oracle",
                "--suite",
                "smoke",
                "--checkpoints",
                "c{epoch}",
                "--epochs",
                "0",
            ],
            [
                "sweep",
                "--policy",
                "plugin:oracle",
                "--suite",
                "smoke",
                "--checkpoints",
                str(good).replace("good", "{epoch}"),
                "--epochs",
                "1",
                "--out-dir",
                unwritable,
            ],
        ],
        "variance": [
            ["variance", "--policy", "plugin:oracle", "--suite", "smoke", "--repeats", "1"],
            [
                "variance",
                "--policy",
                "plugin:oracle",
                "--suite",
                "smoke",
                "--trials-per-episode",
                "0",
            ],
            ["variance", "--policy", "plugin:oracle", "--suite", "smoke", "--tasks", "reach"],
            [
                "variance",
                "--policy",
                "plugin:oracle",
                "--suite",
                "smoke",
                "--trials-per-episode",
                "1",
                "--repeats",
                "2",
                "--out-dir",
                unwritable,
            ],
        ],
        "train": [
            ["train", "--policy", "early_fusion", "--tasks", "reach-v7"],
            ["train", "--policy", "mid_fusion", "--tasks", "reach-v3"],
            ["train", "--policy", "early_fusion", "--tasks", "reach-v3", "--epochs", "x"],
            ["train", "--policy", "early_fusion", "--tasks", "reach-v3", "--demos", "0"],
        ],
        "suites": [["suites", "--tasks", "nope"], ["suites", "--bogus"]],
        "policies": [["policies", "extra"]],
        "report": [
            ["report", str(good), str(good), "-o", str(tmp_path / "r.txt")],
            ["report", str(good), "-o", str(tmp_path / "r.html")],
            ["report", str(good), str(tmp_path / "missing.mcap"), "-o", str(tmp_path / "r.html")],
            ["report", str(good), str(good)],
        ],
        "correlate": [
            ["correlate", str(good), "--metric", "nope"],
            ["correlate", str(good)],
            ["correlate", str(tmp_path / "missing.mcap"), "--metric", "x"],
            ["correlate", str(good), "--metric", "x", "--by", "scene"],
        ],
        "record": [
            ["record", "examples/real-robot/g1-pick-place.toml", "--out-dir", str(tmp_path / "r")],
            ["record", "import", str(tmp_path / "none.csv"), "--suite", "smoke", "--out-dir", "x"],
            [
                "record",
                "import",
                str(good),
                "--suite",
                str(ROOT / "examples/real-robot/g1-pick-place.toml"),
                "--out-dir",
                str(tmp_path / "r"),
            ],
            ["record", "nope.toml", "--policies", "a,b", "--out-dir", str(tmp_path / "r")],
        ],
        "runtime": [
            ["runtime", "install", "libro"],
            ["runtime", "install"],
            ["runtime", "bogus"],
            ["runtime", "list", "extra"],
        ],
        "replay": [
            ["replay", str(good), "-o", str(tmp_path / "r.mcap")],
            ["replay", str(good), "--all", "--failures", "-o", str(tmp_path / "r.mcap")],
            ["replay", str(good), "--trial", "smoke/nope/0/0", "-o", str(tmp_path / "r.mcap")],
            ["replay", str(tmp_path / "missing.mcap"), "--all", "-o", str(tmp_path / "r.mcap")],
            ["replay", str(good), "--all", "-o", str(good)],
            ["replay", str(good), "--all", "-o", str(tmp_path / "r.mcap"), "--cameras", ","],
            ["replay", str(good), "--all"],
            ["replay", str(good), "--all", "--video", str(tmp_path / "v"), "--camera-size", "31"],
        ],
        "view": [
            ["view", str(tmp_path / "missing.mcap")],
            ["view", str(tmp_path)],
            ["view", str(notmcap)],
            ["view", str(good), "--port", "70000"],
            ["view", str(good), "--host", "192.0.2.1"],  # not an address of this machine
        ],
        "export": [
            ["export", str(good), "--all"],
            ["export", str(good), "--lerobot", str(tmp_path / "ds")],
            ["export", str(good), "--lerobot", str(tmp_path / "ds"), "--all", "--successes"],
            ["export", str(tmp_path / "missing.mcap"), "--lerobot", str(tmp_path / "ds"), "--all"],
            ["export", str(good), "--lerobot", str(tmp_path / "ds"), "--all", "--camera-size", "8"],
        ],
        "serve": [
            ["serve", "--policy", "plugin:oracle", "--port", "0", "--host", "0.0.0.0"],
            ["serve", "--policy", f"lerobot:{tmp_path / 'no-policy'}", "--port", "0"],
            ["serve", "--policy", "plugin:nope", "--port", "0"],
            ["serve", "--policy", "plugin:oracle", "--port", "70000"],
            ["serve", "--policy", "remote:127.0.0.1:1", "--port", "0"],
            ["serve", "--policy", "plugin:oracle", "--port", "0", "--max-batch", "0"],
            ["serve", "--policy", "plugin:oracle", "--port", "0", "--max-wait-ms", "nan"],
            ["serve", "--policy", "plugin:oracle", "--port", "0", "--instances", "2"],
            ["serve", "--policy", "plugin:oracle", "--port", "0", "--idle-timeout", "0"],
            ["serve", "--policy", "plugin:oracle", "--port", "0", "--max-connections", "0"],
            ["serve", "--policy", "plugin:oracle"],
        ],
    }
    return rows


def test_no_subcommand_crashes_on_bad_input(tmp_path, cli):
    rows = _bad_invocations(tmp_path)
    from evalharness.cli import _COMMANDS

    assert set(rows) == set(_COMMANDS)  # every subcommand is in the sweep
    every = [args for invocations in rows.values() for args in invocations]
    with ThreadPoolExecutor(3) as pool:  # independent processes: both cores busy
        procs = list(pool.map(lambda args: cli(*args, cwd=tmp_path), every))
    for args, proc in zip(every, procs, strict=True):
        # every row is bad input: refused with exit 2 and one line, never run or crashed
        assert proc.returncode == 2, (args, proc.returncode, proc.stdout, proc.stderr)
        assert "Traceback" not in proc.stderr, (args, proc.stderr)
        assert proc.stderr.strip().splitlines()[-1].startswith("error: "), args


def test_a_closed_pipe_is_not_read_as_gate_failed(tmp_path):
    a = synthetic(tmp_path / "a.mcap")
    gate = ["gate", str(a), str(a), "--allow-inconclusive"]  # 24 identical pairs
    for args in (gate, ["suites"], ["compare", str(a), str(a)]):
        proc = subprocess.run([sys.executable, "-m", "evalharness", *args], capture_output=True)
        assert proc.returncode == 0
        reader, writer = os.pipe()
        os.close(reader)  # nobody reads: the first write meets a closed pipe
        closed = subprocess.run(
            [sys.executable, "-m", "evalharness", *args], stdout=writer, stderr=subprocess.PIPE
        )
        os.close(writer)
        assert closed.returncode not in (0, 1), (args, closed.returncode)  # SIGPIPE, not "failed"
        assert b"Traceback" not in closed.stderr


def test_debug_shows_the_traceback_and_keeps_the_exit_code(tmp_path, cli):
    proc = cli("--debug", "inspect", str(tmp_path / "missing.mcap"))
    assert proc.returncode == 2
    assert "Traceback" in proc.stderr and proc.stderr.strip().splitlines()[-1].startswith("error:")


def test_a_plugin_without_close_is_fine_and_its_refusal_is_exit_2(tmp_path, cli):
    plugin = tmp_path / "noclose.py"
    plugin.write_text(
        "import numpy as np\n"
        "class P:\n"
        "    def __init__(self, checkpoint=None, refuse=False): self.refuse = refuse\n"
        "    def validate(self, adapter, tasks):\n"
        "        if self.refuse: raise ValueError('not this suite')\n"
        "    def reset(self, ctx): self.ctx = ctx\n"
        "    def act(self, obs): return np.zeros(self.ctx.action_dim)\n"
    )
    args = ["run", "--policy", f"{plugin}:P", *SMOKE, "--episodes", "1", "--trials", "1"]
    assert cli(*args, "-o", str(tmp_path / "a.mcap"), "--workers", "2").returncode == 0
    refused = cli(*args, "--policy-arg", "refuse=true", "-o", str(tmp_path / "b.mcap"))
    assert "refuses suite 'smoke': not this suite" in one_line_error(refused)


# 5. Errors are visible: a summary of the distinct messages; all-error runs exit 3.
def test_errors_are_summarized_and_an_all_error_run_exits_3(tmp_path, cli):
    out = tmp_path / "raise.mcap"
    proc = cli(
        "run", "--policy", f"{FAULTS}:Raise", "--policy-arg", 'task="*"', *SMOKE, "-o", str(out)
    )
    assert proc.returncode == 3, proc.stderr
    assert "failed trials: 8 (1 distinct error message(s))" in proc.stdout
    row = next(line for line in proc.stdout.splitlines() if "8 x ERROR" in line)
    assert "RuntimeError: policy exploded on purpose" in row and "(e.g. smoke/" in row
    assert "every one of the 8 trials" in one_line_error(proc, 3)
    shown = cli("inspect", str(out))
    assert shown.returncode == 0 and "8 x ERROR RuntimeError: policy exploded" in shown.stdout
    some = tmp_path / "one.mcap"
    proc = cli("run", "--policy", f"{FAULTS}:Raise", *SMOKE, "-o", str(some))
    assert proc.returncode == 0  # one failed trial of eight: a result, with the error listed
    assert "1 x ERROR RuntimeError: policy exploded on purpose" in proc.stdout
    assert "(e.g. smoke/reach-v3/0/1)" in proc.stdout


# 6. A typo in a scenario's [options] is caught before any trial.
def test_unknown_scenario_option_is_refused_before_any_trial(tmp_path, cli):
    scenario = tmp_path / "typo.toml"
    scenario.write_text(
        'name = "typo"\nadapter = "robosuite"\nseed = 1\nepisodes = 1\ntrials = 1\nhorizon = 5\n'
        '[options]\ncamra_obs = true\n[[tasks]]\nname = "Lift"\n'
    )
    out = tmp_path / "typo.mcap"
    line = one_line_error(
        cli("run", "--policy", "plugin:random", "--suite", str(scenario), "-o", str(out))
    )
    assert "unknown robosuite option 'camra_obs' (did you mean 'camera_obs'?)" in line
    assert not out.exists()
    scenario.write_text(
        SCENARIO.replace(
            'name = "push-v3"', 'name = "push-v3"\noptions = { goal_observabel = false }'
        )
    )
    line = one_line_error(
        cli("run", "--policy", "plugin:random", "--suite", str(scenario), "-o", str(out))
    )
    assert "tasks[1] (push-v3).options" in line and "did you mean 'goal_observable'" in line


# 7. The reference early_fusion refuses other suites and untrained tasks at validation.
def test_reference_policy_refuses_what_it_cannot_run(tiny_checkpoints, tmp_path, cli):
    out_dir, _ = tiny_checkpoints
    ckpt = str(out_dir / "early_fusion" / "epoch_2.pt")
    base = ["run", "--policy", "plugin:early_fusion", "--checkpoint", ckpt, "--quiet"]
    out = tmp_path / "x.mcap"
    line = one_line_error(cli(*base, "--suite", "robosuite", "--tasks", "Lift", "-o", str(out)))
    assert "reads Meta-World observations" in line and "'robosuite'" in line
    line = one_line_error(cli(*base, "--suite", "smoke", "-o", str(out)))
    assert "trained on reach-v3, not drawer-close-v3" in line
    assert not out.exists()


# 8. --tasks "" is an error, not the whole suite.
def test_empty_tasks_option_is_an_error(tmp_path, cli):
    line = one_line_error(
        cli(
            "run",
            "--policy",
            "plugin:oracle",
            *SMOKE,
            "--tasks",
            "",
            "-o",
            str(tmp_path / "e.mcap"),
        )
    )
    assert "--tasks names no task" in line


# 9. --resume --retry-errors re-runs the error trials; one record per key.
def test_retry_errors_completes_a_run_once_the_cause_is_gone(tmp_path, cli):
    flag = tmp_path / "fault-on"
    flag.write_text("1")
    env = {"EVALHARNESS_TEST_FAULT": str(flag)}
    args = ["run", "--policy", f"{FAULTS}:Flaky", *SMOKE, "--workers", "2"]
    out = tmp_path / "flaky.mcap"
    assert cli(*args, "-o", str(out), env=env).returncode == 0
    first = read_run(out)
    assert (first.trials["status"] == "error").sum() == 1
    flag.unlink()
    plain = cli(*args, "-o", str(out), "--resume", env=env)
    assert plain.returncode == 0 and "0 to run" in plain.stderr  # errors stay without the flag
    retried = cli(*args, "-o", str(out), "--resume", "--retry-errors", env=env)
    assert retried.returncode == 0, retried.stderr
    assert "1 error/timeout trials to retry" in retried.stderr
    final = read_run(out)
    assert final.complete and len(final.trials) == 8 and final.trials["key"].is_unique
    assert (final.trials["status"] == "ok").all()
    assert final.info["resumes"][-1]["retried"] == 1
    reference = tmp_path / "reference.mcap"
    assert cli(*args, "-o", str(reference), env=env).returncode == 0
    cols = ["key", "success", "steps"]
    assert final.trials[cols].equals(read_run(reference).trials[cols])


def test_studies_retry_their_error_trials(tmp_path, cli):
    flag = tmp_path / "fault-on"
    flag.write_text("1")
    env = {"EVALHARNESS_TOKEN": "unused", "EVALHARNESS_TEST_FAULT": str(flag)}
    (tmp_path / "ck_1.txt").write_text("x")
    args = [
        "sweep", "--policy", f"{FAULTS}:Flaky", *SMOKE, "--workers", "1",
        "--checkpoints", str(tmp_path / "ck_{epoch}.txt"), "--epochs", "1",
        "--out-dir", str(tmp_path / "sweep"),
    ]  # fmt: skip
    first = cli(*args, env=env)
    assert first.returncode == 0, first.stderr
    assert "epoch_1.mcap: failed trials: 1" in first.stdout
    flag.unlink()
    again = cli(*args, "--retry-errors", env=env)
    assert again.returncode == 0, again.stderr
    assert "failed trials" not in again.stdout
    assert (read_run(tmp_path / "sweep" / "epoch_1.mcap").trials["status"] == "ok").all()


# 10. --resume refuses a changed policy file; the run info records the code identity.
def test_resume_refuses_changed_policy_code(tmp_path, cli):
    plugin = tmp_path / "mine.py"
    plugin.write_text(
        "import numpy as np\n"
        "class P:\n"
        "    def __init__(self, checkpoint=None): pass\n"
        "    def reset(self, ctx): self.ctx = ctx\n"
        "    def act(self, obs): return self.ctx.noise.uniform(-1, 1, self.ctx.action_dim)\n"
        "    def close(self): pass\n"
    )
    out = tmp_path / "mine.mcap"
    args = [
        "run",
        "--policy",
        f"{plugin}:P",
        *SMOKE,
        "--episodes",
        "1",
        "--trials",
        "1",
        "-o",
        str(out),
    ]
    assert cli(*args).returncode == 0
    code = read_run(out).info["policy"]["code"]
    assert code["file"] == "mine.py" and code["sha256"].startswith("sha256:")
    assert {"torch", "scipy", "statsmodels"} <= set(code["frameworks"])
    before = out.read_bytes()
    plugin.write_text(
        plugin.read_text().replace(
            "uniform(-1, 1, self.ctx.action_dim)", "uniform(0, 0, self.ctx.action_dim)"
        )
    )
    line = one_line_error(cli(*args, "--resume"))
    assert "cannot resume" in line and "policy code: sha256" in line and "--force" in line
    assert out.read_bytes() == before
    assert cli(*args, "--force").returncode == 0


# 11. Markdown output parses as tables, with as many cells per row as headers.
def _tables(markdown):
    html = MarkdownIt("commonmark").enable("table").render(markdown)
    import re

    tables = re.findall(r"<table>(.*?)</table>", html, re.S)
    out = []
    for table in tables:
        rows = re.findall(r"<tr>(.*?)</tr>", table, re.S)
        out.append([len(re.findall(r"<t[hd][ >]", r)) for r in rows])
    return html, out


def test_markdown_tables_render_as_tables(tmp_path, cli):
    a = synthetic(tmp_path / "a.mcap")
    b = synthetic(tmp_path / "b.mcap", lambda t: (t.key.trial % 2 == 0, "ok"))
    md = cli("compare", str(a), str(b), "--format", "md")
    assert md.returncode == 0
    html, tables = _tables(md.stdout)
    assert len(tables) == 3  # the results, the stage table and the per-stage tests
    for cells in tables:
        assert len(set(cells)) == 1, cells
    assert "success | grasped" in html  # the escaped pipe shows as text in its header cell
    summary = tmp_path / "summary.md"
    cli("gate", str(a), str(b), env={"GITHUB_STEP_SUMMARY": str(summary)})
    _, tables = _tables(summary.read_text())
    assert len(tables) == 3 and all(len(set(c)) == 1 for c in tables)


# 12. The pooled row says what it is; the task mean shows beside it when they differ.
UNEQUAL = """
name = "unequal"
adapter = "metaworld"
seed = 3
episodes = 1
trials = 2
horizon = 10
[[tasks]]
name = "reach-v3"
episodes = 8
[[tasks]]
name = "door-open-v3"
"""


def test_pooled_row_and_task_mean_are_labelled(tmp_path, cli):
    rows = summarize([("reach", "ok", True)] * 8 + [("door", "ok", False)] * 2, ["reach", "door"])
    pooled, mean = rows[-2], rows[-1]
    assert (pooled.task, pooled.successes, pooled.trials) == ("pooled", 8, 10)
    assert (mean.task, mean.rate) == ("task mean", 0.5)
    equal = summarize([("reach", "ok", True)] * 2 + [("door", "ok", False)] * 2)
    assert [r.task for r in equal][-1] == "pooled"  # equal weights: the two are the same
    run = synthetic(
        tmp_path / "u.mcap", lambda t: (t.key.task == "reach-v3", "ok"), scenario_text=UNEQUAL
    )
    lines = cli("inspect", str(run)).stdout.splitlines()
    assert next(x for x in lines if x.startswith("pooled")).split()[1:3] == ["16/18", "88.9"]
    mean_row = next(x for x in lines if x.startswith("task mean")).split()
    assert mean_row[2:6] == ["2", "tasks", "50.0", "-"]
    sweep_md = (ROOT / "reports/sweep-early-fusion/sweep.md").read_text()
    assert "selected by the pooled success rate over all trials" in sweep_md


# 13. The stage chain and "overall" agree: overall is the product of the chain.
def test_stage_overall_is_the_product_of_the_chain():
    import pandas as pd

    rng = np.random.default_rng(5)
    n = 200
    near = rng.random(n) < 0.8
    grasp = near & (rng.random(n) < 0.6)
    success = (grasp & (rng.random(n) < 0.7)) | (~grasp & (rng.random(n) < 0.2))
    frame = pd.DataFrame({"stage.near": near, "stage.grasp": grasp, "success": success})
    row = stage_rows("r", frame, ["near", "grasp"])
    chain = np.prod([rate for _, rate in row.stages])
    assert row.n == n
    assert row.overall == pytest.approx(chain, abs=1e-12)
    assert row.overall == pytest.approx(np.mean(near & grasp & success))
    assert row.success == pytest.approx(np.mean(success)) and row.success > row.overall


# 14. evalharness-train: typos, overwriting, its usage line.
def test_train_command_refuses_typos_and_overwrites(tmp_path):
    train = [sys.executable, "-c", "from evalharness.cli.train import main; main()"]

    def run(*args):
        return subprocess.run([*train, *args], capture_output=True, text=True, cwd=tmp_path)

    helped = run("--help")
    assert helped.returncode == 0 and "Usage: evalharness-train [OPTIONS]" in helped.stdout
    typo = run("--policy", "early_fusion", "--tasks", "reach-v7", "--epochs", "1", "--demos", "1")
    assert "unknown Meta-World task 'reach-v7' (did you mean 'reach-v3'?)" in one_line_error(typo)
    args = [
        "--policy",
        "baseline",
        "--tasks",
        "reach-v3",
        "--epochs",
        "1,2",
        "--demos",
        "1",
        "--out-dir",
        "ck",
    ]
    assert run(*args).returncode == 0
    again = run(*args)
    assert "already holds a training" in one_line_error(again)
    forced = run(*args[:5], "1", *args[6:], "--force")
    assert forced.returncode == 0, forced.stderr
    assert sorted(p.name for p in (tmp_path / "ck" / "baseline").iterdir()) == [
        "epoch_1.pt",
        "training.json",
    ]


def _readme_block_commands(text, program):
    """Commands of a README's bash blocks that start with `program` (continuations joined)."""
    import re

    commands = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        joined = block.replace("\\\n", " ")
        for line in joined.splitlines():
            line = " ".join(line.split())
            if line.startswith(program + " "):
                commands.append(line)
    return commands


def test_readme_test_command_is_the_one_ci_runs():
    """The README's second Quick start command (install and test) is run verbatim by .ci/run."""
    readme = (ROOT / "README.md").read_text()
    command = next(
        c for c in _readme_block_commands(readme, "python3") if "pytest" in c and "npm ci" in c
    )
    assert command in (ROOT / ".ci" / "run").read_text()


def test_readme_commands_are_the_ones_that_made_the_committed_reports():
    readme = (ROOT / "README.md").read_text()
    reports = (ROOT / "reports" / "README.md").read_text()
    train_main = _readme_block_commands(readme, "evalharness-train")
    train_reports = _readme_block_commands(reports, "evalharness-train")
    token_models = [c for c in train_main if "--policy image_flow" not in c]  # not in reports/
    assert token_models == train_reports and "--demos 40" in train_main[0]
    sweep_cmd = _readme_block_commands(reports, "evalharness sweep")[0]
    variance_cmd = _readme_block_commands(reports, "evalharness variance")[0]
    assert sweep_cmd in [
        " ".join(c.split()) for c in _readme_block_commands(readme, "evalharness sweep")
    ]
    assert f"Command: `{sweep_cmd}`" in (ROOT / "reports/sweep-early-fusion/sweep.md").read_text()
    assert (
        f"Command: `{variance_cmd}`"
        in (ROOT / "reports/variance-early-fusion/variance.md").read_text()
    )
    for path in (ROOT / "reports").rglob("*"):
        if path.suffix in (".md", ".json"):
            assert "/tmp" not in path.read_text(), path
    for path in (ROOT / "reports").rglob("*.mcap"):
        info = read_run(path).info
        assert "/tmp" not in json.dumps(info["policy"]) and "/tmp" not in info["command"], path


# 15. sweep without matplotlib fails before it evaluates anything.
def test_sweep_without_matplotlib_fails_before_running(tmp_path):
    (tmp_path / "c_1.txt").write_text("x")
    code = (
        "import sys; sys.modules['matplotlib'] = None\n"
        "from evalharness.cli import run_guarded, cli\n"
        "sys.exit(run_guarded(cli, sys.argv[1:], 'evalharness'))\n"
    )
    args = [
        "sweep",
        "--policy",
        "plugin:oracle",
        "--suite",
        "smoke",
        "--checkpoints",
        "c_{epoch}.txt",
        "--epochs",
        "1",
        "--out-dir",
        "out",
    ]
    proc = subprocess.run(
        [sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=tmp_path
    )
    assert "plots need matplotlib" in one_line_error(proc)
    assert not (tmp_path / "out").exists()


# 16. A path/file.py plugin imports the module next to it, in every worker.
def test_file_plugin_imports_its_sibling_module(tmp_path, cli):
    pkg = tmp_path / "mypolicy"
    pkg.mkdir()
    (pkg / "helper_for_policy.py").write_text("SCALE = 0.0\n")
    (pkg / "policy.py").write_text(
        "import numpy as np\n"
        "import helper_for_policy\n"
        "class P:\n"
        "    def __init__(self, checkpoint=None): pass\n"
        "    def reset(self, ctx): self.ctx = ctx\n"
        "    def act(self, obs):\n"
        "        import helper_for_policy as h  # a lazy import at act time works too\n"
        "        return np.full(self.ctx.action_dim, h.SCALE)\n"
        "    def close(self): pass\n"
    )
    out = tmp_path / "sib.mcap"
    proc = cli(
        "run",
        "--policy",
        f"{pkg / 'policy.py'}:P",
        *SMOKE,
        "--workers",
        "2",
        "-o",
        str(out),
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr
    assert (read_run(out).trials["status"] == "ok").all()


# 17. Incomplete runs and dropped trials are said, in compare, gate, JUnit and inspect.
def test_incomplete_runs_are_reported_everywhere(tmp_path, cli):
    base = synthetic(tmp_path / "base.mcap")
    cut = tmp_path / "cut.mcap"
    write_run(cut, lambda t: (True, "ok"), close=False)
    data = cut.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.6)])
    n = len(read_run(cut).trials)
    assert 0 < n < 24
    junit = tmp_path / "g.xml"
    gate = cli("gate", str(base), str(cut), "--allow-partial", "--allow-inconclusive",
               "--junit", str(junit))  # fmt: skip
    assert gate.returncode == 0, gate.stderr
    assert f"dropped as unpaired (--allow-partial): {24 - n} of base, 0 of cut" in gate.stdout
    assert "run cut is incomplete: INCOMPLETE FILE" in gate.stdout
    props = [p.get("value") for p in ET.parse(junit).getroot().iter("property")]
    assert any("run cut is incomplete" in v for v in props)
    assert any(f"{24 - n} of base" in v for v in props)
    shown = cli("compare", str(base), str(cut), "--allow-partial")
    assert shown.returncode == 0 and "warning: run cut is incomplete" in shown.stderr
    # a run stopped early is closed cleanly but does not hold every planned trial
    stopped = tmp_path / "stopped.mcap"
    proc = cli(
        "run",
        "--policy",
        f"{FAULTS}:Raise",
        "--policy-arg",
        'task="*"',
        *SMOKE,
        "--workers",
        "1",
        "--max-errors",
        "2",
        "-o",
        str(stopped),
    )
    assert proc.returncode == 3
    state = next(
        line
        for line in cli("inspect", str(stopped)).stdout.splitlines()
        if line.startswith("state:")
    )
    assert "closed cleanly, but INCOMPLETE RUN: 3 recorded of 8 planned trials (5 missing)" in state
    done = next(
        line for line in cli("inspect", str(base)).stdout.splitlines() if line.startswith("state:")
    )
    assert "complete: closed cleanly, 24 recorded of 24 planned trials" in done


# 18. A gate that could never fail says so, and can be told to fail.
def test_underpowered_gate_says_so_and_can_fail(tmp_path, cli):
    tiny = SCENARIO.replace("episodes = 3", "episodes = 1").replace("trials = 4", "trials = 2")
    base = synthetic(tmp_path / "base.mcap", scenario_text=tiny)
    zero = synthetic(tmp_path / "zero.mcap", lambda t: (False, "ok"), scenario_text=tiny)
    junit, summary = tmp_path / "g.xml", tmp_path / "s.md"
    proc = cli(
        "gate",
        str(base),
        str(zero),
        "--junit",
        str(junit),
        env={"GITHUB_STEP_SUMMARY": str(summary)},
    )
    # one-sided p = 0.0625 with b=4, c=0: not significant, and far from non-inferior
    assert proc.returncode == 1 and proc.stdout.startswith("INCONCLUSIVE: no significant")
    assert "b=4 c=0, p=0.0625, exact, one-sided" in proc.stdout
    assert "WARNING: UNDERPOWERED: pooled has 4 discordant pairs" in proc.stdout  # ... and said
    assert "at least 5 discordant pairs are needed" in proc.stdout
    two = cli("gate", str(base), str(zero), "--alternative", "two-sided")  # the case
    assert "b=4 c=0, p=0.125" in two.stdout and "at least 6 discordant pairs" in two.stdout
    assert "UNDERPOWERED" in junit.read_text() and "UNDERPOWERED" in summary.read_text()
    allowed = [str(base), str(zero), "--allow-inconclusive"]
    assert cli("gate", *allowed).returncode == 0
    assert cli("gate", *allowed, "--fail-underpowered").returncode == 1
    assert cli("gate", *allowed, "--min-discordant", "10").returncode == 1
    assert cli("gate", *allowed, "--min-discordant", "4").returncode == 0


# 19. Numeric options are validated with the option's name.
def test_numeric_options_name_themselves(tmp_path, cli):
    for args, name in (
        (["plan", "--p10", "0.05", "--p01", "0.45", "--power", "1.2"], "'--power'"),
        (["plan", "--p10", "2", "--p01", "0.45"], "'--p10'"),
        (
            ["run", "--policy", "plugin:oracle", "--suite", "smoke", "--episodes", "0"],
            "'--episodes'",
        ),
        (["run", "--policy", "plugin:oracle", "--suite", "smoke", "--workers", "0"], "'--workers'"),
        (
            ["variance", "--policy", "plugin:oracle", "--suite", "smoke", "--repeats", "1"],
            "'--repeats'",
        ),
        (["gate", "a", "b", "--alpha", "1"], "'--alpha'"),
    ):
        assert name in one_line_error(cli(*args, cwd=tmp_path)), args


# 20. One vocabulary on the command line.
def test_gate_positional_labels_and_run_headers(tmp_path, cli):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = synthetic(tmp_path / "a" / "run.mcap")
    b = synthetic(tmp_path / "b" / "run.mcap", lambda t: (t.key.trial != 0, "ok"))
    positional = cli("gate", str(a), str(b))
    options = cli("gate", "--baseline", str(a), "--candidate", str(b))
    assert positional.returncode == options.returncode and positional.stdout == options.stdout
    table = cli("compare", str(a), str(b))
    assert "baseline: a/run (" in table.stdout and "other:    b/run (" in table.stdout
    labelled = cli(
        "compare", str(a), str(b), "--label", "main", "--label", "pr-17", "--format", "json"
    )
    data = json.loads(labelled.stdout)
    assert data["baseline"]["label"] == "main" and data["comparisons"][0]["run"]["label"] == "pr-17"
    run = cli(
        "run",
        "--policy",
        "plugin:oracle",
        "--policy-arg",
        "noise_std=0.5",
        *SMOKE,
        "--episodes",
        "1",
        "--trials",
        "1",
        cwd=tmp_path,
    )
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith("smoke: plugin:oracle {noise_std=0.5}, seed 7")
    other = cli(
        "run",
        "--policy",
        "plugin:oracle",
        "--policy-arg",
        "noise_std=0.2",
        *SMOKE,
        "--episodes",
        "1",
        "--trials",
        "1",
        cwd=tmp_path,
    )
    assert other.returncode == 0, other.stderr  # another default file: no collision
    files = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert len(files) == 2 and all(f.startswith("smoke-oracle-args") for f in files)


def test_studies_take_the_run_options_and_epilogs_list_their_codes(cli):
    for study in ("sweep", "variance"):
        helped = cli(study, "--help").stdout
        for option in (
            "--seed",
            "--trial-timeout",
            "--max-errors",
            "--quiet",
            "--force",
            "--workers",
        ):
            assert option in helped, (study, option)

    def codes(command):
        text = cli(command, "--help").stdout.split("Exit codes:")[1]
        return {int(line.split()[0]) for line in text.strip().splitlines()}

    assert codes("compare") == {0, 2, 70}
    assert codes("gate") == {0, 1, 2, 70}
    assert codes("run") == {0, 2, 3, 130, 70}
    assert codes("replay") == {0, 2, 3, 4, 130, 70}
    assert 1 not in codes("sweep") and 1 not in codes("plan")


def test_suites_lists_a_suites_tasks(cli):
    proc = cli("suites", "--tasks", "metaworld-mt10")
    assert proc.returncode == 0
    tasks = [line.split()[0] for line in proc.stdout.splitlines()[3:]]
    from evalharness.scenarios import load_scenario

    assert tasks == load_scenario("metaworld-mt10").task_names


def test_readme_documents_the_observations_each_adapter_returns():
    """The README's obs layout is what the adapters hand the policy (real envs)."""
    import re

    from evalharness.scenarios import load_scenario
    from evalharness.suites import load_adapter

    readme = (ROOT / "README.md").read_text()
    section = readme.split("### Observations")[1].split("\n## ")[0]
    env = load_adapter("metaworld").make_env("reach-v3", {})
    obs = env.reset(load_scenario("smoke").trials()[0])
    assert obs.shape == (39,) and "39-d" in section and "`obs[36:39]`" in section
    np.testing.assert_allclose(obs[0:3], env._env.get_endeff_pos())
    np.testing.assert_allclose(obs[36:39], env._env._target_pos)
    after = env.step(np.zeros(4)).obs
    np.testing.assert_allclose(after[18:36], obs[0:18])  # the previous frame
    env.close()
    scenario = load_scenario("robosuite")
    for task in ("Lift", "Door"):
        rs = load_adapter("robosuite").make_env(task, {})
        keys = set(rs.reset(next(t for t in scenario.trials() if t.key.task == task)))
        rs.close()
        listed = re.search(rf"{task}'s keys: (.*?)\.\n", section, re.S)
        assert listed is not None, task
        documented = set(re.findall(r"`([^`]+)`", listed.group(1)))
        assert documented == keys, (task, documented ^ keys)


# 21. robosuite's import-time advice is not printed by every worker.
def test_robosuite_import_advice_is_silenced(tmp_path, cli):
    proc = cli(
        "run",
        "--policy",
        "plugin:random",
        "--suite",
        "robosuite",
        "--tasks",
        "Lift",
        "--episodes",
        "1",
        "--trials",
        "2",
        "--workers",
        "2",
        "--quiet",
        "-o",
        str(tmp_path / "l.mcap"),
    )
    assert proc.returncode == 0, proc.stderr
    for noise in ("private macro file", "setup_macros", "robosuite_models", "mink"):
        assert noise not in proc.stderr + proc.stdout


# 22. The type check runs in CI.
def test_ci_runs_the_type_check():
    ci = (ROOT / ".ci" / "run").read_text()
    assert "mypy" in ci and "set -euo pipefail" in ci


def test_data_flows_one_way_record_analysis_report():
    """report/ renders and nothing else: no module outside report/ and cli/ imports it (the
    per-task summary and correlations live in analysis/, below the renderers)."""
    import ast

    package = ROOT / "evalharness"
    offenders = []
    for path in package.rglob("*.py"):
        rel = path.relative_to(package).parts
        if rel[0] in ("report", "cli"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = []
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            offenders += [f"{path.name}: {n}" for n in names if n.startswith("evalharness.report")]
    assert offenders == []


def test_an_option_that_would_do_nothing_is_refused_not_ignored(tmp_path, cli):
    """`--ray-address` without `--executor ray` (the run would go local), `--policy-gpus`
    without a Ray policy service, batching options without a policy service: exit 2 naming
    the missing option, before any trial, in `run` and in the studies that share the options."""
    out = tmp_path / "x.mcap"
    base = ["--policy", "plugin:oracle", "--suite", "smoke", "--quiet"]
    cases = [
        (["run", *base, "-o", str(out), "--ray-address", "127.0.0.1:6379"], "add --executor ray"),
        (["run", *base, "-o", str(out), "--policy-gpus", "1"], "needs --executor ray and"),
        (["run", *base, "-o", str(out), "--max-wait-ms", "5"], "they need --policy-service"),
        (
            ["variance", *base, "--repeats", "2", "--out-dir", str(tmp_path / "v"),
             "--ray-address", "127.0.0.1:6379"],
            "add --executor ray",
        ),
    ]  # fmt: skip
    for args, message in cases:
        proc = cli(*args)
        assert proc.returncode == 2 and message in proc.stderr, (args, proc.stderr)
    assert not out.exists() and not (tmp_path / "v").exists()


# Round 3, 9. A policy that takes no checkpoint refuses one (a sweep would compare copies).
def test_a_policy_without_checkpoints_refuses_one(tmp_path, cli):
    ckpt = tmp_path / "c_1.txt"
    ckpt.write_text("x")
    (tmp_path / "c_2.txt").write_text("y")
    for policy in ("plugin:oracle", "plugin:random"):
        out = tmp_path / f"{policy[7:]}.mcap"
        proc = cli("run", "--policy", policy, "--checkpoint", str(ckpt), *SMOKE, "-o", str(out))
        assert f"plugin '{policy[7:]}' takes no checkpoint" in one_line_error(proc)
        assert not out.exists()
    sweep = cli("sweep", "--policy", "plugin:oracle", *SMOKE, "--checkpoints",
                str(tmp_path / "c_{epoch}.txt"), "--epochs", "1,2",
                "--out-dir", str(tmp_path / "sweep"))  # fmt: skip
    assert "takes no checkpoint" in one_line_error(sweep)
    assert not list((tmp_path / "sweep").glob("*.mcap"))


# Round 3, 8. kill -9 of `run`: its orphaned workers exit without a word (no BrokenPipeError
# tracebacks after the shell prompt).
def test_after_kill_9_the_orphaned_workers_exit_silently(tmp_path):
    import signal
    import time

    out = tmp_path / "k9.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "evalharness", "run", "--policy", f"{FAULTS}:Slow",
         "--policy-arg", "delay=0.02", *SMOKE, "--workers", "2", "-o", str(out)],
        stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True, start_new_session=True,
    )  # fmt: skip

    def recorded():
        return len(read_run(out).trials) if out.exists() else 0

    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and recorded() < 1:
        time.sleep(0.2)  # the workers are running trials once the first is recorded
    assert recorded() >= 1
    os.kill(proc.pid, signal.SIGKILL)  # the parent only: its workers are orphaned mid-trial
    _, err = proc.communicate(timeout=120)  # returns once every writer of stderr has exited
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
    assert len(read_run(out).trials) >= 1  # what was recorded survives the kill


# Round 3, 3. A run that is mostly errors is not a result: exit 3 above --max-error-rate.
def test_a_run_of_mostly_errors_exits_3_and_the_table_says_what_it_counted(tmp_path, cli):
    plugin = tmp_path / "half.py"
    plugin.write_text(
        "from evalharness.policies.oracle import OraclePolicy\n"
        "class Half(OraclePolicy):\n"
        "    def reset(self, ctx):\n"
        "        super().reset(ctx)\n"
        "        self.task = ctx.task\n"
        "    def act(self, obs):\n"
        "        if self.task == 'reach-v3':\n"
        "            raise RuntimeError('broken on reach')\n"
        "        return super().act(obs)\n"
    )
    out = tmp_path / "half.mcap"
    proc = cli("run", "--policy", f"{plugin}:Half", *SMOKE, "-o", str(out))
    assert proc.returncode == 3, proc.stderr
    assert "4 of the 8 trials ended in error or timeout: counted as failures above" in proc.stdout
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("error: 4 of the 8 trials in") and "(50 %)" in last
    assert "more than --max-error-rate 0.2" in last and "--retry-errors" in last
    assert "start a new run file" in last  # a code fix is another policy
    assert len(read_run(out).trials) == 8  # nothing recorded is lost
    tolerant = cli("run", "--policy", f"{plugin}:Half", *SMOKE, "-o", str(tmp_path / "t.mcap"),
                   "--max-error-rate", "0.5")  # fmt: skip
    assert tolerant.returncode == 0, tolerant.stderr
    one = cli("run", "--policy", f"{FAULTS}:Raise", *SMOKE, "-o", str(tmp_path / "one.mcap"))
    assert one.returncode == 0 and "1 of the 8 trials ended in error" in one.stdout


def _every_command():
    """(name, click command) of every subcommand, nested ones included, and evalharness-train."""
    import click

    from evalharness.cli import _COMMANDS, cli
    from evalharness.cli.train import train

    ctx = click.Context(cli)
    found = [("evalharness-train", train)]

    def walk(cmd, name):
        if isinstance(cmd, click.Group):
            found.append((name, cmd))
            for sub in cmd.list_commands(ctx):
                walk(cmd.get_command(ctx, sub), f"{name} {sub}")
        else:
            found.append((name, cmd))

    for name in _COMMANDS:
        walk(cli.get_command(ctx, name), name)
    return found


def test_every_option_of_every_command_has_help():
    """`--help` explains every option a command takes (an option without help is a guess)."""
    import click

    bare = [
        (name, param.opts[-1])
        for name, cmd in _every_command()
        for param in cmd.params
        if isinstance(param, click.Option) and not param.hidden and not (param.help or "").strip()
    ]
    assert bare == []


def test_exit_code_epilogs_say_what_the_command_does():
    """Each command's epilog describes its own exit codes: no resume hint where there is no
    --resume, no run file where the command writes none."""
    for name, cmd in _every_command():
        epilog = cmd.epilog or ""
        assert "Exit codes:" in epilog, name
        names = {opt for param in cmd.params for opt in getattr(param, "opts", [])}
        if "--resume" not in names and not name.startswith(("sweep", "variance")):
            assert "--resume" not in epilog and "resume command" not in epilog, name
        if name.split()[0] in ("serve", "evalharness-train", "plan", "compare", "gate"):
            assert "run file" not in epilog, name
    assert "--margin" in dict(_every_command())["gate"].epilog  # an inconclusive gate fails


def test_one_vocabulary_for_outputs_json_and_debug(tmp_path, cli):
    """A file a command writes is -o/--output, a directory --out-dir, JSON output --json, in
    every command (the old spellings --out still work, unlisted); --debug works anywhere."""
    import click

    from evalharness.cli.options import AliasedOption

    for name, cmd in _every_command():
        for param in cmd.params:
            if not isinstance(param, click.Option) or param.hidden:
                continue
            hidden = param.hidden_aliases if isinstance(param, AliasedOption) else ()
            shown = [o for o in param.opts if o not in hidden]
            if any(o.startswith("--out") for o in shown):
                assert shown in (["-o", "--output"], ["--out-dir"]), (name, shown)
            assert "--format" not in shown or name == "compare", (name, shown)
    commands = dict(_every_command())
    for name in ("inspect", "plan", "correlate", "compare", "gate"):
        assert any("--json" in p.opts for p in commands[name].params), name
    good = synthetic(tmp_path / "a.mcap")
    as_json = cli("compare", str(good), str(good), "--json")
    assert as_json.returncode == 0, as_json.stderr
    assert json.loads(as_json.stdout)["comparisons"][0]["pooled"]["b"] == 0
    gate = cli("gate", str(good), str(good), "--json", "--allow-inconclusive")
    verdict = json.loads(gate.stdout)
    assert verdict["verdict"] == "INCONCLUSIVE" and verdict["passed"] is True
    assert gate.returncode == 0 and {c["name"] for c in verdict["checks"]} >= {"pooled", "margin"}
    strict = cli("gate", str(good), str(good), "--json")
    assert strict.returncode == 1 and json.loads(strict.stdout)["passed"] is False
    for args in (["--debug", "inspect", "missing.mcap"], ["inspect", "missing.mcap", "--debug"]):
        res = cli(*args, cwd=tmp_path)
        assert res.returncode == 2 and "Traceback" in res.stderr, args
    for spelling in ("--out", "--output", "-o"):  # parsed; the synthetic run's policy is not here
        res = cli("replay", str(good), "--all", spelling, str(tmp_path / "r.mcap"))
        assert "No such option" not in res.stderr and "plugin 'test'" in res.stderr, res.stderr
