"""`evalharness sweep` and `evalharness variance`."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import click

from evalharness.cli import exit_codes
from evalharness.cli.options import (
    execution_options,
    policy_options,
    service_options,
    split_ints,
    suite_options,
)
from evalharness.cli.run import make_config


def _out_dir(func: Callable[..., Any]) -> Callable[..., Any]:
    return click.option(
        "--out-dir",
        type=click.Path(file_okay=False, path_type=Path),
        default=None,
        help="Where run files and the report go (default reports/<study>-<suite>-<policy>).",
    )(func)


def _log(quiet: bool) -> Callable[[str], None]:
    return (lambda line: None) if quiet else (lambda line: click.echo(line, err=True))


def _error_summaries(run_files: Iterable[Path]) -> None:
    """The distinct error messages of each run file that has failed trials."""
    from evalharness.analysis.failures import error_groups, format_error_groups
    from evalharness.record.reader import read_run

    for path in run_files:
        lines = format_error_groups(error_groups(read_run(path).records))
        if lines:
            click.echo(f"{path}: " + lines[0])
            for line in lines[1:]:
                click.echo(line)


@click.command(epilog=exit_codes(0, 2, 3, 130))
@policy_options
@suite_options
@click.option(
    "--trials", type=click.IntRange(min=1), default=None, help="Override trials per episode."
)
@execution_options
@service_options
@_out_dir
@click.option(
    "--checkpoints",
    "template",
    required=True,
    metavar="TEMPLATE",
    help="Checkpoint path with {epoch}, e.g. ckpts/early_fusion/epoch_{epoch}.pt",
)
@click.option(
    "--epochs",
    default="1,5,10,15,18,20,25,30,40,50,60,70,80,90,100",
    show_default=True,
    help="The epochs to evaluate, comma-separated: each one's checkpoint is --checkpoints with"
    " {epoch} replaced.",
)
@click.option(
    "--confirm-seed",
    type=click.IntRange(min=0),
    default=None,
    help="Master seed of the confirmation run (default: the suite's seed + 1000).",
)
def sweep(
    policy_spec: str,
    policy_args: tuple[str, ...],
    suite: str,
    tasks: str | None,
    episodes: int | None,
    seed: int | None,
    trials: int | None,
    workers: int | None,
    trial_timeout: float | None,
    executor: str,
    ray_address: str | None,
    max_errors: int | None,
    max_error_rate: float,
    quiet: bool,
    force: bool,
    retry_errors: bool,
    policy_service: bool,
    max_batch: int,
    max_wait_ms: float,
    policy_instances: int,
    reply_timeout: float | None,
    allow_remote: bool,
    policy_gpus: float,
    out_dir: Path | None,
    template: str,
    epochs: str,
    confirm_seed: int | None,
) -> None:
    """Evaluate every listed checkpoint, name the best (by the pooled success rate over all
    trials) per task and overall, and confirm the best on a held-out seed set. Re-running
    resumes (finished checkpoints are kept; --force starts every run file over)."""
    from evalharness.outputs import ensure_dir, write_text
    from evalharness.report.studies import require_plotting, sweep_markdown, sweep_plot, sweep_text
    from evalharness.sweep import checkpoint_paths, run_sweep, sweep_json

    require_plotting()  # before hours of evaluation, not after
    epoch_list = split_ints(epochs, "--epochs")
    checkpoint_paths(template, epoch_list)  # all must exist before anything runs
    base = make_config(
        policy_spec,
        policy_args,
        None,
        suite,
        tasks,
        episodes,
        trials,
        seed,
        Path("unused.mcap"),
        workers=workers,
        trial_timeout=trial_timeout,
        executor=executor,
        ray_address=ray_address,
        max_errors=max_errors,
        max_error_rate=max_error_rate,
        policy_service=policy_service,
        max_batch=max_batch,
        max_wait_ms=max_wait_ms,
        policy_instances=policy_instances,
        reply_timeout=reply_timeout,
        allow_remote=allow_remote,
        policy_gpus=policy_gpus,
        force=force,
        retry_errors=retry_errors,
    )
    out = out_dir or Path("reports") / f"sweep-{base.scenario.name}-{policy_spec.split(':')[-1]}"
    ensure_dir(out)
    result = run_sweep(base, template, epoch_list, out, confirm_seed, on_run=_log(quiet))
    write_text(out / "sweep.md", sweep_markdown(result, base.command))
    write_text(out / "sweep.json", json.dumps(sweep_json(result), indent=2))
    sweep_plot(result, out / "sweep.png", title=policy_spec)
    click.echo(sweep_text(result))
    _error_summaries([*(p.run_file for p in result.points), result.confirmation.run_file])
    click.echo(f"report: {out / 'sweep.md'}, {out / 'sweep.png'}, {out / 'sweep.json'}")


@click.command(epilog=exit_codes(0, 2, 3, 130))
@policy_options
@click.option(
    "--checkpoint",
    default=None,
    metavar="PATH",
    help="Checkpoint file or directory handed to the policy factory (every repeat uses it).",
)
@suite_options
@execution_options
@service_options
@_out_dir
@click.option(
    "--trials-per-episode",
    default="10,20,30,40,50,100",
    show_default=True,
    help="The trial counts per episode to study, comma-separated (one row each).",
)
@click.option(
    "--repeats",
    type=click.IntRange(min=2),
    default=10,
    show_default=True,
    help="Independent repeats of each evaluation (new noise seeds each; their spread is the"
    " variance studied).",
)
@click.option(
    "--fixed-noise",
    is_flag=True,
    help="Use the same noise seeds in every repeat (repeats are then identical).",
)
def variance(
    policy_spec: str,
    policy_args: tuple[str, ...],
    checkpoint: str | None,
    suite: str,
    tasks: str | None,
    episodes: int | None,
    seed: int | None,
    workers: int | None,
    trial_timeout: float | None,
    executor: str,
    ray_address: str | None,
    max_errors: int | None,
    max_error_rate: float,
    quiet: bool,
    force: bool,
    retry_errors: bool,
    policy_service: bool,
    max_batch: int,
    max_wait_ms: float,
    policy_instances: int,
    reply_timeout: float | None,
    allow_remote: bool,
    policy_gpus: float,
    out_dir: Path | None,
    trials_per_episode: str,
    repeats: int,
    fixed_noise: bool,
) -> None:
    """Repeat the whole evaluation with the scenes fixed and the noise stream varied, for
    several trials-per-episode counts: mean, std (ddof=1), min, max vs the binomial std.
    Re-running resumes (--force starts every run file over)."""
    from evalharness.outputs import ensure_dir, write_text
    from evalharness.policies.loader import parse_policy_args
    from evalharness.report.studies import (
        require_plotting,
        variance_markdown,
        variance_plot,
        variance_table,
    )
    from evalharness.report.tables import render
    from evalharness.variance import run_file, run_variance, variance_json

    require_plotting()
    counts = split_ints(trials_per_episode, "--trials-per-episode")
    base = make_config(
        policy_spec,
        policy_args,
        checkpoint,
        suite,
        tasks,
        episodes,
        None,
        seed,
        Path("unused.mcap"),
        workers=workers,
        trial_timeout=trial_timeout,
        executor=executor,
        ray_address=ray_address,
        max_errors=max_errors,
        max_error_rate=max_error_rate,
        policy_service=policy_service,
        max_batch=max_batch,
        max_wait_ms=max_wait_ms,
        policy_instances=policy_instances,
        reply_timeout=reply_timeout,
        allow_remote=allow_remote,
        policy_gpus=policy_gpus,
        force=force,
        retry_errors=retry_errors,
    )
    name = policy_spec.split(":")[-1]
    out = out_dir or Path("reports") / f"variance-{base.scenario.name}-{name}"
    ensure_dir(out)
    rows = run_variance(base, counts, repeats, out, fixed_noise, on_run=_log(quiet))
    write_text(out / "variance.md", variance_markdown(rows, base.command, fixed_noise))
    write_text(out / "variance.json", json.dumps(variance_json(rows, fixed_noise), indent=2))
    args = " ".join(f"{k}={v}" for k, v in sorted(parse_policy_args(policy_args).items()))
    variance_plot(
        rows,
        out / "variance.png",
        title=f"{policy_spec}{' ' + args if args else ''} @ {checkpoint or 'no checkpoint'}",
    )
    headers, body = variance_table(rows)
    click.echo(render(headers, body))
    _error_summaries(run_file(out, n, r) for n in counts for r in range(repeats))
    click.echo(f"report: {out / 'variance.md'}, {out / 'variance.png'}, {out / 'variance.json'}")
