"""Writing run files: one CRC-checked chunk per trial, flushed after every trial."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import IO, Any

from mcap.writer import CompressionType, Writer

from evalharness import __version__
from evalharness.record.schema import (
    MANIFEST_ATTACHMENT,
    PROFILE,
    RUN_METADATA,
    SCENARIO_ATTACHMENT,
    SEQUENTIAL_METADATA,
    TRIAL_SCHEMA_BYTES,
    TRIAL_SCHEMA_NAME,
    TRIAL_TOPIC,
)
from evalharness.rollout import TrialRecord


def encode_info(info: dict[str, Any]) -> dict[str, str]:
    text = json.dumps(info, sort_keys=True)
    return {"json": text, "sha256": hashlib.sha256(text.encode()).hexdigest()}


class RunWriter:
    """Write a run file. Use as a context manager; `close()` writes the MCAP summary.

    Every `write()` puts the trial in its own chunk and flushes the file, so a run killed at any
    moment keeps every trial written before (the reader recovers them in file order).
    """

    def __init__(
        self, path: str | Path, info: dict[str, Any], scenario_text: str, manifest: dict[str, Any]
    ) -> None:
        self.path = Path(path)
        self._fh: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._writer = Writer(self._fh, chunk_size=0, compression=CompressionType.NONE)
        self._writer.start(profile=PROFILE, library=f"evalharness {__version__}")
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
        self._fh.flush()

    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """A further metadata record (e.g. a sequential run's decision), digested like the run
        info, flushed at once."""
        self._writer.add_metadata(name, encode_info(data))
        self._fh.flush()

    def write(self, record: TrialRecord, log_time: int) -> None:
        self.write_raw(record.to_json(), log_time)

    def write_raw(self, message: dict[str, Any], log_time: int) -> None:
        """Write a decoded trial message as is (used to carry recovered trials over)."""
        # not sort_keys: stage flags keep the order of the protocol (approach, grasp, ...)
        data = json.dumps(message).encode()
        self._writer.add_message(
            self._channel, log_time=log_time, data=data, publish_time=log_time, sequence=self._count
        )
        self._count += 1
        self._fh.flush()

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
        if not self._closed:
            self._closed = True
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
    for message, log_time in zip(run.records, run.log_times, strict=True):
        writer.write_raw(message, log_time)
    if getattr(run, "sequential", None):
        writer.add_metadata(SEQUENTIAL_METADATA, run.sequential)
    return writer
