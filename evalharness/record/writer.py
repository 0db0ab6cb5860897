"""Writing run files (schema version 2): one CRC-checked chunk per trial, flushed after every
trial; on close, the trial table in columns and the summary."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import IO, Any

from mcap.writer import CompressionType, Writer

from evalharness import SCHEMA_VERSION, __version__
from evalharness.record.columns import Columns
from evalharness.record.schema import (
    EXECUTION_METADATA,
    LOG_STEP_NS,
    MANIFEST_ATTACHMENT,
    PROFILE,
    RUN_METADATA,
    SCENARIO_ATTACHMENT,
    SEQUENTIAL_METADATA,
    TRIAL_SCHEMA_BYTES,
    TRIAL_SCHEMA_NAME,
    TRIAL_TOPIC,
    TRIALS_ATTACHMENT,
    encode_trial,
    flatten_info,
)
from evalharness.rollout import TrialRecord


def encode_info(info: dict[str, Any]) -> dict[str, str]:
    """A metadata record's map: the JSON text and its digest (authoritative), and the same
    fields flattened for viewers (`schema.flatten_info`)."""
    text = json.dumps(info, sort_keys=True)
    flat = {k: v for k, v in flatten_info(info).items() if k not in ("json", "sha256")}
    return {**flat, "json": text, "sha256": hashlib.sha256(text.encode()).hexdigest()}


def plan_positions(manifest: dict[str, Any]) -> dict[str, int]:
    """Each task's first position in the run's plan (tasks, then episodes, then trials)."""
    positions, at = {}, 0
    for task in manifest.get("tasks", []):
        positions[task["name"]] = at
        at += task["episodes"] * task["trials"]
    positions[""] = at  # the plan's length
    return positions


class RunWriter:
    """Write a run file. Use as a context manager; `close()` writes the MCAP summary.

    Every `write()` puts the trial in its own chunk and flushes the file, so a run killed at any
    moment keeps every trial written before (the reader recovers them in file order).
    """

    def __init__(
        self,
        path: str | Path,
        info: dict[str, Any],
        scenario_text: str,
        manifest: dict[str, Any],
        *,
        schema_version: int = SCHEMA_VERSION,  # another only to test readers' refusal
        chunk_size: int = 0,  # 0: a chunk per message (run files); replay files chunk by size
    ) -> None:
        self.path = Path(path)
        self._fh: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._writer = Writer(
            self._fh,
            chunk_size=chunk_size,
            compression=CompressionType.NONE,
            enable_data_crcs=True,
        )
        self._writer.start(profile=PROFILE, library=f"evalharness {__version__}")
        info = {**info, "schema_version": schema_version}  # what this writer writes
        self._writer.add_metadata(RUN_METADATA, encode_info(info))
        for name, media, data in (
            (SCENARIO_ATTACHMENT, "application/toml", scenario_text.encode()),
            (
                MANIFEST_ATTACHMENT,
                "application/json",
                json.dumps(manifest, sort_keys=True).encode(),
            ),
        ):
            self._writer.add_attachment(
                create_time=0, log_time=0, name=name, media_type=media, data=data
            )
        schema_id = self._writer.register_schema(
            TRIAL_SCHEMA_NAME, "jsonschema", TRIAL_SCHEMA_BYTES
        )
        self._channel = self._writer.register_channel(TRIAL_TOPIC, "json", schema_id)
        self._count = 0
        self._closed = False
        self._columns = Columns()
        self._positions = plan_positions(manifest)
        self._manifest_tasks = manifest.get("tasks", [])
        self._fh.flush()

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """A further metadata record (e.g. a sequential run's decision), digested like the run
        info, flushed at once."""
        self._writer.add_metadata(name, encode_info(data))
        self._fh.flush()

    def write(self, record: TrialRecord, log_time: int | None = None) -> None:
        self.write_decoded(record.to_json(), log_time)

    def write_decoded(self, data: dict[str, Any], log_time: int | None = None) -> None:
        """Write a decoded trial (`TrialRecord.to_json()` or a reader's record, e.g. a recovered
        one carried over on resume) as a version-2 message, and flush. `log_time` defaults to
        the trial's place in the plan (`log_time()`); replay files put it on their timeline."""
        # not sort_keys: stage flags keep the order of the protocol (approach, grasp, ...)
        payload = json.dumps(encode_trial(data)).encode()
        if log_time is None:
            log_time = self.log_time(data)
        self._writer.add_message(
            self._channel,
            log_time=log_time,
            data=payload,
            publish_time=log_time,
            sequence=self._count,
        )
        self._columns.add(data)
        self._count += 1
        self._fh.flush()

    def register_schema(self, name: str, schema: dict[str, Any]) -> int:
        """A further JSON-schema channel schema (replay files' per-step channels)."""
        return int(self._writer.register_schema(name, "jsonschema", json.dumps(schema).encode()))

    def register_channel(self, topic: str, schema_id: int) -> int:
        return int(self._writer.register_channel(topic, "json", schema_id))

    def add_message(self, channel_id: int, log_time: int, data: bytes) -> None:
        """A message on a further channel (not flushed: the next trial record flushes)."""
        self._writer.add_message(channel_id, log_time=log_time, data=data, publish_time=log_time)

    def log_time(self, data: dict[str, Any]) -> int:
        """The trial's position in the plan times LOG_STEP_NS: a readable, deterministic timeline
        (a repeat > 0 is placed after the plan; unknown tasks after everything)."""
        key = data["key"]
        per_episode = next(
            (t["trials"] for t in self._manifest_tasks if t["name"] == key["task"]), 1
        )
        start = self._positions.get(key["task"], self._positions[""])
        index = start + key["episode"] * per_episode + key["trial"]
        return (data.get("repeat", 0) * self._positions[""] + index) * LOG_STEP_NS

    def sync(self) -> None:
        """Flush and fsync: what is written so far survives a power loss, not just a kill."""
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def move_to(self, path: str | Path) -> None:
        """Atomically rename the file being written (it stays open; writing continues)."""
        self.sync()
        os.replace(self.path, path)
        self.path = Path(path)

    @property
    def count(self) -> int:
        return self._count

    def close(self) -> None:
        """Write the trial table and the summary, and close the file."""
        if not self._closed:
            self._closed = True
            table = self._columns.to_npz()
            if table is not None:
                self._writer.add_attachment(
                    create_time=0,
                    log_time=0,
                    name=TRIALS_ATTACHMENT,
                    media_type="application/x-npz",
                    data=table,
                )
            self._writer.finish()
            self._fh.close()

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def copy_run(run: Any, path: str | Path, info: dict[str, Any] | None = None) -> RunWriter:
    """Start a new run file holding every recovered trial of `run` (a reader.Run), with
    `info` (default: the run's own) as metadata. Returns the open writer."""
    writer = RunWriter(path, info or run.info, run.scenario_text, run.manifest)
    for data in run.records:
        writer.write_decoded(data)
    if getattr(run, "sequential", None):
        writer.add_metadata(SEQUENTIAL_METADATA, run.sequential)
    for execution in getattr(run, "execution", ()):
        writer.add_metadata(EXECUTION_METADATA, execution)
    return writer
