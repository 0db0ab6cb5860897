"""`evalharness run`."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click

from evalharness.cli import exit_codes
from evalharness.cli.options import (
    PROBABILITY,
    AliasedOption,
    FiniteFloatRange,
    execution_options,
    policy_options,
    service_options,
    split_tasks,
    suite_options,
)

if TYPE_CHECKING:
    from evalharness.runner import RunConfig


def describe_policy(spec: str, args: dict[str, Any], checkpoint: str | None) -> str:
    """`plugin:oracle {noise_std=0.5} @ ckpt.pt`: the policy as the headers show it."""
    text = spec
    if args:
        text += " {" + ", ".join(f"{k}={v!r}" for k, v in args.items()) + "}"
    return text + (f" @ {checkpoint}" if checkpoint else "")


def make_config(
    policy_spec: str,
    policy_args: tuple[str, ...],
    checkpoint: str | None,
    suite: str,
    tasks: str | None,
    episodes: int | None,
    trials: int | None,
    seed: int | None,
    out: Path | None,
    **settings: Any,
) -> RunConfig:
    """Parse the options `run`, `sweep` and `variance` share into a RunConfig."""
    from evalharness.policies.loader import parse_policy_args
    from evalharness.runner import RunConfig, check_ignored_options, default_out
    from evalharness.scenarios import load_scenario
    from evalharness.suites import resolve

    scenario = load_scenario(suite).narrow(split_tasks(tasks), episodes, trials, seed)
    args = parse_policy_args(policy_args)
    cfg = RunConfig(
        resolved=resolve(scenario.adapter),  # the one question to the suite registry
        policy=policy_spec,
        policy_args=args,
        checkpoint=checkpoint,
        scenario=scenario,
        out=out or default_out(policy_spec, scenario, checkpoint, args),
        command=shlex.join(["evalharness", *sys.argv[1:]]),
        **settings,
    )
    check_ignored_options(cfg)  # before a study creates its directory
    return cfg


@click.command(epilog=exit_codes(0, 2, 3, 130))
@policy_options
@click.option(
    "--checkpoint",
    type=str,
    default=None,
    metavar="PATH",
    help="Checkpoint file or directory handed to the policy factory.",
)
@suite_options
@click.option(
    "--trials", type=click.IntRange(min=1), default=None, help="Override trials per episode."
)
@execution_options
@service_options
@click.option(
    "-o",
    "--output",
    "--out",
    "out",
    cls=AliasedOption,
    hidden_aliases=("--out",),
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Run file to write (default: runs/<suite>-<policy>[-<checkpoint>][-args<digest>]"
    "-seed<seed>[-e<episodes>][-t<trials>][-<n>tasks<digest>].mcap: the overrides of the plan"
    " are in the name).",
)
@click.option(
    "--sequential-against",
    type=click.Path(dir_okay=False, exists=False, path_type=Path),
    default=None,
    metavar="BASELINE.mcap",
    help="Run the plan in a seeded random order, pair each trial with BASELINE's and stop as"
    " soon as the anytime-valid e-process decides (E >= 1/alpha), or at --max-trials.",
)
@click.option(
    "--alpha",
    type=PROBABILITY,
    default=0.05,
    show_default=True,
    help="With --sequential-against: the level of the sequential test.",
)
@click.option(
    "--max-trials",
    type=click.IntRange(min=1),
    default=None,
    metavar="N",
    help="With --sequential-against: stop after N trials without a decision (the budget).",
)
@click.option(
    "--sequential-design",
    type=click.Choice(["mixture", "planned", "hedged"]),
    default=None,
    help="With --sequential-against: the anytime-valid e-process. mixture (the default): the"
    " Beta(1/2,1/2) mixture of PROTOCOL section 4, quick for any large effect; planned: the"
    " likelihood ratio at --planned-gap/--planned-discordance, the fewest rollouts at that"
    " effect; hedged: half of each. `evalharness plan --sequential` compares them.",
)
@click.option(
    "--planned-gap",
    type=FiniteFloatRange(0, 1, min_open=True, max_open=True),
    default=None,
    metavar="G",
    help="With --sequential-design planned|hedged: the gap in success rate the design is"
    " planned for, p10 - p01 as a fraction (0.1 = 10 points; the effect of `plan`).",
)
@click.option(
    "--planned-discordance",
    type=FiniteFloatRange(0, 1, min_open=True),
    default=None,
    metavar="PSI",
    help="With --planned-gap: the planned discordance p10 + p01, P(the two policies disagree on"
    " a trial) (`plan`'s --discordance).",
)
@click.option(
    "--looks",
    type=click.IntRange(min=1),
    default=None,
    metavar="K",
    help="With --sequential-against and --max-trials N: a group-sequential design instead,"
    " testing only after K equally spaced groups of trials up to N (Lan-DeMets O'Brien-Fleming"
    " bounds; valid at its looks only).",
)
@click.option(
    "--alternative",
    type=click.Choice(["two-sided", "one-sided"]),
    default="two-sided",
    show_default=True,
    help="With --sequential-against: two-sided (either policy better) or one-sided (the"
    " baseline better: a regression, the question `gate --require no-regression` asks by"
    " default; stops sooner for it, never for an improvement).",
)
@click.option(
    "--resume",
    is_flag=True,
    help="Continue an interrupted run file: keep its trials, run only the missing ones. "
    "Refused if the settings or the policy's code differ.",
)
def run(
    policy_spec: str,
    policy_args: tuple[str, ...],
    checkpoint: str | None,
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
    out: Path | None,
    sequential_against: Path | None,
    alpha: float,
    max_trials: int | None,
    sequential_design: str | None,
    planned_gap: float | None,
    planned_discordance: float | None,
    looks: int | None,
    alternative: str,
    resume: bool,
) -> None:
    """Evaluate a policy on a suite: run every planned trial, record each to an MCAP run file,
    and print per-task success rates with Wilson 95% intervals.

    \b
    Example:
      evalharness run --policy plugin:oracle --suite metaworld-mt10 --episodes 2 --trials 3
    """
    from evalharness.analysis.failures import error_groups, format_error_groups
    from evalharness.analysis.summary import summarize
    from evalharness.errors import EvalHarnessError
    from evalharness.report.summary import render_summary
    from evalharness.runner import check_usable, execute, prepare
    from evalharness.sequential import describe, design_from_options

    sequential = (sequential_design, planned_gap, planned_discordance, looks)
    if sequential_against is None and (
        max_trials is not None or alpha != 0.05 or sequential != (None,) * 4
        or alternative != "two-sided"
    ):  # fmt: skip
        raise EvalHarnessError(
            "--alpha, --max-trials, --sequential-design, --planned-gap, --planned-discordance,"
            " --looks and --alternative apply to --sequential-against only"
        )
    design = design_from_options(
        sequential_design, alternative, planned_gap, planned_discordance, looks, max_trials
    )
    cfg = make_config(
        policy_spec,
        policy_args,
        checkpoint,
        suite,
        tasks,
        episodes,
        trials,
        seed,
        out,
        workers=workers,
        trial_timeout=trial_timeout,
        executor=executor,
        ray_address=ray_address,
        force=force,
        resume=resume,
        retry_errors=retry_errors,
        max_errors=max_errors,
        max_error_rate=max_error_rate,
        policy_service=policy_service,
        max_batch=max_batch,
        max_wait_ms=max_wait_ms,
        policy_instances=policy_instances,
        reply_timeout=reply_timeout,
        allow_remote=allow_remote,
        policy_gpus=policy_gpus,
        sequential_against=sequential_against,
        sequential_alpha=alpha,
        max_trials=max_trials,
        sequential_design=design,
    )
    prepared = prepare(cfg)
    if not quiet:
        for note in prepared.notes:
            click.echo(f"note: {note}", err=True)
    earlier = list(prepared.previous.records if prepared.previous else ())
    if prepared.previous is not None:
        retried = prepared.info["resumes"][-1]["retried"]
        click.echo(
            f"resuming {cfg.out}: {len(earlier)} trials recovered"
            + (f" ({retried} error/timeout trials to retry)" if retry_errors else "")
            + f", {len(prepared.trials)} to run",
            err=True,
        )
    progress = _Progress(prepared.planned, initial=earlier, disable=quiet)
    try:
        records = execute(prepared, on_record=progress.update)
    finally:
        progress.close()
    everything = [*earlier, *(r.to_json() for r in records)]
    scenario = cfg.scenario
    click.echo(
        f"{scenario.name}: {describe_policy(policy_spec, dict(cfg.policy_args), checkpoint)},"
        f" seed {scenario.seed}"
    )
    click.echo(
        render_summary(
            summarize(
                [(r["key"]["task"], r["status"], r["success"]) for r in everything],
                scenario.task_names,
            )
        )
    )
    for line in format_error_groups(error_groups(everything)):
        click.echo(line)
    if prepared.monitor is not None and prepared.monitor.decision is not None:
        click.echo(describe(prepared.monitor.decision))
    click.echo(f"run file: {cfg.out} ({len(everything)} trials)")
    check_usable(everything, cfg.out, details=False, max_error_rate=cfg.max_error_rate)


class _Progress:
    """done/total, running success rate and ETA on stderr."""

    def __init__(self, total: int, initial: list[dict[str, Any]], disable: bool) -> None:
        from tqdm import tqdm

        self.done = len(initial)
        self.successes = sum(bool(r["success"]) for r in initial)
        self.bar = tqdm(
            total=total,
            initial=self.done,
            unit="trial",
            disable=disable,
            file=sys.stderr,
            dynamic_ncols=True,
            smoothing=0.1,
        )

    def update(self, record: object) -> None:
        self.done += 1
        self.successes += bool(getattr(record, "success", False))
        self.bar.set_postfix_str(f"success {100 * self.successes / self.done:.1f}%", refresh=False)
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()
