"""Exceptions that the CLI turns into a one-line message and an exit code.

Exit codes (the CLI's contract, documented in the README): 0 success, 1 gate failed (only the
gate returns it), 2 bad input or usage, 3 a run that produced no usable result (stopped by
--max-errors, every trial ended in error/timeout, or its policy server is gone), 4 a replay that
did not reproduce a recorded outcome, 130 interrupted, 70 internal error (a bug).
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable
from pathlib import Path


class EvalHarnessError(Exception):
    """Bad input or usage: the CLI prints the message on one line and exits with code 2."""

    exit_code = 2


class RunFailed(EvalHarnessError):
    """A run (or replay) without a usable result: stopped by --max-errors, every trial ended in
    error or timeout, or the policy server is gone (exit code 3 unless a subclass says
    otherwise). The run file stays valid; `details` are printed after the message (the distinct
    error messages with counts)."""

    exit_code = 3

    def __init__(self, message: str, details: Iterable[str] = ()) -> None:
        super().__init__(message)
        self.details = tuple(details)


class BadLines(EvalHarnessError):
    """Bad input found at several places of one file (exit code 2): the message says how many
    and that nothing was written; `details` are the places, one line each."""

    def __init__(self, message: str, details: Iterable[str] = ()) -> None:
        super().__init__(message)
        self.details = tuple(details)


class RunInterrupted(Exception):
    """Ctrl-C or SIGTERM: the run file was closed validly with `recorded` of `planned` trials."""

    def __init__(self, out: Path, recorded: int, planned: int) -> None:
        super().__init__(f"interrupted: {recorded} of {planned} trials recorded in {out}")
        self.out, self.recorded, self.planned = out, recorded, planned


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    """Return ' (did you mean X?)' for the closest choice, or '' when nothing is close."""
    close = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""
