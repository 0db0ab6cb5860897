"""The `evalharness` command line: a thin layer over the library.

Subcommands are imported only when invoked (or listed), and import heavy packages inside their
bodies, so `evalharness --help` starts fast and never imports a simulator.

Every failure leaves as one line on stderr and a documented exit code (`exit_codes`): click's
usage errors and EvalHarnessError exit 2, a run without a usable result exits 3, a replay that
does not reproduce its recorded outcomes exits 4, Ctrl-C and
SIGTERM exit 130 with the command that resumes, an unexpected exception is reported as an
internal error with exit code 70 (`--debug` shows its traceback). Exit code 1 is the gate's
"failed" and nothing else.
"""

from __future__ import annotations

import importlib
import shlex
import signal
import sys
from collections.abc import Sequence

import click

from evalharness import __version__
from evalharness.errors import EvalHarnessError, RunFailed, RunInterrupted

INTERNAL_ERROR = 70  # EX_SOFTWARE (sysexits.h)

_MEANINGS = {
    0: "success",
    1: "gate failed or inconclusive (a significant regression, no regression of --margin"
    " ruled out, or the required improvement not shown)",
    2: "bad input or usage (unknown suite, malformed file, runs that cannot be paired)",
    3: "no usable result: stopped by --max-errors, more error/timeout trials than"
    " --max-error-rate, every trial ended in error/timeout, or the policy server is gone (the"
    " run file is valid; --resume continues it)",
    4: "replay did not reproduce a recorded outcome (each difference is listed)",
    130: "interrupted (Ctrl-C / SIGTERM; the run file is valid; the resume command is printed)",
    INTERNAL_ERROR: "internal error (a bug; --debug shows the traceback)",
}


def exit_codes(*codes: int, meaning: dict[int, str] | None = None) -> str:
    """The exit-code epilog of a command that can return `codes` (70 is always possible);
    `meaning`: what a code means for this command, where that differs from `run`'s."""
    said = {**_MEANINGS, **(meaning or {})}
    lines = [f"  {code:<3} {said[code]}" for code in (*codes, INTERNAL_ERROR)]
    return "\b\nExit codes:\n" + "\n".join(lines) + "\n"


_COMMANDS = {
    "run": ("evalharness.cli.run:run", "Evaluate a policy on a suite and record a run file."),
    "compare": ("evalharness.cli.compare:compare", "Compare runs trial by trial (McNemar)."),
    "report": ("evalharness.cli.report:report", "A self-contained HTML report of a comparison."),
    "gate": ("evalharness.cli.gate:gate", "Fail a build on a significant regression."),
    "inspect": ("evalharness.cli.inspect:inspect_cmd", "Show what a run file holds."),
    "export": (
        "evalharness.cli.export:export",
        "Write recorded trials as a LeRobot dataset (for lerobot-train).",
    ),
    "correlate": (
        "evalharness.cli.correlate:correlate",
        "Correlate a recorded metric with success.",
    ),
    "plan": ("evalharness.cli.plan:plan", "Pairs needed to detect a difference (power)."),
    "sweep": ("evalharness.cli.studies:sweep", "Scan checkpoints; confirm the best on new seeds."),
    "variance": ("evalharness.cli.studies:variance", "Spread of success over repeated runs."),
    "replay": ("evalharness.cli.replay:replay", "Re-run recorded trials; record every step."),
    "view": ("evalharness.cli.view:view", "Serve a run or replay file to Foxglove in a browser."),
    "record": ("evalharness.cli.record:record", "Record real-robot trials (operator or CSV)."),
    "serve": ("evalharness.cli.serve:serve", "Serve one policy to simulator workers (network)."),
    "train": ("evalharness.cli.train:train", "Train a reference learned policy (needs torch)."),
    "suites": ("evalharness.cli.listing:suites", "List built-in suites, adapters and tasks."),
    "runtime": (
        "evalharness.cli.runtime:runtime",
        "Install the Python runtime of a suite (LIBERO).",
    ),
    "policies": ("evalharness.cli.listing:policies", "List installed policy plugins."),
}

_DEBUG = {"on": False}


class LazyGroup(click.Group):
    """A group whose subcommands are imported on first use."""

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


