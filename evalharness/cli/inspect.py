"""`evalharness inspect`."""

from __future__ import annotations

import json
from pathlib import Path

import click


@click.command("inspect")
@click.argument("path", type=click.Path(path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the run info and trials as JSON.")
@click.option(
    "--repair",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    metavar="OUT",
    help="Write a valid copy holding every recoverable trial to OUT.",
)
def inspect_cmd(path: Path, as_json: bool, repair: Path | None) -> None:
    """Show a run file: how it was made (policy, checkpoint, suite, seeds, versions), whether it
    is complete (a truncated file shows its recoverable trials), and its per-task results."""
    from evalharness.errors import EvalHarnessError
    from evalharness.record.reader import read_run
    from evalharness.record.writer import copy_run
    from evalharness.report.summary import frame_outcomes, render_summary, summarize

    run = read_run(path)
    if repair is not None:
        if repair.exists():
            raise EvalHarnessError(f"{repair} already exists; choose another output path")
        copy_run(run, repair).close()
        click.echo(f"wrote {repair}: {len(run.records)} trials recovered from {path}")
        return
    if as_json:
        click.echo(
            json.dumps(
                {
                    "info": run.info,
                    "complete": run.complete,
                    "problem": run.problem,
                    "trials": list(run.records),
                },
                indent=2,
            )
        )
        return
    info = run.info
    pol, suite = info["policy"], info["suite"]
    planned = suite.get("n_trials")
    state = "complete" if run.complete else "INCOMPLETE: " + (run.problem or "no footer")
    lines = [
        f"run file:   {path}",
        f"state:      {state}",
        f"trials:     {len(run.trials)} recorded of {planned} planned"
        + ("" if run.complete else " (all recoverable; `--repair OUT` writes a valid copy)"),
        f"policy:     {pol['spec']} {json.dumps(pol['args']) if pol['args'] else ''}".rstrip(),
        f"checkpoint: {pol['checkpoint'] or '-'}"
        + (f" ({pol['checkpoint_digest'][:19]})" if pol.get("checkpoint_digest") else ""),
        f"suite:      {suite['name']} (adapter {suite['adapter']}, {suite['source']})",
        f"overrides:  {json.dumps(suite['overrides']) if suite['overrides'] else '-'}",
        f"seed:       {info['seed']}",
        f"manifest:   {suite['manifest_digest']}",
        "versions:   " + ", ".join(f"{k} {v}" for k, v in info["versions"].items()),
        f"command:    {info['command']}",
        f"started:    {info['started_at']} on {info['host']}",
    ]
    click.echo("\n".join(lines))
    if len(run.trials):
        click.echo()
        click.echo(render_summary(summarize(frame_outcomes(run.trials), suite.get("tasks", []))))
