"""`evalharness replay`: re-execute recorded trials, check them, record every step."""

from __future__ import annotations

import hashlib
import json
import os
import shlex
import sys
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import click

from evalharness.cli import exit_codes
from evalharness.cli.options import AliasedOption


@click.command(
    epilog=exit_codes(
        0,
        2,
        3,
        4,
        130,
        meaning={
            3: "the policy service or the runtime's replay process died (the replay file holds"
            " the trials replayed before)",
            130: "interrupted (Ctrl-C / SIGTERM; the replay file holds the trials replayed so far)",
        },
    )
)
@click.argument("run_file", type=click.Path(dir_okay=False, path_type=Path), metavar="RUN.mcap")
@click.option("--trial", "keys", multiple=True, metavar="KEY", help="A trial key (repeatable).")
@click.option(
    "--failures",
    is_flag=True,
    help="Every trial that did not succeed (failed, error or timeout).",
)
@click.option("--all", "every", is_flag=True, help="Every recorded trial.")
@click.option(
    "-o",
    "--output",
    "--out",
    "out",
    cls=AliasedOption,
    hidden_aliases=("--out",),
    default=None,
    type=click.Path(dir_okay=False, path_type=Path),
    metavar="REPLAY.mcap",
    help="Replay file to write (its directory is created); with --video and without -o,"
    " DIR/replay.mcap.",
)
@click.option(
    "--video",
    "video_dir",
    default=None,
    type=click.Path(file_okay=False, path_type=Path),
    metavar="DIR",
    help="Also write an mp4 per trial and camera to DIR (H.264, upright, at the control rate),"
    " named SUITE_TASK_EPISODE_TRIAL-CAMERA-OUTCOME.mp4; the camera is the suite's default"
    " (corner for Meta-World, agentview for robosuite and LIBERO) unless --cameras names"
    " others (needs the replay extra: PyAV).",
)
@click.option(
    "--force", is_flag=True, help="Overwrite an existing replay file and videos of the same trials."
)
@click.option(
    "--checkpoint",
    default=None,
    metavar="PATH",
    help="Where the recorded checkpoint is now (its digest, of the file's name and content, must"
    " be the recorded one).",
)
@click.option(
    "--policy",
    "policy_spec",
    default=None,
    metavar="remote:HOST:PORT|openpi:HOST:PORT",
    help="Replay through a policy server (`evalharness serve`; token from $EVALHARNESS_TOKEN)"
    " serving the recorded policy and checkpoint, or, for a run of an openpi policy, where its"
    " server is now; default: build the recorded policy here (an openpi run: its recorded"
    " address, with its recorded preset).",
)
@click.option(
    "--allow-remote",
    is_flag=True,
    help="Let an openpi client reach a non-loopback server (openpi servers have no token).",
)
@click.option(
    "--cameras",
    default=None,
    metavar="NAMES",
    help="Record these cameras' frames as JPEG (comma-separated MuJoCo camera names, e.g."
    " corner for Meta-World, agentview for robosuite); rendered offscreen (MUJOCO_GL, default"
    " egl).",
)
@click.option(
    "--camera-size",
    type=click.IntRange(16, 2048),
    default=128,
    show_default=True,
    help="Camera frame width and height in pixels (even with --video).",
)
def replay(
    run_file: Path,
    keys: tuple[str, ...],
    failures: bool,
    every: bool,
    out: Path | None,
    video_dir: Path | None,
    force: bool,
    checkpoint: str | None,
    policy_spec: str | None,
    allow_remote: bool,
    cameras: str | None,
    camera_size: int,
) -> None:
    """Re-execute trials of RUN.mcap from what it records (scenario, seeds, policy, checkpoint
    and its digest), check that each replayed outcome (status, success, steps, stages) is the
    recorded one, and write REPLAY.mcap with every step for Foxglove / Lichtblick: the whole
    scene (foxglove.SceneUpdate from the MuJoCo model) and the poses of its bodies
    (foxglove.FrameTransforms), actions, observations, stage flags, the instruction and, with
    --cameras, camera frames (foxglove.CompressedImage), on simulation time; beside it
    REPLAY.layout.json, a Foxglove layout for it (3D, camera, log, action plot, trial record).

    Exit code 4 when a replayed outcome differs from the recorded one (each difference is
    listed): the trial is not reproducible with this code and machine. A trial recorded as
    error or timeout that replays otherwise is shown, not compared: that status came from the
    infrastructure or the wall clock, which the trial's key does not fix."""
    from evalharness.errors import EvalHarnessError

    if sum((bool(keys), failures, every)) != 1:
        raise EvalHarnessError("choose the trials: one of --trial KEY..., --failures or --all")
    if out is None and video_dir is None:
        raise EvalHarnessError("choose where to write: -o REPLAY.mcap, --video DIR, or both")
    if out is None:
        assert video_dir is not None
        out = video_dir / "replay.mcap"
    if out.exists() and not force:
        raise EvalHarnessError(f"{out} already exists; --force overwrites it")
    if out.resolve() == run_file.resolve():
        raise EvalHarnessError("the replay file cannot be the run file it replays")
    camera_names = [c.strip() for c in (cameras or "").split(",") if c.strip()]
    if cameras is not None and not camera_names:
        raise EvalHarnessError("--cameras needs at least one camera name")
    if video_dir is not None:
        try:
            import av  # noqa: F401  (the encoder)
        except ImportError:
            raise EvalHarnessError(
                "--video needs PyAV, in the replay extra: .venv/bin/pip install -e '.[replay]'"
                " in a clone of evalharness (or pip install av)"
            ) from None
        if camera_size % 2:
            raise EvalHarnessError(
                f"--video needs an even --camera-size (H.264 in yuv420p), got {camera_size}"
            )
    if camera_names:
        os.environ.setdefault("MUJOCO_GL", "egl")

    from evalharness.outputs import ensure_dir
    from evalharness.policies.loader import build_policy, close_quietly, policy_identity
    from evalharness.record.reader import read_run
    from evalharness.replay import (
        REPLAY_CAMERA,
        ReplayMismatch,
        check_policy,
        compared,
        not_compared_reason,
        planned_trials,
        select,
    )
    from evalharness.replay import replay as do_replay
    from evalharness.suites import adapter_runtime, load_adapter

    run = read_run(run_file)
    if run.damaged:
        click.echo(f"warning: {run_file}: {run.state()}", err=True)
    adapter = run.info["suite"]["adapter"]
    if adapter == "manual":
        raise EvalHarnessError(
            f"{run_file} holds real-robot trials (recorded by an operator): there is no simulator"
            " to replay them in"
        )
    runtime = None
    if adapter_runtime(adapter) is not None:  # e.g. LIBERO: the simulator in its own Python
        from evalharness.runtime import get_runtime

        runtime = get_runtime(str(adapter_runtime(adapter))).require(f"replay of {adapter}")
    elif camera_names:  # frames are encoded where they are rendered: a runtime has its Pillow
        try:
            import PIL  # noqa: F401  (JPEG encoding)
        except ImportError:
            raise EvalHarnessError(
                "--cameras needs Pillow, in the replay extra: .venv/bin/pip install -e"
                " '.[replay]' in a clone of evalharness (or pip install pillow)"
            ) from None
    plan = planned_trials(run)  # the scenario rebuilds the recorded trial set, before any work
    chosen = select(run, plan, keys, failures, every)
    if video_dir is not None and not camera_names:
        if adapter not in REPLAY_CAMERA:
            raise EvalHarnessError(f"--video: name the cameras of a {adapter} suite (--cameras)")
        camera_names = [REPLAY_CAMERA[adapter]]
        os.environ.setdefault("MUJOCO_GL", "egl")
    if video_dir is not None and not force:
        _refuse_existing_videos(video_dir, chosen, camera_names)
    if any(t.options.get("camera_obs") for t in plan.values()):
        os.environ.setdefault("MUJOCO_GL", "egl")  # as `run`: observations render offscreen
    if not chosen:
        click.echo(f"no {'failed ' if failures else ''}trials in {run_file}: nothing to replay")
        return
    recorded = run.info["policy"]
    openpi = str(recorded["spec"]).startswith("openpi:")
    lerobot_service: Any = None
    if policy_spec is not None and policy_spec.startswith("openpi:") and not openpi:
        raise EvalHarnessError(
            f"--policy openpi:... replays a run of an openpi policy; {run_file} was recorded"
            f" with {recorded['spec']}"
        )
    if policy_spec is not None and not policy_spec.startswith(("remote:", "openpi:")):
        raise EvalHarnessError(
            "--policy takes remote:HOST:PORT (a server of the recorded policy) or, for a run of"
            " an openpi policy, openpi:HOST:PORT; without it the recorded policy is built here"
        )
    if openpi and (policy_spec is None or policy_spec.startswith("openpi:")):
        from evalharness.policies.openpi import check_host
        from evalharness.service.local import ServiceError

        if checkpoint is not None:
            raise EvalHarnessError("an openpi policy's checkpoint is its server's")
        policy_spec = policy_spec or str(recorded["spec"])
        check_host(policy_spec, allow_remote)
        try:  # connected here: an unreachable server is one line before anything is written
            policy = build_policy(policy_spec, None, recorded.get("args"))
        except ServiceError as exc:
            raise EvalHarnessError(str(exc)) from None
        policy.check_scenario(adapter, list(plan.values()))  # the run's own checks, again
        identity = dict(policy.identity["served"])
    elif policy_spec is not None:
        if checkpoint is not None:
            raise EvalHarnessError("--checkpoint is the server's with --policy remote:...")
        policy = build_policy(policy_spec)
        identity = dict(policy.identity["served"])
    elif str(recorded["spec"]).startswith("lerobot:"):  # served by the LeRobot runtime
        from evalharness.policies.lerobot_dir import LeRobotDir, parse_lerobot
        from evalharness.runtime import get_runtime
        from evalharness.service.local import start_local_service

        if checkpoint is not None:
            raise EvalHarnessError(
                "a LeRobot policy is its directory (lerobot:DIR): no --checkpoint"
            )
        LeRobotDir.load(parse_lerobot(str(recorded["spec"])))
        policy_runtime = get_runtime("lerobot").require("replay of a LeRobot policy")
        lerobot_service = start_local_service(
            str(recorded["spec"]), None, {}, 16, 0.0, runtime=policy_runtime
        )
        try:
            lerobot_service.wait_ready()
            policy = build_policy(lerobot_service.spec, None, {}, lerobot_service.token)
        except BaseException:
            lerobot_service.stop()
            raise
        identity = dict(policy.identity["served"])
    else:
        ckpt = checkpoint if checkpoint is not None else recorded.get("checkpoint")
        if ckpt is not None and not Path(ckpt).exists():
            raise EvalHarnessError(
                f"checkpoint {ckpt} (recorded in the run file) is not here;"
                " --checkpoint PATH says where it is now"
            )
        identity = policy_identity(recorded["spec"], ckpt, recorded.get("args"))
        policy = None
    service = lerobot_service
    served: tuple[str, str | None] | None = None  # the policy server a runtime's child uses
    needs_images = True
    try:
        check_policy(run, identity)  # a changed checkpoint is refused before anything is built
        if runtime is not None:  # the policy stays here, served to the runtime's replay process
            from evalharness.runner import _reads_images
            from evalharness.service.local import TOKEN_ENV, start_local_service

            if policy is not None:  # a policy server, or an openpi server the child reaches
                served = (str(policy_spec), None if openpi else os.environ.get(TOKEN_ENV))
                close_quietly(policy)  # the child connects on its own
                policy = None
            else:
                service = start_local_service(
                    recorded["spec"], ckpt, recorded.get("args") or {}, 16, 0.0
                )
                service.wait_ready()
                served = (service.spec, service.token)
                client = build_policy(service.spec, None, {}, service.token)
                try:  # the identity the service computed after building the policy
                    identity = dict(client.identity["served"])
                finally:
                    close_quietly(client)
            needs_images = (policy_spec is not None and not openpi) or _reads_images(
                recorded["spec"], recorded.get("args")
            )
        elif policy is None:
            policy = build_policy(recorded["spec"], ckpt, recorded.get("args"))
            # after the build, as `run` does: the modules a file plugin imported are its code
            identity = policy_identity(recorded["spec"], ckpt, recorded.get("args"))
        for warning in check_policy(run, identity):
            click.echo(f"warning: {warning}", err=True)
        suite = None if runtime is not None else load_adapter(run.info["suite"]["adapter"])
        ensure_dir(out.parent)
        if video_dir is not None:
            ensure_dir(video_dir)
        info = {
            **run.info,
            "replay": {
                "of": str(run_file),
                "of_digest": "sha256:"
                + hashlib.sha256(json.dumps(run.info, sort_keys=True).encode()).hexdigest(),
                "trials": len(chosen),
                "cameras": camera_names,
                "command": shlex.join(["evalharness", *sys.argv[1:]]),
                "started_at": datetime.now(UTC).isoformat(timespec="seconds"),
                "policy": identity,
            },
        }

        def report(record: object, mismatches: list[Any], was: Mapping[str, Any]) -> None:
            from evalharness.rollout import TrialRecord

            assert isinstance(record, TrialRecord)
            key = f"{record.key}" + (f"#{record.repeat}" if record.repeat else "")
            what = f"{record.status}, success={record.success}, {record.steps} steps"
            if not compared(was, record):
                reason = not_compared_reason(was)
                click.echo(f"{key}: not compared, {reason}; replayed {what}")
                return
            verdict = "reproduced" if not mismatches else "MISMATCH"
            click.echo(f"{key}: {verdict} ({what})")
            for m in mismatches:
                click.echo(f"  {m.field}: recorded {m.recorded!r}, replayed {m.replayed!r}")

        result = do_replay(
            run,
            plan,
            chosen,
            served[0] if served is not None else policy,
            suite,
            out,
            info,
            camera_names,
            camera_size,
            on_trial=report,
            runtime=runtime,
            needs_images=needs_images,
            token=served[1] if served is not None else None,
            policy_args=dict(recorded.get("args") or {}) if openpi else {},
            video_dir=video_dir,
        )
    finally:
        if policy is not None:
            close_quietly(policy)
        if service is not None:
            service.stop()
    from evalharness.foxglove_layout import write_layout

    layout = write_layout(out, adapter, camera_names, result.action_dim)
    n = len(result.replayed)
    if result.mismatches:
        bad = len({m.key for m in result.mismatches})
        raise ReplayMismatch(
            f"{bad} of {n} replayed trials did not reproduce their recorded outcome"
            f" (replay file {out} written)"
            + (
                "; the openpi server draws its policy's noise itself (noise not controlled),"
                " so a stochastic server's trials need not reproduce"
                if openpi
                else ""
            ),
            [str(m) for m in result.mismatches],
        )
    channels = "scene, actions, observations, poses, stages" + (", cameras" if camera_names else "")
    skipped = len(result.not_compared)
    verdict = (
        "all reproduced"
        if not skipped
        else f"{n - skipped} reproduced, {skipped} not compared (an error or a timeout)"
    )
    click.echo(f"replayed {n} trials: {verdict}; wrote {out} ({channels})")
    click.echo(
        f"Foxglove: open {out}, then Layouts > Import from file > {layout};"
        f" or from a browser: evalharness view {out}"
    )
    if video_dir is not None:
        click.echo(f"wrote {len(result.videos)} videos to {video_dir}")


def _refuse_existing_videos(
    directory: Path, chosen: list[dict[str, Any]], cameras: list[str]
) -> None:
    """A video of a chosen trial and camera already in DIR (whatever its outcome) needs
    --force: the new one would stand beside it, or replace it."""
    from evalharness.errors import EvalHarnessError
    from evalharness.record.reader import trial_key_string
    from evalharness.replay_video import video_name

    for recorded in chosen:
        for camera in cameras:
            stem = video_name(trial_key_string(recorded), camera, "")[: -len(".mp4")]
            found = sorted(directory.glob(f"{stem}*.mp4"))
            if found:
                raise EvalHarnessError(f"{found[0]} already exists; --force overwrites it")
