"""`evalharness gate`."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import click

from evalharness.cli import exit_codes
from evalharness.cli.options import FiniteFloatRange, gate_pairing_options


@click.command(epilog=exit_codes(0, 1, 2))
@click.argument("runs", nargs=-1, type=click.Path(path_type=Path), metavar="BASELINE CANDIDATE")
@click.option(
    "--baseline",
    "baseline_opt",
    type=click.Path(path_type=Path),
    default=None,
    help="The baseline run file (same as the first argument).",
)
@click.option(
    "--candidate",
    "candidate_opt",
    type=click.Path(path_type=Path),
    default=None,
    help="The candidate run file (same as the second argument).",
)
@gate_pairing_options
@click.option(
    "--alternative",
    type=click.Choice(["one-sided", "two-sided"]),
    default="one-sided",
    show_default=True,
    help="one-sided: test the required direction at level --alpha. two-sided: the paper's"
    " rule (two-sided p < alpha, then the sign), level alpha/2 for one direction.",
)
@click.option(
    "--max-error-rate",
    type=FiniteFloatRange(0, 1),
    default=0.0,
    show_default=True,
    help="The infrastructure check fails when a side has more error/timeout trials than this"
    " fraction (they are never counted as a regression unless --errors fail).",
)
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
    "--min-discordant",
    type=click.IntRange(min=0),
    default=0,
    metavar="N",
    help="Fail unless the pooled table has at least N discordant pairs.",
)
@click.option(
    "--fail-underpowered",
    is_flag=True,
    help="Fail when the pooled test could not reject at --alpha whatever the outcome.",
)
@click.option(
    "--margin",
    type=FiniteFloatRange(0, 100, min_open=True),
    default=5.0,
    show_default=True,
    metavar="POINTS",
    help="The regression tolerated (success-rate points): no-regression passes only when the"
    " one-sided upper bound of the regression is below it (non-inferiority); with --require"
    " improvement, an improvement ruled out below it fails.",
)
@click.option(
    "--allow-inconclusive",
    is_flag=True,
    help="Pass when the gate can neither show a regression nor rule out one of --margin (too"
    " few trials); by default INCONCLUSIVE fails. Not with --require improvement.",
)
@click.option(
    "--junit",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    metavar="FILE",
    help="Write a JUnit XML report here.",
)
@click.option(
    "--json",
    "as_json",
    is_flag=True,
    help="Print the verdict as JSON (verdict, passed, checks with their reasons, warnings)"
    " instead of text; the exit code is the same.",
)
def gate(
    runs: tuple[Path, ...],
    baseline_opt: Path | None,
    candidate_opt: Path | None,
    alpha: float,
    method: str,
    threshold: int,
    errors: str,
    allow_partial: bool,
    inference: str,
    labels: tuple[str, ...],
    alternative: str,
    max_error_rate: float,
    require: str,
    per_task: bool,
    min_discordant: int,
    fail_underpowered: bool,
    margin: float,
    allow_inconclusive: bool,
    junit: Path | None,
    as_json: bool,
) -> int:
    """Pass or fail a CANDIDATE run against a BASELINE run on paired trials: an
    infrastructure check (error/timeout trials), the pooled regression check (one-sided McNemar
    on these scenes by default; see --inference, --alternative), the margin check (PASS needs
    the regression's one-sided upper bound below --margin; neither that nor a significant
    regression is INCONCLUSIVE, which fails unless --allow-inconclusive) and, with --per-task,
    each task (Holm over the pooled check and the tasks). Exit 0 pass, 1 fail or inconclusive,
    2 bad input. Warns when runs are incomplete, trials were dropped, or the test could not
    have rejected. Appends a Markdown summary to $GITHUB_STEP_SUMMARY when it is set."""
    from evalharness.compare import compare_runs, report_warnings
    from evalharness.errors import EvalHarnessError
    from evalharness.gate import decide, junit_xml
    from evalharness.outputs import write_text
    from evalharness.record.reader import read_runs
    from evalharness.report.compare import render_markdown

    given = [*runs, *(p for p in (baseline_opt, candidate_opt) if p is not None)]
    if len(given) != 2 or (runs and (baseline_opt or candidate_opt)):
        raise EvalHarnessError(
            "gate takes two run files: BASELINE CANDIDATE (or --baseline A --candidate B)"
        )
    if alpha >= 0.5:
        raise EvalHarnessError(f"gate --alpha must be below 0.5, got {alpha:g}")
    if allow_inconclusive and require == "improvement":
        raise EvalHarnessError(
            "--allow-inconclusive applies to --require no-regression: an improvement must be shown"
        )
    base, cand = read_runs([given[0], given[1]])
    report = compare_runs(
        base, [cand], allow_partial, errors, method, threshold, alpha, labels, inference
    )
    sequential = report.comparisons[0].sequential
    if sequential is not None:
        _refuse_for_sequential(click.get_current_context(), sequential)
    decision = decide(
        report.comparisons[0],
        alpha,
        require,
        per_task,
        min_discordant,
        fail_underpowered,
        tuple(report_warnings(report)),
        threshold,
        alternative,
        max_error_rate,
        margin,
        allow_inconclusive,
    )
    verdict = {"PASS": "passed", "FAIL": "FAILED"}.get(decision.verdict, decision.verdict)
    # Files first: a report that cannot be written is exit 2, never a verdict without it.
    if junit is not None:
        write_text(junit, junit_xml(decision), what="JUnit report")
    summary_path = os.environ.get("GITHUB_STEP_SUMMARY")
    if summary_path:
        text = f"## evalharness gate: {verdict}\n\n{decision.summary}\n\n"
        text += "".join(f"> **Warning:** {w}\n>\n" for w in decision.warnings)
        text += ("\n" if decision.warnings else "") + render_markdown(report)
        write_text(Path(summary_path), text, append=True, what="$GITHUB_STEP_SUMMARY")
    if as_json:
        click.echo(decision.to_json())
        return 0 if decision.passed else 1
    click.echo(decision.summary)
    for check in decision.checks:
        mark = "INCONCLUSIVE" if check.inconclusive else "ok  " if check.passed else "FAIL"
        click.echo(f"  {mark} {check.reason}")
    for warning in decision.warnings:
        click.echo(f"WARNING: {warning}")
    return 0 if decision.passed else 1


SEQUENTIAL_IGNORES = {
    "inference": "--inference",
    "per_task": "--per-task",
    "alternative": "--alternative",
    "fail_underpowered": "--fail-underpowered",
    "min_discordant": "--min-discordant",
    "margin": "--margin",
    "method": "--method",
}


def _refuse_for_sequential(ctx: click.Context, seq: dict[str, Any]) -> None:
    """A candidate that stopped sequentially is judged by its design's decision (the pooled
    pairs, on these scenes, at the run's alpha, two-sided or one-sided as recorded): refuse an
    option the gate would otherwise ignore, rather than answer another question than the one
    asked. A run recorded one-sided accepts --alternative one-sided (the question it answers)
    and refuses --require improvement (it cannot show one)."""
    from click.core import ParameterSource

    from evalharness.errors import EvalHarnessError

    sided = seq.get("alternative", "two-sided")
    given = [
        flag
        for name, flag in SEQUENTIAL_IGNORES.items()
        if ctx.get_parameter_source(name)
        in (ParameterSource.COMMANDLINE, ParameterSource.ENVIRONMENT)
        and not (name == "alternative" and sided == ctx.params["alternative"] == "one-sided")
    ]
    if given:
        them = "it" if len(given) == 1 else "them"
        raise EvalHarnessError(
            "the candidate stopped sequentially (--sequential-against): its verdict is the"
            f" design's decision on the pooled pairs of these scenes ({sided}, at the run's"
            f" alpha), which {', '.join(given)} cannot change; drop {them}, or gate a"
            " fixed-size run"
        )
    if sided == "one-sided" and ctx.params["require"] == "improvement":
        raise EvalHarnessError(
            "the candidate's sequential run was one-sided (--alternative one-sided: is it"
            " worse?): it cannot show an improvement; gate it with --require no-regression, or"
            " run it two-sided"
        )
