"""`evalharness run`."""

from __future__ import annotations

import shlex
import signal
import sys
from pathlib import Path

import click

from evalharness.cli import EXIT_CODES


def _split_tasks(value: str | None) -> list[str] | None:
    if value is None:
        return None
    return [t.strip() for t in value.split(",") if t.strip()]


@click.command(epilog=EXIT_CODES)
@click.option(
    "--policy",
    "policy_spec",
    required=True,
    metavar="SPEC",
    help="plugin:NAME, package.module:attr or path/file.py:attr.",
)
@click.option(
    "--policy-arg",
    "policy_args",
    multiple=True,
    metavar="KEY=VALUE",
    help='Argument for the policy factory (typed: 1, 0.5, true, "text").',
)
@click.option(
    "--checkpoint",
    type=str,
    default=None,
    metavar="PATH",
    help="Checkpoint file or directory handed to the policy factory.",
)
@click.option(
    "--suite",
    required=True,
    metavar="NAME|FILE",
    help="A built-in suite name (see `evalharness suites`) or a scenario .toml file.",
)
@click.option("--tasks", default=None, metavar="A,B", help="Run only these tasks.")
@click.option("--episodes", type=int, default=None, help="Override episodes (scenes) per task.")
@click.option("--trials", type=int, default=None, help="Override trials per episode.")
@click.option("--seed", type=int, default=None, help="Override the master seed.")
@click.option(
    "--workers", type=int, default=None, help="Worker processes (default: number of cores)."
)
@click.option(
    "--trial-timeout",
    type=float,
    default=None,
    metavar="SECONDS",
    help="Record a trial that runs longer as 'timeout'.",
)
@click.option(
    "--out",
    type=click.Path(dir_okay=False, path_type=Path),
    default=None,
    help="Run file to write (default: runs/<suite>-<policy>-seed<seed>.mcap).",
)
@click.option("--force", is_flag=True, help="Replace an existing output file.")
@click.option(
    "--resume",
    is_flag=True,
    help="Continue an interrupted run file: keep its trials, run only the missing ones. "
    "Refused if the settings differ.",
)
@click.option(
    "--max-errors",
    type=int,
    default=None,
    metavar="N",
    help="Stop (exit 3) once more than N trials of this session failed with error/timeout.",
)
@click.option("--quiet", is_flag=True, help="No progress bar.")
def run(
    policy_spec: str,
    policy_args: tuple[str, ...],
    checkpoint: str | None,
    suite: str,
    tasks: str | None,
    episodes: int | None,
    trials: int | None,
    seed: int | None,
    workers: int | None,
    trial_timeout: float | None,
    out: Path | None,
    force: bool,
    resume: bool,
    max_errors: int | None,
    quiet: bool,
) -> None:
    """Evaluate a policy on a suite: run every planned trial, record each to an MCAP run file,
    and print per-task success rates with Wilson 95% intervals.

    \b
    Example:
      evalharness run --policy plugin:oracle --suite metaworld-mt10 --episodes 2 --trials 3
    """
    from evalharness.errors import EvalHarnessError
    from evalharness.policies.loader import parse_policy_args
    from evalharness.report.summary import render_summary, summarize
    from evalharness.runner import RunConfig, RunInterrupted, default_out, execute, prepare
    from evalharness.scenarios import load_scenario

    if workers is not None and workers < 1:
        raise EvalHarnessError(f"--workers must be >= 1, got {workers}")
    if trial_timeout is not None and trial_timeout <= 0:
        raise EvalHarnessError(f"--trial-timeout must be > 0, got {trial_timeout}")
    scenario = load_scenario(suite).narrow(_split_tasks(tasks), episodes, trials, seed)
    cfg = RunConfig(
        policy=policy_spec,
        policy_args=parse_policy_args(policy_args),
        checkpoint=checkpoint,
        scenario=scenario,
        out=out or default_out(policy_spec, scenario),
        workers=workers,
        trial_timeout=trial_timeout,
        force=force,
        resume=resume,
        max_errors=max_errors,
        command=shlex.join(["evalharness", *sys.argv[1:]]),
    )
    if force and resume:
        raise EvalHarnessError("--force and --resume exclude each other")
    prepared = prepare(cfg)
    earlier = [
        (r["key"]["task"], r["status"], r["success"])
        for r in (prepared.previous.records if prepared.previous else ())
    ]
    if prepared.previous is not None:
        click.echo(
            f"resuming {cfg.out}: {len(earlier)} trials recovered, {len(prepared.trials)} to run",
            err=True,
        )
    progress = _Progress(prepared.planned, initial=earlier, disable=quiet)
    previous_handler = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        records = execute(prepared, on_record=progress.update)
    except RunInterrupted as exc:
        progress.close()
        command = cfg.command if "--resume" in cfg.command else f"{cfg.command} --resume"
        click.echo(f"{exc}; resume with:\n  {command}", err=True)
        raise SystemExit(130) from None
    finally:
        signal.signal(signal.SIGTERM, previous_handler)
        progress.close()
    click.echo(
        f"{scenario.name}: {policy_spec}"
        + (f" @ {checkpoint}" if checkpoint else "")
        + f", seed {scenario.seed}"
    )
    click.echo(
        render_summary(
            summarize(
                [*earlier, *((r.key.task, r.status, r.success) for r in records)],
                scenario.task_names,
            )
        )
    )
    click.echo(f"run file: {cfg.out} ({len(earlier) + len(records)} trials)")


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


class _Progress:
    """done/total, running success rate and ETA on stderr."""

    def __init__(self, total: int, initial: list[tuple[str, str, bool]], disable: bool) -> None:
        from tqdm import tqdm

        self.done = len(initial)
        self.successes = sum(bool(s) for _, _, s in initial)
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
