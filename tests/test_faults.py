"""Crash safety, resume, fault isolation: real processes, real kills, real run files."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from evalharness.record.reader import read_run

HERE = Path(__file__).parent
FAULTS = str(HERE / "fault_policies.py")


def outcomes(path):
    return {
        r.key: (bool(r.success), int(r.steps), r.status) for r in read_run(path).trials.itertuples()
    }


def start(args, **kwargs):
    return subprocess.Popen(
        [sys.executable, "-m", "evalharness", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
        **kwargs,
    )


def wait_for_trials(path, n, proc, timeout=120):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists():
            try:
                if len(read_run(path).trials) >= n:
                    return
            except Exception:
                pass
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.05)
    raise AssertionError("run did not progress")


SLOW = ["run", "--policy", f"{FAULTS}:Slow", "--suite", "smoke", "--workers", "1", "--quiet"]


def test_sigkill_then_resume_gives_the_uninterrupted_result(tmp_path, cli):
    out = tmp_path / "killed.mcap"
    proc = start([*SLOW, "--out", str(out)])
    wait_for_trials(out, 3, proc)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = read_run(out)
    assert not partial.complete and 3 <= len(partial.trials) < 8
    shown = cli("inspect", str(out))
    assert shown.returncode == 0 and "INCOMPLETE" in shown.stdout
    assert f"{len(partial.trials)} recorded of 8 planned" in shown.stdout
    repaired = tmp_path / "repaired.mcap"
    assert cli("inspect", str(out), "--repair", str(repaired)).returncode == 0
    assert read_run(repaired).complete and len(read_run(repaired).trials) == len(partial.trials)

    resumed = cli(*SLOW, "--out", str(out), "--resume")
    assert resumed.returncode == 0, resumed.stderr
    assert f"{len(partial.trials)} trials recovered" in resumed.stderr
    final = read_run(out)
    assert final.complete and len(final.trials) == 8 and final.trials["key"].is_unique
    assert len(final.info["resumes"]) == 1
    reference = tmp_path / "reference.mcap"
    assert cli(*SLOW, "--out", str(reference)).returncode == 0
    assert outcomes(out) == outcomes(reference)
    assert not list(tmp_path.glob(".*resume*"))  # no temporary file left behind


def test_resume_refuses_other_settings_and_keeps_the_file(tmp_path, cli):
    out = tmp_path / "run.mcap"
    assert cli(*SLOW, "--out", str(out), "--episodes", "1", "--trials", "1").returncode == 0
    before = out.read_bytes()
    for extra, what in (
        (["--policy-arg", "noise_std=0.1"], "policy args"),
        (["--seed", "3"], "seed"),
        (["--trials", "2"], "trial set: trials per episode 1 -> 2, "),
    ):
        args = [*SLOW, "--out", str(out), "--episodes", "1", "--trials", "1", *extra, "--resume"]
        proc = cli(*args)
        assert proc.returncode == 2 and "cannot resume" in proc.stderr and what in proc.stderr
        assert out.read_bytes() == before
    done = cli(*SLOW, "--out", str(out), "--episodes", "1", "--trials", "1", "--resume")
    assert done.returncode == 0 and "0 to run" in done.stderr


def test_sigterm_closes_the_file_and_prints_the_resume_command(tmp_path):
    out = tmp_path / "term.mcap"
    proc = start([*SLOW, "--out", str(out)])
    wait_for_trials(out, 2, proc)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "resume with:" in err and "--resume" in err
    run = read_run(out)
    assert run.complete and 2 <= len(run.trials) < 8
    assert (run.trials["status"] == "ok").all()  # nothing recorded as a crash


def test_segfaulting_policy_marks_one_trial_error(tmp_path, cli):
    out = tmp_path / "segv.mcap"
    proc = cli(
        "run",
        "--policy",
        f"{FAULTS}:Segfault",
        "--suite",
        "smoke",
        "--workers",
        "2",
        "--out",
        str(out),
        "--quiet",
    )
    assert proc.returncode == 0, proc.stderr
    frame = read_run(out).trials.set_index("key")
    assert len(frame) == 8
    bad = frame.loc["smoke/reach-v3/0/1"]
    assert bad["status"] == "error" and "worker process died" in bad["error"]
    assert "-11" in bad["error"]
    assert (frame.drop("smoke/reach-v3/0/1")["status"] == "ok").all()
    reach_row = next(line for line in proc.stdout.splitlines() if line.startswith("reach-v3"))
    assert reach_row.split()[-2:] == ["1", "0"]  # the table reports 1 error, 0 timeouts


def test_hanging_trial_times_out(tmp_path, cli):
    out = tmp_path / "hang.mcap"
    proc = cli(
        "run",
        "--policy",
        f"{FAULTS}:Hang",
        "--policy-arg",
        'task="drawer-close-v3"',
        "--suite",
        "smoke",
        "--workers",
        "2",
        "--trial-timeout",
        "10",  # generous: a trial that hangs is what must time out, not a slow env build
        "--out",
        str(out),
        "--quiet",
    )
    assert proc.returncode == 0, proc.stderr
    frame = read_run(out).trials.set_index("key")
    assert frame.loc["smoke/drawer-close-v3/0/1", "status"] == "timeout"
    assert (frame["status"] == "ok").sum() == 7


def test_exception_in_policy_is_recorded_and_the_run_continues(tmp_path, cli):
    out = tmp_path / "raise.mcap"
    proc = cli(
        "run",
        "--policy",
        f"{FAULTS}:Raise",
        "--suite",
        "smoke",
        "--workers",
        "1",
        "--out",
        str(out),
        "--quiet",
    )
    assert proc.returncode == 0, proc.stderr
    frame = read_run(out).trials.set_index("key")
    bad = frame.loc["smoke/reach-v3/0/1"]
    assert bad["status"] == "error" and "RuntimeError: policy exploded on purpose" in bad["error"]
    assert (frame["status"] == "ok").sum() == 7


def test_max_errors_stops_a_failing_run(tmp_path, cli):
    out = tmp_path / "max.mcap"
    proc = cli(
        "run",
        "--policy",
        f"{FAULTS}:Raise",
        "--policy-arg",
        'task="*"',
        "--suite",
        "smoke",
        "--workers",
        "1",
        "--max-errors",
        "2",
        "--out",
        str(out),
        "--quiet",
    )
    assert proc.returncode == 3, proc.stderr
    *summary, last = proc.stderr.strip().splitlines()
    assert last.startswith("error: stopped after 3 failed trials") and "--max-errors 2" in last
    assert "most frequent cause: RuntimeError: policy exploded on purpose" in last
    assert summary[0] == "failed trials: 3 (1 distinct error message(s))"
    assert "3 x ERROR RuntimeError: policy exploded on purpose" in summary[1]
    run = read_run(out)
    assert run.complete and len(run.trials) == 3 and (run.trials["status"] == "error").all()
