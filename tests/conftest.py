from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# MuJoCo picks its OpenGL at import: offscreen EGL for the in-process camera tests; the
# commands the tests run get the user's environment as it was (they must set it themselves)
USER_GL = os.environ.get("MUJOCO_GL")
os.environ.setdefault("MUJOCO_GL", "egl")
# `nox -s mutants` runs the tests in mutmut's copy of the tree (ROOT is mutants/): subprocesses
# import the mutated copy too, and the commands that run no simulation run in this process, so
# that mutmut sees which test reaches which function (it records that in-process only).
MUTATION_RUN = ROOT.name == "mutants" or os.environ.get("EVALHARNESS_TEST_CLI_IN_PROCESS") == "1"
IN_PROCESS = ("compare", "gate", "report", "plan", "correlate", "inspect")
if MUTATION_RUN:
    os.environ["PYTHONPATH"] = os.pathsep.join(
        filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])
    )


def _in_process(args, cwd, env) -> subprocess.CompletedProcess[str]:
    import contextlib
    import io

    from evalharness.cli import cli, run_guarded

    out, err, saved = io.StringIO(), io.StringIO(), dict(os.environ)
    os.environ.update(env or {})
    try:
        with contextlib.chdir(cwd or os.getcwd()), contextlib.redirect_stdout(out), \
                contextlib.redirect_stderr(err):  # fmt: skip
            code = run_guarded(cli, list(args), "evalharness")
    finally:
        os.environ.clear()
        os.environ.update(saved)
    return subprocess.CompletedProcess(["evalharness", *args], code, out.getvalue(), err.getvalue())


def run_cli(
    *args: str, cwd: Path | None = None, timeout: float = 600, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    """Run `python -m evalharness ARGS` in a real subprocess (see MUTATION_RUN)."""
    command = next((a for a in args if not a.startswith("-")), None)
    if MUTATION_RUN and command in IN_PROCESS:
        return _in_process(args, cwd, env)
    environ = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL" or USER_GL is not None}
    return subprocess.run(
        [sys.executable, "-m", "evalharness", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**environ, **(env or {})},
    )


@pytest.fixture
def cli():
    return run_cli


@pytest.fixture(scope="session")
def tiny_checkpoints(tmp_path_factory):
    """Small reference policies trained for 2 epochs on reach-v3 (seconds, not minutes)."""
    from evalharness.policies.learned.train import TrainConfig, train

    out = tmp_path_factory.mktemp("ckpts")
    saved = {}
    for variant in ("early_fusion", "late_fusion", "baseline"):
        cfg = TrainConfig(
            variant=variant,
            tasks=("reach-v3",),
            out_dir=str(out),
            epochs=(1, 2),
            demos_per_task=3,
            demo_horizon=60,
            model={"d_model": 32, "layers": 1},
        )
        saved[variant] = train(cfg, log=lambda line: None)
    return out, saved
