"""The bad-input matrix: each row is refused with one line on stderr and exit code 2, and a run
file that was already recorded is left untouched."""

import pytest
from helpers import write_run

GOOD = """
name = "tiny"
adapter = "metaworld"
seed = 1
episodes = 1
trials = 1
horizon = 20
[[tasks]]
name = "reach-v3"
"""


@pytest.fixture
def recorded(tmp_path, cli):
    """A real recorded run file that a bad invocation with --resume must not damage."""
    scenario = tmp_path / "tiny.toml"
    scenario.write_text(GOOD)
    out = tmp_path / "recorded.mcap"
    proc = cli(
        "run",
        "--policy",
        "plugin:oracle",
        "--suite",
        str(scenario),
        "--out",
        str(out),
        "--quiet",
        "--workers",
        "1",
    )
    assert proc.returncode == 0, proc.stderr
    return scenario, out


def scenario_file(tmp_path, text):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return str(path)


ROWS = {
    "malformed TOML": (
        lambda t, s: ["--suite", scenario_file(t, GOOD + "\n[[tasks]\n")],
        "malformed TOML",
    ),
    "misspelled key": (
        lambda t, s: ["--suite", scenario_file(t, GOOD.replace("horizon", "horizn"))],
        "unknown key 'horizn' (did you mean 'horizon'?)",
    ),
    "negative trials": (
        lambda t, s: ["--suite", scenario_file(t, GOOD.replace("trials = 1", "trials = -3"))],
        "trials must be >= 1",
    ),
    "unknown task in file": (
        lambda t, s: ["--suite", scenario_file(t, GOOD.replace("reach-v3", "reach-v7"))],
        "has no task 'reach-v7'",
    ),
    "unknown task option": (
        lambda t, s: ["--suite", str(s), "--tasks", "reach"],
        "unknown task 'reach'",
    ),
    "bad policy spec": (
        lambda t, s: ["--suite", str(s), "--policy", "oracle"],
        "bad policy spec 'oracle'",
    ),
    "plugin raising on import": (
        lambda t, s: ["--suite", str(s), "--policy", "plugin:testplugin_broken"],
        "is broken: ImportError",
    ),
    "file plugin raising on import": (
        lambda t, s: ["--suite", str(s), "--policy", f"{_raising(t)}:Policy"],
        "failed to import",
    ),
    "missing checkpoint": (
        lambda t, s: ["--suite", str(s), "--checkpoint", str(t / "nope.pt")],
        "checkpoint not found",
    ),
    "checkpoint for a policy without one": (
        lambda t, s: ["--suite", str(s), "--checkpoint", __file__],
        "takes no checkpoint",
    ),
}


def _raising(tmp_path):
    path = tmp_path / "raising.py"
    path.write_text("raise RuntimeError('boom at import')\n")
    return path


@pytest.mark.parametrize("row", list(ROWS))
def test_bad_run_input(row, recorded, tmp_path, cli):
    scenario, out = recorded
    make_args, message = ROWS[row]
    args = make_args(tmp_path, scenario)
    if "--policy" not in args:
        args = ["--policy", "plugin:oracle", *args]
    before = out.read_bytes()
    proc = cli("run", *args, "--out", str(out), "--resume", "--quiet")
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert out.read_bytes() == before


def test_unwritable_output_path(recorded, tmp_path, cli):
    scenario, _ = recorded
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    proc = cli(
        "run",
        "--policy",
        "plugin:oracle",
        "--suite",
        str(scenario),
        "--out",
        str(blocker / "run.mcap"),
    )
    assert proc.returncode == 2 and "cannot create output directory" in proc.stderr
    (tmp_path / "adir").mkdir()
    proc = cli(
        "run",
        "--policy",
        "plugin:oracle",
        "--suite",
        str(scenario),
        "--out",
        str(tmp_path / "adir"),
    )
    assert proc.returncode == 2 and "is a directory" in proc.stderr


@pytest.mark.parametrize("command", ["inspect", "compare", "gate", "resume"])
def test_bad_run_files(command, tmp_path, cli, recorded):
    scenario, good = recorded
    future = tmp_path / "future.mcap"
    write_run(future, lambda t: (True, "ok"), info_extra={"schema_version": 99})
    notmcap = tmp_path / "notes.mcap"
    notmcap.write_text("these are my notes\n")
    for bad, message in (
        (future, "unsupported run-file schema version 99"),
        (notmcap, "is not an MCAP file"),
    ):
        before = bad.read_bytes()
        if command == "inspect":
            proc = cli("inspect", str(bad))
        elif command == "compare":
            proc = cli("compare", str(good), str(bad))
        elif command == "gate":
            proc = cli("gate", "--baseline", str(bad), "--candidate", str(good))
        else:
            proc = cli(
                "run",
                "--policy",
                "plugin:oracle",
                "--suite",
                str(scenario),
                "--out",
                str(bad),
                "--resume",
                "--quiet",
            )
        assert proc.returncode == 2, proc.stderr
        assert message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
        assert bad.read_bytes() == before
