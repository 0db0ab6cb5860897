"""`evalharness compare`."""

from __future__ import annotations

from pathlib import Path

import click

from evalharness.cli import exit_codes
from evalharness.cli.options import pairing_options


@click.command(epilog=exit_codes(0, 2))
@click.argument("baseline", type=click.Path(path_type=Path))
@click.argument("others", nargs=-1, required=True, type=click.Path(path_type=Path))
@pairing_options
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["table", "md", "latex", "csv", "json", "html"]),
    default="table",
    show_default=True,
    help="Output format: a text table, Markdown, LaTeX, CSV, JSON, or a standalone HTML page of"
    " the same tables (`report` writes the full report page).",
)
@click.option(
    "-o",
    "--output",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Write the report to this file instead of stdout (its directory is created).",
)
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON (--format json).")
def compare(
    baseline: Path,
    others: tuple[Path, ...],
    alpha: float,
    method: str,
    threshold: int,
    errors: str,
    allow_partial: bool,
    inference: str,
    labels: tuple[str, ...],
    fmt: str,
    output: Path | None,
    as_json: bool,
) -> None:
    """Compare runs trial by trial against BASELINE: per task and pooled McNemar tests with
    their method, success rates with Wilson intervals, the paired difference with Tango's
    interval, Holm-adjusted p values across tasks, and clustered (per-episode) tests.

    Runs must come from the same suite, seed and trial set (see --allow-partial). Warnings
    (incomplete runs, dropped trials, untested tasks) go to stderr and into the report.
    """
    import importlib

    from evalharness.errors import EvalHarnessError
    from evalharness.record.reader import read_runs

    if as_json:
        source = click.get_current_context().get_parameter_source("fmt")
        if fmt != "json" and source is not None and source.name != "DEFAULT":
            raise EvalHarnessError(f"--json is --format json; it cannot go with --format {fmt}")
        fmt = "json"

    def load_statistics() -> None:  # while the files are read
        importlib.import_module("evalharness.compare")

    base, *rest = read_runs([baseline, *others], meanwhile=load_statistics)

    from evalharness.compare import compare_runs, report_warnings
    from evalharness.outputs import write_text
    from evalharness.report.compare import render_report

    report = compare_runs(
        base,
        rest,
        allow_partial,
        errors,
        method,
        threshold,
        alpha,
        labels,
        inference,
    )
    text = render_report(report, fmt)
    if output is not None:
        write_text(output, text)
    for warning in report_warnings(report):
        click.echo(f"warning: {warning}", err=True)
    if output is None:
        click.echo(text, nl=not text.endswith("\n"))
    else:
        click.echo(f"wrote {output}", err=True)
