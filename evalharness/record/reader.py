"""Reading run files, including truncated ones.

The reader walks the file with MCAP's non-seeking stream reader, in file order, validating chunk
CRCs. It stops at the first record it cannot trust (a truncated tail, a CRC mismatch, garbage)
and returns every trial before it: a damaged file yields fewer trials, never a wrong one.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd
from mcap.exceptions import InvalidMagic
from mcap.records import Attachment, Channel, Footer, Header, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import MCAP0_MAGIC

from evalharness import SCHEMA_VERSION
from evalharness.errors import EvalHarnessError
from evalharness.record.schema import (
    MANIFEST_ATTACHMENT,
    PROFILE,
    RUN_METADATA,
    SCENARIO_ATTACHMENT,
    SEQUENTIAL_METADATA,
    TRIAL_TOPIC,
    check_trial,
)
from evalharness.scenarios import TrialKey, key_string, manifest_digest

BASE_COLUMNS = [
    "key",
    "suite",
    "task",
    "episode",
    "trial",
    "repeat",
    "scene_seed",
    "noise_seed",
    "status",
    "success",
    "steps",
    "duration_s",
    "error",
]


@dataclass(frozen=True)
class Run:
    """A run file's content.

    info: the run metadata (policy, checkpoint, suite, seeds, versions, ...).
    trials: one row per recorded trial, columns BASE_COLUMNS + ``stage.<name>`` +
        ``metric.<name>``; ``key`` is the string "suite/task/episode/trial".
    complete: the file ended with a valid MCAP footer (the run was closed cleanly).
    problem: why reading stopped early (truncation, corruption), or None.
    """

    path: Path
    info: dict[str, Any]
    trials: pd.DataFrame
    scenario_text: str = ""
    manifest: dict[str, Any] = field(default_factory=dict)
    complete: bool = True
    problem: str | None = None
    records: tuple[dict[str, Any], ...] = ()
    log_times: tuple[int, ...] = ()
    name: str | None = None  # the label reports use (compare --label); default: the file stem
    sequential: dict[str, Any] | None = None  # a sequential run's decision (when it stopped)

    @property
    def label(self) -> str:
        return self.name or self.path.stem

    @property
    def planned(self) -> int:
        """Trials the run's scenario plans (its manifest)."""
        return int(self.info["suite"].get("n_trials", len(self.trials)))

    @property
    def missing(self) -> int:
        """Planned trials not recorded (an interrupted or stopped run, resumable)."""
        return max(0, self.planned - len(self.trials))

    def state(self) -> str:
        """How complete the file is, in words: closed cleanly or not, all trials or not."""
        recorded = f"{len(self.trials)} recorded of {self.planned} planned trials"
        if not self.complete:
            return f"INCOMPLETE FILE ({self.problem or 'no footer'}): {recorded}"
        if self.sequential is not None:
            return (
                f"closed cleanly; stopped sequentially ({self.sequential['decision']}): {recorded}"
            )
        if self.missing:
            return f"closed cleanly, but INCOMPLETE RUN: {recorded} ({self.missing} missing)"
        return f"complete: closed cleanly, {recorded}"


def _decode_metadata(metadata: dict[str, str], where: str) -> dict[str, Any]:
    text = metadata.get("json", "")
    if hashlib.sha256(text.encode()).hexdigest() != metadata.get("sha256"):
        raise EvalHarnessError(f"{where}: metadata is corrupted (digest mismatch)")
    data: dict[str, Any] = json.loads(text)
    return data


def _decode_info(metadata: dict[str, str], where: str) -> dict[str, Any]:
    text = metadata.get("json", "")
    if hashlib.sha256(text.encode()).hexdigest() != metadata.get("sha256"):
        raise EvalHarnessError(f"{where}: run metadata is corrupted (digest mismatch)")
    info: dict[str, Any] = json.loads(text)
    version = info.get("schema_version")
    if version != SCHEMA_VERSION:
        raise EvalHarnessError(
            f"{where}: unsupported run-file schema version {version!r}"
            f" (this evalharness reads version {SCHEMA_VERSION})"
        )
    return info


def read_run(path: str | Path) -> Run:
    """Read a run file (complete or truncated). Raises EvalHarnessError if it is not a run file
    of a supported schema version."""
    path = Path(path)
    where = str(path)
    try:
        fh = open(path, "rb")  # noqa: SIM115
    except OSError as exc:
        raise EvalHarnessError(f"cannot open run file {where}: {exc.strerror}") from None
    with fh:
        if fh.read(len(MCAP0_MAGIC)) != MCAP0_MAGIC:
            raise EvalHarnessError(f"{where} is not an MCAP file")
        fh.seek(0)
        return _read(fh, path, where)


