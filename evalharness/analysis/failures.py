"""The failed trials of a run, grouped by message (like pytest's summary): what `run`,
`inspect`, the studies and the report page print about errors and timeouts."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from evalharness.record.reader import trial_key_string as key_string_of
from evalharness.rollout import OK, TrialRecord
from evalharness.scenarios import key_string


@dataclass(frozen=True)
class ErrorGroup:
    """Trials that failed with the same message: how many, and one of their keys."""

    message: str
    status: str
    count: int
    example: str


def error_groups(records: Iterable[TrialRecord | Mapping[str, Any]]) -> list[ErrorGroup]:
    """The distinct error/timeout messages of `records` (TrialRecords or decoded trial
    messages), most frequent first (ties: first seen)."""
    groups: dict[tuple[str, str], list[str]] = {}
    for rec in records:
        if isinstance(rec, TrialRecord):
            status, error, key = rec.status, rec.error, key_string(rec.key, rec.repeat)
        else:
            status, error, key = rec["status"], rec.get("error"), key_string_of(rec)
        if status != OK:
            groups.setdefault((status, error or status), []).append(key)
    ordered = sorted(groups.items(), key=lambda item: -len(item[1]))
    return [ErrorGroup(msg, status, len(keys), keys[0]) for (status, msg), keys in ordered]


def format_error_groups(groups: Sequence[ErrorGroup], limit: int = 10) -> list[str]:
    """A short summary (like pytest's): one line per distinct message, with a count and an
    example trial key."""
    if not groups:
        return []
    total = sum(g.count for g in groups)
    lines = [f"failed trials: {total} ({len(groups)} distinct error message(s))"]
    for g in groups[:limit]:
        lines.append(f"  {g.count:>4} x {g.status.upper()} {g.message}  (e.g. {g.example})")
    if len(groups) > limit:
        lines.append(f"  ... and {len(groups) - limit} more (see `evalharness inspect --json`)")
    return lines
