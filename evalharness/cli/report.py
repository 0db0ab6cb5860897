"""`evalharness report`: a self-contained HTML page of a comparison."""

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
    "-o",
    "--output",
    required=True,
    type=click.Path(dir_okay=False, path_type=Path),
    help="The HTML file to write (its directory is created).",
)
@click.option(
    "--sweep",
    "sweeps",
    multiple=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="A sweep's --out-dir: its figure goes into the page (repeatable).",
)
@click.option(
    "--variance",
    "variances",
    multiple=True,
    type=click.Path(file_okay=False, path_type=Path),
    help="A variance study's --out-dir: its figure goes into the page (repeatable).",
)
def report(
    baseline: Path,
    others: tuple[Path, ...],
    alpha: float,
    method: str,
    threshold: int,
    errors: str,
    allow_partial: bool,
    inference: str,
    labels: tuple[str, ...],
    output: Path,
    sweeps: tuple[Path, ...],
    variances: tuple[Path, ...],
) -> None:
    """One self-contained HTML page comparing runs with BASELINE: provenance, the results table
    (best green, second yellow, p in small type), a forest plot of the differences, stages,
    study figures, errors, and the replay command of every failed trial. Opens offline."""
    from evalharness.compare import compare_runs, report_warnings
    from evalharness.errors import EvalHarnessError
    from evalharness.outputs import write_text
    from evalharness.record.reader import read_runs
    from evalharness.report.page import check_figures, render_page

    if output.suffix.lower() not in (".html", ".htm"):
        raise EvalHarnessError(f"-o must be an .html file, got {output.name}")
    check_figures(sweeps, variances)
    base, *rest = read_runs([baseline, *others], records=True)  # the error summaries
    result = compare_runs(
        base, rest, allow_partial, errors, method, threshold, alpha, labels, inference
    )
    from evalharness.cli.record import command_line

    write_text(output, render_page(result, sweeps, variances, command_line()))
    for warning in report_warnings(result):
        click.echo(f"warning: {warning}", err=True)
    click.echo(f"wrote {output}")
