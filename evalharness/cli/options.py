"""Options shared by several commands: one name for one idea across the command line.

`-o/--output` names a file a command writes, `--out-dir` a directory, `--json` prints the
result as JSON, `--debug` (anywhere on the line) shows tracebacks; `--policy`,
`--policy-arg`, `--suite`, `--tasks`, `--episodes`, `--seed` mean the same in `run`, `sweep` and
`variance`, and so do the execution options (`--workers`, `--trial-timeout`, `--max-errors`,
`--quiet`, `--force`). Numeric options are range-checked by click, with the option's name in
the message.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import click

METHODS = ("auto", "exact", "yates", "chi2", "midp")

Decorator = Callable[[Callable[..., Any]], Callable[..., Any]]


class FiniteFloatRange(click.FloatRange):
    """click's FloatRange, refusing nan and infinities (they compare false with every bound)."""

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> Any:
        import math

        number = super().convert(value, param, ctx)
        if not math.isfinite(number):
            self.fail(f"{value!r} is not a finite number.", param, ctx)
        return number


PROBABILITY = FiniteFloatRange(0, 1, min_open=True, max_open=True)


class AliasedOption(click.Option):
    """An option that still accepts old spellings (`hidden_aliases`), left out of --help: one
    name per idea on screen, and yesterday's scripts keep working."""

    def __init__(self, *args: Any, hidden_aliases: tuple[str, ...] = (), **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.hidden_aliases = tuple(hidden_aliases)

    def get_help_record(self, ctx: click.Context) -> tuple[str, str] | None:
        shown = self.opts
        self.opts = [o for o in shown if o not in self.hidden_aliases]
        try:
            return super().get_help_record(ctx)
        finally:
            self.opts = shown


def _stack(decorators: list[Decorator]) -> Decorator:
    def apply(func: Callable[..., Any]) -> Callable[..., Any]:
        for decorator in reversed(decorators):
            func = decorator(func)
        return func

    return apply


def _policy_options(spec_help: str) -> Decorator:
    return _stack(
        [
            click.option("--policy", "policy_spec", required=True, metavar="SPEC", help=spec_help),
            click.option(
                "--policy-arg",
                "policy_args",
                multiple=True,
                metavar="KEY=VALUE",
                help='Argument for the policy factory (repeatable; typed: 1, 0.5, true, "text").',
            ),
        ]
    )


policy_options = _policy_options(
    "plugin:NAME, package.module:attr, path/file.py:attr, lerobot:DIR (a saved LeRobot"
    " policy, served from the LeRobot runtime), remote:HOST:PORT (a policy `evalharness serve`"
    " serves; token from $EVALHARNESS_TOKEN), or openpi:HOST:PORT (an openpi policy server;"
    " --policy-arg preset=libero|raw)."
)
# `serve`: the policy it builds (never a remote: one)
local_policy_options = _policy_options(
    "plugin:NAME, package.module:attr, path/file.py:attr, or lerobot:DIR (a saved LeRobot"
    " policy: served from the LeRobot runtime's interpreter)."
)

suite_options = _stack(
    [
        click.option(
            "--suite",
            required=True,
            metavar="NAME|FILE",
            help="A built-in suite name (see `evalharness suites`) or a scenario .toml file.",
        ),
        click.option("--tasks", default=None, metavar="A,B", help="Run only these tasks."),
        click.option(
            "--episodes",
            type=click.IntRange(min=1),
            default=None,
            help="Override episodes (scenes) per task.",
        ),
        click.option(
            "--seed", type=click.IntRange(min=0), default=None, help="Override the master seed."
        ),
    ]
)

execution_options = _stack(
    [
        click.option(
            "--workers",
            type=click.IntRange(min=1),
            default=None,
            help="Worker processes (default: number of cores).",
        ),
        click.option(
            "--trial-timeout",
            type=FiniteFloatRange(min=0, min_open=True),
            default=None,
            metavar="SECONDS",
            help="Record a trial that runs longer as 'timeout'.",
        ),
        click.option(
            "--max-errors",
            type=click.IntRange(min=0),
            default=None,
            metavar="N",
            help="Stop (exit 3) once more than N trials of this session failed with error/timeout.",
        ),
        click.option(
            "--max-error-rate",
            type=FiniteFloatRange(0, 1),
            default=0.2,
            show_default=True,
            metavar="FRACTION",
            help="Exit 3 (no usable result) when more than this fraction of the run's trials"
            " ended in error/timeout; the run file keeps them.",
        ),
        click.option(
            "--executor",
            type=click.Choice(["local", "ray"]),
            default="local",
            show_default=True,
            help="Where trials run: local worker processes, or Ray actors on a cluster"
            " (needs the ray extra; see --ray-address).",
        ),
        click.option(
            "--ray-address",
            default=None,
            metavar="ADDR",
            help="With --executor ray: the cluster to join (HOST:PORT of `ray start --head`,"
            " or ray://...); default $RAY_ADDRESS, a local cluster if one runs, else a new one.",
        ),
        click.option("--quiet", is_flag=True, help="No progress output."),
        click.option("--force", is_flag=True, help="Replace existing run files."),
        click.option(
            "--retry-errors",
            is_flag=True,
            help="Continue the run file(s) and run again the trials recorded as error/timeout.",
        ),
    ]
)

service_options = _stack(
    [
        click.option(
            "--policy-service",
            is_flag=True,
            help="Build the policy once, in one policy process that every worker queries"
            " (batched); outcomes are the same as in-process.",
        ),
        click.option(
            "--max-batch",
            type=click.IntRange(min=1),
            default=16,
            show_default=True,
            help="With --policy-service: most requests per act_batch call.",
        ),
        click.option(
            "--max-wait-ms",
            type=FiniteFloatRange(min=0),
            default=0.0,
            show_default=True,
            help="With --policy-service: how long a batch waits for more requests.",
        ),
        click.option(
            "--policy-instances",
            type=click.IntRange(min=1, max=64),
            default=1,
            show_default=True,
            metavar="N",
            help="With --policy-service and a policy without act_batch: build it N times in"
            " the policy process, so that N trials run at a time (not on Ray).",
        ),
        click.option(
            "--reply-timeout",
            type=FiniteFloatRange(min=0, min_open=True),
            default=None,
            metavar="SECONDS",
            help="A served policy (remote:, openpi: or --policy-service) that does not answer"
            " a request in this long fails the trial (default 120; a stopped server is found"
            " sooner by pings).",
        ),
        click.option(
            "--allow-remote",
            is_flag=True,
            help="Let an openpi: policy be reached on a host that is not loopback (openpi"
            " servers have no token: observations and actions cross the network in clear).",
        ),
        click.option(
            "--policy-gpus",
            type=FiniteFloatRange(min=0),
            default=0.0,
            show_default=True,
            metavar="N",
            help="With --executor ray --policy-service: GPUs of the policy service actor.",
        ),
    ]
)


def _pairing(errors_default: str) -> Decorator:
    return _stack(
        [
            click.option(
                "--alpha",
                type=PROBABILITY,
                default=0.05,
                show_default=True,
                help="Level of the tests (a p value below it is significant; Holm's adjusted"
                " p values across tasks are compared with it).",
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
                default=errors_default,
                show_default=True,
                help="Trials with status error/timeout: count as failures, or drop the pair.",
            ),
            click.option(
                "--allow-partial",
                is_flag=True,
                help="Pair only the trial keys both runs have (reports how many dropped).",
            ),
            click.option(
                "--inference",
                type=click.Choice(["scenes", "population"]),
                default="scenes",
                show_default=True,
                help="The question p answers. scenes: is B different from A on these benchmark"
                " scenes (McNemar). population: would it differ on new scenes from the same"
                " generator (cluster sign-flip, cluster-robust intervals; needs many scenes).",
            ),
            click.option(
                "--label",
                "labels",
                multiple=True,
                metavar="NAME",
                help="Name of a run in the output, in argument order (baseline first; repeatable;"
                " default: the file name, with its directory when names collide).",
            ),
        ]
    )


pairing_options = _pairing("fail")  # compare: errors count as failures unless told otherwise
gate_pairing_options = _pairing("exclude")  # gate: errors are its infrastructure check's


def split_tasks(value: str | None, required: bool = False) -> list[str] | None:
    """`--tasks a,b` -> ['a', 'b']; None when not given; an empty list is an error."""
    from evalharness.errors import EvalHarnessError

    if value is None:
        return None
    tasks = [t.strip() for t in value.split(",") if t.strip()]
    if not tasks:
        hint = "" if required else " (leave it out to run them all)"
        raise EvalHarnessError(f"--tasks names no task: {value!r}{hint}")
    return tasks


def split_ints(value: str, option: str) -> list[int]:
    """`--epochs 1,5,10` -> [1, 5, 10]; positive integers only."""
    from evalharness.errors import EvalHarnessError

    try:
        out = [int(v) for v in value.split(",") if v.strip()]
    except ValueError:
        raise EvalHarnessError(f"{option} must be comma-separated integers: {value!r}") from None
    if not out or min(out) < 1:
        raise EvalHarnessError(f"{option} must list positive integers: {value!r}")
    return out
