"""`evalharness gate`."""

from __future__ import annotations

import os
from pathlib import Path

import click

from evalharness.cli import EXIT_CODES
from evalharness.cli.options import pairing_options


@click.command(epilog=EXIT_CODES)
@click.option("--baseline", required=True, type=click.Path(path_type=Path))
@click.option("--candidate", required=True, type=click.Path(path_type=Path))
@pairing_options
@click.option(
    "--require",
    type=click.Choice(["no-regression", "improvement"]),
    default="no-regression",
    show_default=True,
    help="no-regression: fail if the candidate is significantly worse. improvement: "
    "fail unless it is significantly better.",
)
@click.option(
    "--per-task",
    is_flag=True,
    help="Also fail on a significant regression in any task (Holm-adjusted).",
)
@click.option(
    "--junit",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Write a JUnit XML report here.",
)
@click.pass_context
def gate(
    ctx: click.Context,
    baseline: Path,
    candidate: Path,
    alpha: float,
    method: str,
    threshold: int,
    errors: str,
    allow_partial: bool,
    require: str,
    per_task: bool,
    junit: Path | None,
) -> None:
    """Pass or fail a candidate against a baseline on paired trials (two-sided McNemar on the
    pooled table). Exit 0 pass, 1 fail, 2 bad input. Writes a Markdown summary to
    $GITHUB_STEP_SUMMARY when it is set."""
    from evalharness.compare import compare_runs
    from evalharness.gate import decide, junit_xml
    from evalharness.record.reader import read_run
    from evalharness.report.compare import render_markdown

    base, cand = read_run(baseline), read_run(candidate)
    report = compare_runs(base, [cand], allow_partial, errors, method, threshold, alpha)
    decision = decide(report.comparisons[0], alpha, require, per_task)
    click.echo(decision.summary)
    for check in decision.checks[1:]:
        click.echo(f"  {'ok  ' if check.passed else 'FAIL'} {check.reason}")
    if junit is not None:
        junit.write_text(junit_xml(decision))
    summary_path = os.environ.get("GITHUB_STEP_SUMMARY")
    if summary_path:
        with open(summary_path, "a", encoding="utf-8") as fh:
            fh.write(f"## evalharness gate: {'passed' if decision.passed else 'FAILED'}\n\n")
            fh.write(f"{decision.summary}\n\n")
            fh.write(render_markdown(report))
    ctx.exit(0 if decision.passed else 1)
