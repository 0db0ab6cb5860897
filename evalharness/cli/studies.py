"""`evalharness sweep` and `evalharness variance`."""

from __future__ import annotations

import json
import shlex
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from evalharness.cli import EXIT_CODES

if TYPE_CHECKING:
    from evalharness.runner import RunConfig


def _ints(value: str, option: str) -> list[int]:
    from evalharness.errors import EvalHarnessError

    try:
        out = [int(v) for v in value.split(",") if v.strip()]
    except ValueError:
        raise EvalHarnessError(f"{option} must be comma-separated integers: {value!r}") from None
    if not out or min(out) < 1:
        raise EvalHarnessError(f"{option} must list positive integers: {value!r}")
    return out


def _base(
    policy: str,
    policy_args: tuple[str, ...],
    checkpoint: str | None,
    suite: str,
    tasks: str | None,
    episodes: int | None,
    workers: int | None,
) -> RunConfig:
    from evalharness.policies.loader import parse_policy_args
    from evalharness.runner import RunConfig as Config
    from evalharness.scenarios import load_scenario

    task_list = [t.strip() for t in tasks.split(",")] if tasks else None
    scenario = load_scenario(suite).narrow(task_list, episodes)
    return Config(
        policy=policy,
        scenario=scenario,
        out=Path("unused.mcap"),
        policy_args=parse_policy_args(policy_args),
        checkpoint=checkpoint,
        workers=workers,
        command=shlex.join(["evalharness", *sys.argv[1:]]),
    )


def _common(func: Callable[..., Any]) -> Callable[..., Any]:
    for decorator in reversed(
        [
            click.option("--policy", "policy", required=True, metavar="SPEC"),
            click.option("--policy-arg", "policy_args", multiple=True, metavar="KEY=VALUE"),
            click.option("--suite", required=True, metavar="NAME|FILE"),
            click.option("--tasks", default=None, metavar="A,B"),
            click.option("--episodes", type=int, default=None),
            click.option("--workers", type=int, default=None),
            click.option(
                "--out-dir",
                type=click.Path(file_okay=False, path_type=Path),
                default=None,
                help="Where run files and the report go (default reports/...).",
            ),
        ]
    ):
        func = decorator(func)
    return func


@click.command(epilog=EXIT_CODES)
@_common
@click.option(
    "--checkpoints",
    "template",
    required=True,
    metavar="TEMPLATE",
    help="Checkpoint path with {epoch}, e.g. ckpts/early_fusion/epoch_{epoch}.pt",
)
@click.option("--epochs", default="1,5,10,15,18,20,25,30,40,50,60,70,80,90,100", show_default=True)
@click.option("--trials", type=int, default=None, help="Override trials per episode.")
@click.option(
    "--confirm-seed",
    type=int,
    default=None,
    help="Master seed of the confirmation run (default: the suite's seed + 1000).",
)
def sweep(
    policy: str,
    policy_args: tuple[str, ...],
    suite: str,
    tasks: str | None,
    episodes: int | None,
    workers: int | None,
    out_dir: Path | None,
    template: str,
    epochs: str,
    trials: int | None,
    confirm_seed: int | None,
) -> None:
    """Evaluate every listed checkpoint, name the best per task and overall, and confirm the
    best on a held-out seed set. Re-running resumes (finished checkpoints are kept)."""
    from evalharness.report.studies import sweep_markdown, sweep_plot, sweep_text
    from evalharness.sweep import checkpoint_paths, run_sweep, sweep_json

    epoch_list = _ints(epochs, "--epochs")
    checkpoint_paths(template, epoch_list)  # all must exist before anything runs
    base = _base(policy, policy_args, None, suite, tasks, episodes, workers)
    if trials is not None:
        from dataclasses import replace

        base = replace(base, scenario=base.scenario.narrow(trials=trials))
    out = out_dir or Path("reports") / f"sweep-{base.scenario.name}-{policy.split(':')[-1]}"
    result = run_sweep(
        base,
        template,
        epoch_list,
        out,
        confirm_seed,
        on_run=lambda line: click.echo(line, err=True),
    )
    (out / "sweep.md").write_text(sweep_markdown(result, base.command))
    (out / "sweep.json").write_text(json.dumps(sweep_json(result), indent=2))
    sweep_plot(result, out / "sweep.png")
    click.echo(sweep_text(result))
    click.echo(f"report: {out / 'sweep.md'}, {out / 'sweep.png'}, {out / 'sweep.json'}")


@click.command(epilog=EXIT_CODES)
@_common
@click.option("--checkpoint", default=None, metavar="PATH")
@click.option("--trials-per-episode", default="10,20,30,40,50,100", show_default=True)
@click.option("--repeats", type=int, default=10, show_default=True)
@click.option(
    "--fixed-noise",
    is_flag=True,
    help="Use the same noise seeds in every repeat (repeats are then identical).",
)
def variance(
    policy: str,
    policy_args: tuple[str, ...],
    suite: str,
    tasks: str | None,
    episodes: int | None,
    workers: int | None,
    out_dir: Path | None,
    checkpoint: str | None,
    trials_per_episode: str,
    repeats: int,
    fixed_noise: bool,
) -> None:
    """Repeat the whole evaluation with the scenes fixed and the noise stream varied, for
    several trials-per-episode counts: mean, std (ddof=1), min, max vs the binomial std."""
    from evalharness.report.studies import variance_markdown, variance_plot, variance_table
    from evalharness.report.tables import render
    from evalharness.variance import run_variance, variance_json

    counts = _ints(trials_per_episode, "--trials-per-episode")
    base = _base(policy, policy_args, checkpoint, suite, tasks, episodes, workers)
    out = out_dir or Path("reports") / f"variance-{base.scenario.name}-{policy.split(':')[-1]}"
    rows = run_variance(
        base, counts, repeats, out, fixed_noise, on_run=lambda line: click.echo(line, err=True)
    )
    (out / "variance.md").write_text(variance_markdown(rows, base.command, fixed_noise))
    (out / "variance.json").write_text(json.dumps(variance_json(rows, fixed_noise), indent=2))
    variance_plot(rows, out / "variance.png")
    headers, body = variance_table(rows)
    click.echo(render(headers, body))
    click.echo(f"report: {out / 'variance.md'}, {out / 'variance.png'}, {out / 'variance.json'}")
