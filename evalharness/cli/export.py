"""`evalharness export`: recorded trials out, in another tool's format (a LeRobot dataset)."""

from __future__ import annotations

import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import click

from evalharness.cli import exit_codes


@click.command(
    epilog=exit_codes(
        0,
        2,
        4,
        meaning={
            4: "a re-executed trial did not reproduce its recorded outcome (nothing is written)"
        },
    )
)
@click.argument("run_file", type=click.Path(dir_okay=False, path_type=Path), metavar="RUN.mcap")
@click.option(
    "--lerobot",
    "out",
    required=True,
    type=click.Path(file_okay=False, path_type=Path),
    metavar="DIR",
    help="Write a LeRobotDataset here (a new directory), with LeRobot's own writer.",
)
@click.option("--trial", "keys", multiple=True, metavar="KEY", help="A trial key (repeatable).")
@click.option("--successes", is_flag=True, help="Every recorded trial that succeeded.")
@click.option("--all", "every", is_flag=True, help="Every recorded trial.")
@click.option(
    "--camera-size",
    type=click.IntRange(16, 2048),
    default=480,
    show_default=True,
    help="Side of the square corner2 image, as LeRobot's Meta-World env renders it (480).",
)
@click.option("--force", is_flag=True, help="Replace an existing DIR.")
def export(
    run_file: Path,
    out: Path,
    keys: tuple[str, ...],
    successes: bool,
    every: bool,
    camera_size: int,
    force: bool,
) -> None:
    """Re-execute trials of RUN.mcap (as `replay` does: the recorded scenario, seeds, policy
    and checkpoint; each outcome must be the recorded one) and write them as a LeRobot dataset:
    one episode per trial with, per step, observation.image (LeRobot's corner2 view),
    observation.state (the hand's position and gripper opening), the executed action,
    next.success / next.done, and the trial's instruction as its task. Oracle demonstrations, or
    a policy's own rollouts, to train with `lerobot-train --dataset.root=DIR`. Needs the LeRobot
    runtime (`evalharness runtime install lerobot`).

    Exit code 4 when a re-executed outcome differs from the recorded one: nothing is written."""
    import os

    from evalharness.errors import EvalHarnessError
    from evalharness.export import export_lerobot
    from evalharness.policies.loader import build_policy, close_quietly, policy_identity
    from evalharness.record.reader import read_run
    from evalharness.replay import check_policy, planned_trials, select
    from evalharness.runtime import get_runtime
    from evalharness.suites import load_adapter

    if sum((bool(keys), successes, every)) != 1:
        raise EvalHarnessError("choose the trials: one of --trial KEY..., --successes or --all")
    if out.exists():
        if not force:
            raise EvalHarnessError(f"{out} already exists; --force replaces it")
        if not out.is_dir():
            raise EvalHarnessError(f"{out} is not a directory")
    runtime = get_runtime("lerobot").require("export --lerobot (LeRobot's dataset writer)")
    run = read_run(run_file)
    adapter = run.info["suite"]["adapter"]
    if adapter != "metaworld":
        raise EvalHarnessError(
            f"export --lerobot writes what LeRobot's Meta-World env shows a policy; {run_file}"
            f" is a run of suite adapter {adapter!r}"
        )
    plan = planned_trials(run)
    chosen = select(run, plan, keys, False, every or successes)
    failed = [r for r in chosen if r.get("status") != "ok"]
    if failed:  # an error or a timeout is no episode: its steps stopped where the fault was
        click.echo(f"skipping {len(failed)} trials recorded as error or timeout", err=True)
        chosen = [r for r in chosen if r.get("status") == "ok"]
    if successes:
        chosen = [r for r in chosen if r["success"]]
    if not chosen:
        raise EvalHarnessError(f"no {'successful ' if successes else ''}trials in {run_file}")
    recorded = run.info["policy"]
    spec = str(recorded["spec"])
    if spec.startswith(("remote:", "openpi:", "lerobot:")):
        raise EvalHarnessError(
            f"{run_file} was recorded with {spec}, a policy served elsewhere; export re-executes"
            " the trials with a policy built here (a plugin, e.g. plugin:oracle)"
        )
    ckpt = recorded.get("checkpoint")
    if ckpt is not None and not Path(ckpt).exists():
        raise EvalHarnessError(f"checkpoint {ckpt} (recorded in the run file) is not here")
    check_policy(run, policy_identity(spec, ckpt, recorded.get("args")))
    os.environ.setdefault("MUJOCO_GL", "egl")
    policy = build_policy(spec, ckpt, recorded.get("args"))
    for warning in check_policy(run, policy_identity(spec, ckpt, recorded.get("args"))):
        click.echo(f"warning: {warning}", err=True)
    if out.exists():
        shutil.rmtree(out)
    out.parent.mkdir(parents=True, exist_ok=True)

    def report(record: Any, mismatches: list[Any], was: Mapping[str, Any]) -> None:
        verdict = "reproduced" if not mismatches else "MISMATCH"
        click.echo(
            f"{record.key}: {verdict} ({record.status}, success={record.success},"
            f" {record.steps} steps)",
            err=True,
        )

    try:
        summary = export_lerobot(
            run, chosen, policy, load_adapter(adapter), out, camera_size, runtime, report
        )
    finally:
        close_quietly(policy)
    click.echo(summary)
