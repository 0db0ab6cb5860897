"""Options shared by `compare` and `gate`."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import click

METHODS = ("auto", "exact", "yates", "chi2", "midp")


def pairing_options(func: Callable[..., Any]) -> Callable[..., Any]:
    """--alpha, --method, --threshold, --errors, --allow-partial."""
    decorators = [
        click.option(
            "--alpha", type=float, default=0.05, show_default=True, help="Significance level."
        ),
        click.option(
            "--method",
            type=click.Choice(METHODS),
            default="auto",
            show_default=True,
            help="McNemar variant; auto = exact below --threshold discordant pairs, "
            "Yates chi-square from it on.",
        ),
        click.option(
            "--threshold",
            type=click.IntRange(min=1),
            default=25,
            show_default=True,
            help="Discordant pairs from which auto switches to Yates.",
        ),
        click.option(
            "--errors",
            type=click.Choice(["fail", "exclude"]),
            default="fail",
            show_default=True,
            help="Trials with status error/timeout: count as failures, or drop the pair.",
        ),
        click.option(
            "--allow-partial",
            is_flag=True,
            help="Pair only the trial keys both runs have (reports how many dropped).",
        ),
    ]
    for decorator in reversed(decorators):
        func = decorator(func)
    return func