def _read(fh: Any, path: Path, where: str) -> Run:
    info: dict[str, Any] | None = None
    attachments: dict[str, bytes] = {}
    trial_channels: set[int] = set()
    records: list[dict[str, Any]] = []
    log_times: list[int] = []
    seen: set[str] = set()
    complete, problem = False, None
    sequential: dict[str, Any] | None = None
    reader = StreamReader(fh, validate_crcs=True, record_size_limit=64 << 20)
    try:
        for index, record in enumerate(reader.records):
            if index == 0:
                if not isinstance(record, Header) or record.profile != PROFILE:
                    raise EvalHarnessError(
                        f"{where} is an MCAP file but not an evalharness run file (wrong profile)"
                    )
            elif index == 1 and not isinstance(record, Metadata):
                raise EvalHarnessError(f"{where}: run metadata missing")
            if isinstance(record, Metadata) and record.name == RUN_METADATA:
                info = _decode_info(record.metadata, where)
            elif isinstance(record, Metadata) and record.name == SEQUENTIAL_METADATA:
                sequential = _decode_metadata(record.metadata, where)
            elif isinstance(record, Attachment):
                attachments[record.name] = bytes(record.data)
            elif isinstance(record, Channel) and record.topic == TRIAL_TOPIC:
                trial_channels.add(record.id)
            elif isinstance(record, Message) and record.channel_id in trial_channels:
                data = json.loads(record.data)
                issue = check_trial(data)
                if issue is not None:
                    problem = f"invalid trial message ({issue}); stopped reading there"
                    break
                key = trial_key_string(data)
                if key in seen:
                    problem = f"duplicate trial {key}; stopped reading there"
                    break
                seen.add(key)
                records.append(data)
                log_times.append(record.log_time)
            elif isinstance(record, Footer):
                complete = True
    except InvalidMagic:
        raise EvalHarnessError(f"{where} is not an MCAP file") from None
    except EvalHarnessError:
        raise
    except Exception as exc:  # truncation or corruption: keep what was read before it
        problem = f"file is truncated or damaged after {len(records)} trials ({type(exc).__name__})"
    if info is None:
        raise EvalHarnessError(f"{where}: no readable run metadata (not a run file, or damaged)")
    scenario_text, manifest = _checked_attachments(attachments, info, where)
    return Run(
        path=path,
        info=info,
        trials=trials_frame(records),
        scenario_text=scenario_text,
        manifest=manifest,
        complete=complete and problem is None,
        problem=problem,
        records=tuple(records),
        log_times=tuple(log_times),
        sequential=sequential,
    )


def _checked_attachments(
    attachments: dict[str, bytes], info: dict[str, Any], where: str
) -> tuple[str, dict[str, Any]]:
    """The scenario text and manifest, verified against the digests in the run info (which is
    itself digest-checked): a damaged attachment is refused, never trusted."""
    try:
        text = attachments[SCENARIO_ATTACHMENT].decode("utf-8")
        manifest = json.loads(attachments[MANIFEST_ATTACHMENT])
        ok = (
            "sha256:" + hashlib.sha256(text.encode()).hexdigest() == info["suite"]["file_digest"]
            and manifest_digest(manifest) == info["suite"]["manifest_digest"]
        )
    except (KeyError, ValueError, TypeError):
        ok = False
    if not ok:
        raise EvalHarnessError(f"{where}: scenario or manifest attachment missing or damaged")
    return text, manifest


def trial_key_string(data: Mapping[str, Any]) -> str:
    """The key of a decoded trial message (see scenarios.key_string)."""
    k = data["key"]
    return key_string(
        TrialKey(k["suite"], k["task"], k["episode"], k["trial"]), data.get("repeat", 0)
    )


def trials_frame(records: list[dict[str, Any]]) -> pd.DataFrame:
    """Flatten decoded trial messages into a DataFrame sorted by (task, episode, trial)."""
    rows = []
    for data in records:
        row = {
            "key": trial_key_string(data),
            **data["key"],
            "repeat": data.get("repeat", 0),
            "scene_seed": data["scene_seed"],
            "noise_seed": data["noise_seed"],
            "status": data["status"],
            "success": data["success"],
            "steps": data["steps"],
            "duration_s": data["duration_s"],
            "error": data["error"],
        }
        row.update({f"stage.{k}": v for k, v in data["stages"].items()})
        row.update(
            {f"metric.{k}": (float("nan") if v is None else v) for k, v in data["metrics"].items()}
        )
        rows.append(row)
    frame = pd.DataFrame(rows, columns=None if rows else BASE_COLUMNS)
    if rows:
        frame = frame.sort_values(["task", "episode", "trial", "repeat"], kind="stable")
        frame = frame.reset_index(drop=True)
    return frame