@click.group(
    cls=LazyGroup,
    epilog=exit_codes(0, 1, 2, 3, 130),
    context_settings={"help_option_names": ["-h", "--help"]},
)
@click.version_option(__version__, prog_name="evalharness")
@click.option("--debug", is_flag=True, help="Show tracebacks instead of one-line errors.")
def cli(debug: bool) -> None:
    """Statistically rigorous evaluation of robot manipulation policies."""
    _DEBUG["on"] = debug


def resume_command(argv: Sequence[str], prog_name: str = "evalharness") -> str:
    """The command that continues an interrupted invocation: `run` gains --resume; `sweep` and
    `variance` resume when re-run as they were. --force is dropped (it would start over)."""
    args = [a for a in argv if a != "--force"]
    words = [a for a in args if not a.startswith("-")]
    if words[:1] == ["run"] and "--resume" not in args:
        args.append("--resume")
    return shlex.join([prog_name, *args])


def _traceback_if_debug() -> None:
    """--debug: the traceback on stderr, before the one-line error; the exit code stays."""
    if _DEBUG["on"]:
        import traceback

        traceback.print_exc()


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def debug_anywhere(argv: Sequence[str]) -> list[str]:
    """`--debug` after the subcommand (`evalharness run ... --debug`) means what it means
    before it: it is moved to the front (up to a `--`, after which nothing is an option)."""
    argv = list(argv)
    cut = argv.index("--") if "--" in argv else len(argv)
    if "--debug" not in argv[:cut]:
        return argv
    return ["--debug", *(a for a in argv[:cut] if a != "--debug"), *argv[cut:]]


def run_guarded(command: click.Command, argv: Sequence[str], prog_name: str) -> int:
    """Run a click command and turn every outcome into (message on stderr, exit code)."""
    if command is cli:
        argv = debug_anywhere(argv)
    try:
        previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    except ValueError:  # not the main thread (an embedding application): leave it alone
        previous = None
    try:
        rv = command.main(args=list(argv), prog_name=prog_name, standalone_mode=False)
        return rv if isinstance(rv, int) else 0
    except (KeyboardInterrupt, click.exceptions.Abort):
        hint = ""
        if [a for a in argv if not a.startswith("-")][:1] in (["run"], ["sweep"], ["variance"]):
            hint = f"; resume with:\n  {resume_command(argv, prog_name)}"
        click.echo(f"interrupted{hint}", err=True)
        return 130
    except RunInterrupted as exc:
        click.echo(f"{exc}; resume with:\n  {resume_command(argv, prog_name)}", err=True)
        return 130
    except click.exceptions.NoArgsIsHelpError as exc:
        exc.show()
        return 2
    except click.ClickException as exc:  # usage errors, bad option values, unreadable files
        ctx = getattr(exc, "ctx", None)
        where = f" (see '{ctx.command_path} --help')" if ctx is not None else ""
        click.echo(f"error: {exc.format_message()}{where}", err=True)
        return 2
    except EvalHarnessError as exc:
        _traceback_if_debug()
        for line in getattr(exc, "details", ()):
            click.echo(line, err=True)
        click.echo(f"error: {exc}", err=True)
        if getattr(exc, "resumable", False):  # e.g. the policy server is gone
            click.echo(f"resume with:\n  {resume_command(argv, prog_name)}", err=True)
        return exc.exit_code
    except OSError as exc:  # the environment, not the input: a full disk, a vanished file
        _traceback_if_debug()
        where = f"{exc.filename}: " if exc.filename else ""
        click.echo(f"error: {where}{exc.strerror or exc}", err=True)
        return 2
    except Exception as exc:
        _traceback_if_debug()
        click.echo(
            f"internal error (a bug in evalharness {__version__}; please report it with the"
            f" output of --debug): {type(exc).__name__}: {exc}",
            err=True,
        )
        return INTERNAL_ERROR
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def main() -> None:
    # Output piped into `head` that closes early: die of SIGPIPE quietly (exit 141 in a shell),
    # as Unix tools do, rather than through click's handler, which exits 1 ("gate failed").
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    sys.exit(run_guarded(cli, sys.argv[1:], "evalharness"))


__all__ = ["RunFailed", "cli", "exit_codes", "main", "run_guarded"]
