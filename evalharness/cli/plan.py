"""`evalharness plan`: pairs needed for a paired comparison."""

from __future__ import annotations

import click

from evalharness.cli import exit_codes
from evalharness.cli.options import METHODS, PROBABILITY, FiniteFloatRange

_RATE = FiniteFloatRange(0, 1)


@click.command(epilog=exit_codes(0, 2))
@click.option("--p10", type=_RATE, required=True, help="P(only the baseline succeeds).")
@click.option("--p01", type=_RATE, required=True, help="P(only the candidate succeeds).")
@click.option("--alpha", type=PROBABILITY, default=0.05, show_default=True)
@click.option("--power", type=PROBABILITY, default=0.8, show_default=True)
@click.option("--method", type=click.Choice(METHODS), default="auto", show_default=True)
def plan(p10: float, p01: float, alpha: float, power: float, method: str) -> None:
    """Pairs needed to detect delta = p10 - p01 with discordance psi = p10 + p01: Connor's
    (1987) formula and the smallest n whose exact power, for the test you will run, reaches
    the target."""
    from evalharness.errors import EvalHarnessError
    from evalharness.stats.power import plan as make_plan

    try:
        result = make_plan(p10, p01, alpha, power, method)
    except ValueError as exc:
        raise EvalHarnessError(str(exc)) from None
    click.echo(f"delta = {p10 - p01:+.4f}, psi = {p10 + p01:.4f}, alpha = {alpha}, power = {power}")
    click.echo(
        f"Connor (normal approximation): {result.connor:.2f} -> {int(-(-result.connor // 1))} pairs"
    )
    click.echo(f"exact ({method} McNemar): {result.pairs} pairs (power {result.exact_power:.4f})")
