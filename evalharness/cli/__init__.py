"""The `evalharness` command line: a thin layer over the library.

Subcommands are imported only when invoked (or listed), and import heavy packages inside their
bodies, so `evalharness --help` starts fast and never imports a simulator.
"""

from __future__ import annotations

import importlib
import sys
from typing import Any

import click

from evalharness import __version__
from evalharness.errors import EvalHarnessError

EXIT_CODES = """\b
Exit codes:
  0  success (gate: passed)
  1  gate failed (significant regression, or required improvement not shown)
  2  bad input or usage (unknown suite, malformed file, runs that cannot be paired)
  3  run stopped early by --max-errors (the run file is valid; --resume continues it)
  130 interrupted (Ctrl-C / SIGTERM; the run file is valid; --resume continues it)
"""

_COMMANDS = {
    "run": ("evalharness.cli.run:run", "Evaluate a policy on a suite and record a run file."),
    "compare": ("evalharness.cli.compare:compare", "Compare runs trial by trial (McNemar)."),
    "gate": ("evalharness.cli.gate:gate", "Fail a build on a significant regression."),
    "inspect": ("evalharness.cli.inspect:inspect_cmd", "Show what a run file holds."),
    "plan": ("evalharness.cli.plan:plan", "Pairs needed to detect a difference (power)."),
    "sweep": ("evalharness.cli.studies:sweep", "Scan checkpoints; confirm the best on new seeds."),
    "variance": ("evalharness.cli.studies:variance", "Spread of success over repeated runs."),
    "train": ("evalharness.cli.train:train", "Train a reference learned policy (needs torch)."),
    "suites": ("evalharness.cli.listing:suites", "List built-in suites and adapters."),
    "policies": ("evalharness.cli.listing:policies", "List installed policy plugins."),
}


class LazyGroup(click.Group):
    """A group whose subcommands are imported on first use; EvalHarnessError becomes one line
    on stderr and exit code 2 (a traceback only with --debug)."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(_COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in _COMMANDS:
            return None
        module, _, attr = _COMMANDS[name][0].partition(":")
        command: click.Command = getattr(importlib.import_module(module), attr)
        return command

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        with formatter.section("Commands"):
            formatter.write_dl([(name, help_) for name, (_, help_) in _COMMANDS.items()])

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except EvalHarnessError as exc:
            if ctx.obj and ctx.obj.get("debug"):
                raise
            click.echo(f"error: {exc}", err=True)
            ctx.exit(exc.exit_code)


@click.group(
    cls=LazyGroup, epilog=EXIT_CODES, context_settings={"help_option_names": ["-h", "--help"]}
)
@click.version_option(__version__, prog_name="evalharness")
@click.option("--debug", is_flag=True, help="Show tracebacks instead of one-line errors.")
@click.pass_context
def cli(ctx: click.Context, debug: bool) -> None:
    """Statistically rigorous evaluation of robot manipulation policies."""
    ctx.obj = {"debug": debug}


def main() -> None:
    try:
        cli.main(prog_name="evalharness")
    except KeyboardInterrupt:
        click.echo("interrupted", err=True)
        sys.exit(130)
