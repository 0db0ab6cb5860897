"""`evalharness correlate`: a recorded per-trial metric against success."""

from __future__ import annotations

import json
from pathlib import Path

import click

from evalharness.cli import exit_codes


@click.command(epilog=exit_codes(0, 2))
@click.argument("runs", nargs=-1, required=True, type=click.Path(dir_okay=False, path_type=Path))
@click.option("--metric", required=True, help="A metric recorded per trial (e.g. geom_rmse).")
@click.option(
    "--by",
    type=click.Choice(["episode", "trial"]),
    default="episode",
    show_default=True,
    help="The unit: an episode (the metric's mean, the success rate) or a trial.",
)
@click.option(
    "--confidence",
    type=float,
    default=0.95,
    show_default=True,
    help="Confidence level of the correlation intervals.",
)
@click.option(
    "--plot",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Write a scatter plot (.png or .svg).",
)
@click.option("--json", "as_json", is_flag=True, help="Print JSON (coefficients and units).")
def correlate(
    runs: tuple[Path, ...],
    metric: str,
    by: str,
    confidence: float,
    plot: Path | None,
    as_json: bool,
) -> None:
    """Spearman and Kendall correlation of a per-trial METRIC with success, per episode (the
    metric averaged over the episode's trials, against the episode's success rate) or per
    trial, with intervals (Fisher z) and p values."""
    from evalharness.analysis.correlate import correlate as compute
    from evalharness.compare import label_runs
    from evalharness.errors import EvalHarnessError
    from evalharness.outputs import ensure_dir
    from evalharness.record.reader import read_runs
    from evalharness.report.correlate import correlation_json, correlation_plot, correlation_text

    if plot is not None and plot.suffix.lower() not in (".png", ".svg"):
        raise EvalHarnessError(f"--plot must end in .png or .svg, got {plot.name}")
    result = compute(label_runs(read_runs(list(runs))), metric, by, confidence)
    if plot is not None:
        ensure_dir(plot.parent)
        correlation_plot(result, plot)
    if as_json:
        click.echo(json.dumps(correlation_json(result), indent=2, default=str))
    else:
        click.echo(correlation_text(result))
        if plot is not None:
            click.echo(f"plot: {plot}")
