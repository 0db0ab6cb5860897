"""`evalharness inspect`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import click

from evalharness.cli import exit_codes


@click.command("inspect", epilog=exit_codes(0, 2))
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the run info and trials as JSON.")
@click.option(
    "--repair",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    metavar="OUT",
    help="Write a valid copy holding every recoverable trial to OUT (its directory is created).",
)
@click.option(
    "--check",
    is_flag=True,
    help="Exit 2 unless the file was closed cleanly and nothing in it is damaged.",
)
def inspect_cmd(path: Path, as_json: bool, repair: Path | None, check: bool) -> None:
    """Show a run file: how it was made (policy, checkpoint, suite, seeds, versions), whether
    it was closed cleanly, is intact and holds every planned trial, its per-task results and a
    summary of its errors. Every CRC is verified; damaged trials are counted, never guessed."""
    from evalharness.analysis.failures import error_groups, format_error_groups
    from evalharness.analysis.summary import frame_outcomes, summarize
    from evalharness.compare import noise_control
    from evalharness.errors import EvalHarnessError
    from evalharness.outputs import ensure_dir
    from evalharness.policies import CONTROLLED
    from evalharness.record.reader import read_run
    from evalharness.record.writer import copy_run
    from evalharness.report.summary import render_summary

    run = read_run(path)
    if repair is not None:
        if repair.exists():
            raise EvalHarnessError(f"{repair} already exists; choose another output path")
        ensure_dir(repair.parent)
        copy_run(run, repair).close()
        lost = f", lost {run.damaged} (unreadable)" if run.damaged else ""
        click.echo(f"wrote {repair}: kept {len(run.records)} trials{lost} from {path}")
        if "replay" in run.info:
            click.echo(
                "note: a replay file: the copy holds its trials, not its per-step channels"
                " (/replay/...); replay the trials again for those"
            )
        if run.missing:
            click.echo(
                f"{run.missing} planned trials are not in the copy:"
                " rerun its command with --out set to the copy and --resume to record them"
            )
        _check(run, path, check)
        return
    if as_json:
        click.echo(
            json.dumps(
                {
                    "info": run.info,
                    "complete": run.complete,
                    "planned": run.planned,
                    "missing": run.missing,
                    "problem": run.problem,
                    "damaged": run.damaged,
                    "trials": list(run.records),
                },
                indent=2,
            )
        )
        _check(run, path, check)
        return
    info = run.info
    pol, suite = info["policy"], info["suite"]
    replay = info.get("replay")
    hint = ""
    if run.damaged:
        hint = f" (`--repair OUT` writes a valid copy of the {len(run.records)} readable trials)"
    elif not run.complete:
        hint = " (every trial recoverable; `--repair OUT` writes a valid copy)"
    elif run.missing and replay is not None:
        hint = " (replay them again: the replay command below, with --force)"
    elif run.missing and run.sequential is None:
        hint = " (rerun the command with --resume to record the missing ones)"
    head = [f"run file:   {path}"]
    if replay is not None:
        head = [
            f"replay file: {path}",
            f"replay of:  {replay['of']} ({replay['trials']} trials chosen"
            + (f"; cameras {', '.join(replay['cameras'])})" if replay.get("cameras") else ")"),
            f"replayed:   {replay.get('started_at', '?')}: {replay.get('command', '?')}",
        ]
    lines = [
        *head,
        f"state:      {run.state()}{hint}",
        f"policy:     {pol['spec']} {json.dumps(pol['args']) if pol['args'] else ''}".rstrip(),
        f"checkpoint: {pol['checkpoint'] or '-'}"
        + (f" ({pol['checkpoint_digest'][:19]})" if pol.get("checkpoint_digest") else ""),
        f"suite:      {suite['name']} (adapter {suite['adapter']}, {suite['source']})",
        *(
            ["noise:      not controlled (the policy's server draws its noise, not the trials')"]
            if noise_control(run) != CONTROLLED
            else []
        ),
        f"overrides:  {json.dumps(suite['overrides']) if suite['overrides'] else '-'}",
        f"seed:       {info['seed']}",
        f"manifest:   {suite['manifest_digest']}",
        "versions:   " + ", ".join(f"{k} {v}" for k, v in info["versions"].items()),
        f"command:    {info['command']}" + (" (the original run's)" if replay else ""),
        f"started:    {info['started_at']} on {info['host']}" + (" (the run)" if replay else ""),
    ]
    for e in run.execution:
        lines.append(
            f"executed:   {e['executor']}, {e['workers']} workers; {e['worker_losses']} workers"
            f" lost, {e['reruns']} trials run again"
        )
    for resume in info.get("resumes", []):
        retried = f", {resume['retried']} retried" if resume.get("retried") else ""
        lines.append(f"resumed:    {resume['started_at']}: {resume['recovered']} kept{retried}")
    if replay is not None:
        lines += _channel_lines(path)
    click.echo("\n".join(lines))
    if len(run.trials):
        click.echo()
        click.echo(render_summary(summarize(frame_outcomes(run.trials), suite.get("tasks", []))))
        for line in format_error_groups(error_groups(run.records)):
            click.echo(line)
    _check(run, path, check)


def _channel_lines(path: Path) -> list[str]:
    """A replay file's per-step channels: topic, schema and message count (from the file's
    summary; nothing when it has none: an interrupted file)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as fh:
            summary = make_reader(fh).get_summary()
    except Exception:  # no summary section (not closed): the state line says so
        return []
    if summary is None or summary.statistics is None:
        return []
    counts = summary.statistics.channel_message_counts
    rows = []
    for cid, channel in sorted(summary.channels.items(), key=lambda kv: kv[1].topic):
        if not channel.topic.startswith("/replay/"):
            continue
        schema = summary.schemas.get(channel.schema_id)
        rows.append(
            f"  {channel.topic}  ({schema.name if schema else '?'}, {counts.get(cid, 0)} messages)"
        )
    return ["channels:", *rows] if rows else []


def _check(run: Any, path: Path, check: bool) -> None:
    """--check: exit 2 unless the file was closed cleanly and nothing in it is damaged."""
    from evalharness.errors import EvalHarnessError

    if check and not run.complete:
        raise EvalHarnessError(f"{path}: {run.state()}")
