"""Reading run files, including truncated and damaged ones.

A file closed cleanly is read through its summary: the chunk index locates every trial's chunk,
so a damaged chunk costs that trial only, and the summary's message count and the contiguous
``sequence`` numbers say how many trials are unreadable. A file without a valid footer (killed
mid-run, truncated) is walked record by record in file order; a damaged chunk is skipped when
the records after it can still be found. Every CRC is checked: chunks, attachments, the
summary and (version 2) the data section. A damaged file yields fewer trials, never a wrong one,
and says how many it lost (`Run.damaged`).

Reading only the trial table (``records=False``, what `compare` and `gate` need) of a closed
version-2 file uses its columnar ``trials.npz`` attachment once the data section CRC has
verified every byte of the file's data: two files of 10^6 trials are compared in seconds.
"""

from __future__ import annotations

import hashlib
import json
import mmap
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import pandas as pd

from evalharness.errors import EvalHarnessError
from evalharness.record import mcapio
from evalharness.record.columns import BASE_COLUMNS, Columns, frame_from_npz
from evalharness.record.mcapio import Damaged
from evalharness.record.schema import (
    EXECUTION_METADATA,
    MANIFEST_ATTACHMENT,
    PROFILE,
    READABLE_VERSIONS,
    RUN_METADATA,
    SCENARIO_ATTACHMENT,
    SEQUENTIAL_METADATA,
    TRIAL_TOPIC,
    TRIALS_ATTACHMENT,
    check_trial,
    decode_trial,
)
from evalharness.scenarios import TrialKey, key_string, manifest_digest

__all__ = ["BASE_COLUMNS", "Run", "read_run", "read_runs", "trial_key_string", "trials_frame"]


@dataclass(frozen=True)
class Run:
    """A run file's content.

    info: the run metadata (policy, checkpoint, suite, seeds, versions, ...).
    trials: one row per recorded trial, columns BASE_COLUMNS + ``stage.<name>`` +
        ``metric.<name>``; ``key`` is the string "suite/task/episode/trial".
    complete: the file was closed cleanly (valid footer and summary) and nothing in it is
        damaged.
    problem: what is wrong with the file (truncation, corruption), or None.
    damaged: trials the file holds but that cannot be read (a damaged chunk, a gap in the
        ``sequence`` numbers, fewer trials than the summary counts). `missing` counts every
        planned trial not read: never written (an interrupted run) or damaged.
    records: the decoded trials in file order (empty when read with ``records=False``).
    """

    path: Path
    info: dict[str, Any]
    trials: pd.DataFrame
    scenario_text: str = ""
    manifest: dict[str, Any] = field(default_factory=dict)
    complete: bool = True
    problem: str | None = None
    records: tuple[dict[str, Any], ...] = ()
    damaged: int = 0
    name: str | None = None  # the label reports use (compare --label); default: the file stem
    sequential: dict[str, Any] | None = None  # a sequential run's decision (when it stopped)
    execution: tuple[dict[str, Any], ...] = ()  # per session on a cluster: workers lost, re-runs

    @property
    def label(self) -> str:
        return self.name or self.path.stem

    @property
    def planned(self) -> int:
        """Trials the run's scenario plans (its manifest); for a replay file, the trials chosen
        to replay."""
        if "replay" in self.info:
            return int(self.info["replay"]["trials"])
        return int(self.info["suite"].get("n_trials", len(self.trials)))

    @property
    def missing(self) -> int:
        """Planned trials not read: not recorded (an interrupted or stopped run) or damaged;
        --resume runs them."""
        return max(0, self.planned - len(self.trials))

    def state(self) -> str:
        """How complete the file is, in words: closed cleanly or not, all trials or not."""
        recorded = f"{len(self.trials)} recorded of {self.planned} planned trials"
        if self.damaged:
            return f"DAMAGED: {self.damaged} trials unreadable ({self.problem}): {recorded}"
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
    if version not in READABLE_VERSIONS:
        raise EvalHarnessError(
            f"{where}: unsupported run-file schema version {version!r}"
            f" (this evalharness reads versions {', '.join(map(str, READABLE_VERSIONS))})"
        )
    return info


def read_run(path: str | Path, *, records: bool = True) -> Run:
    """Read a run file (complete, truncated or damaged). Raises EvalHarnessError if it is not a
    run file of a supported schema version.

    records=False skips decoding `Run.records` (only `Run.trials` is needed, e.g. to compare):
    a closed version-2 file is then read from its columnar trial table."""
    path = Path(path)
    where = str(path)
    try:
        fh = open(path, "rb")  # noqa: SIM115
    except OSError as exc:
        raise EvalHarnessError(f"cannot open run file {where}: {exc.strerror}") from None
    with fh:
        size = os.fstat(fh.fileno()).st_size
        if fh.read(len(mcapio.MAGIC)) != mcapio.MAGIC:
            raise EvalHarnessError(f"{where} is not an MCAP file")
        return _Reading(fh, size, path, where).run(records)


def read_runs(
    paths: list[Path], *, records: bool = False, meanwhile: Callable[[], object] | None = None
) -> list[Run]:
    """`read_run` of several files, two at a time in threads (file reads, CRCs and numpy
    release the GIL), calling `meanwhile` (e.g. importing the statistics) while they are read:
    what `compare` and `gate` use. Errors are raised in the order given."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=2) as pool:
        futures = [pool.submit(read_run, p, records=records) for p in paths]
        if meanwhile is not None:
            meanwhile()
        return [f.result() for f in futures]


class _Reading:
    """The state of reading one file."""

    def __init__(self, fh: IO[bytes], size: int, path: Path, where: str) -> None:
        self.fh, self.size, self.path, self.where = fh, size, path, where
        self.info: dict[str, Any] | None = None
        self.sequential: dict[str, Any] | None = None
        self.execution: list[dict[str, Any]] = []
        self.attachments: dict[str, bytes] = {}
        self.trial_channels: set[int] = set()
        self.records: list[dict[str, Any]] = []
        self.columns = Columns()
        self.sequences: list[int] = []
        self.seen: set[str] = set()
        self.problems: list[str] = []
        self.lost = 0  # trials known lost in damaged chunks
        self.version = 1

    def run(self, want_records: bool) -> Run:
        footer = mcapio.read_footer(self.fh, self.size)
        summary = None
        if footer is not None:
            try:
                summary = mcapio.read_summary(self.fh, footer)
            except Damaged as exc:
                self.problems.append(f"summary unreadable ({exc}); read in file order")
        with mmap.mmap(self.fh.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            self._header(buf)
            if footer is not None and summary is not None and summary.chunks is not None:
                closed = True
                frame = self._indexed(buf, footer, summary, want_records)
            else:
                closed = footer is not None and summary is not None
                frame = None
                self._stream(buf)
        if self.info is None:
            raise EvalHarnessError(
                f"{self.where}: no readable run metadata (not a run file, or damaged)"
            )
        scenario_text, manifest = _checked_attachments(self.attachments, self.info, self.where)
        gaps = max(self.sequences) + 1 - len(set(self.sequences)) if self.sequences else 0
        if frame is not None:
            damaged = 0
        elif self._expected is not None:  # the summary counts the trial messages written
            damaged = max(self._expected - len(self.sequences), gaps)
        else:
            damaged = max(self.lost, gaps)
        if frame is None:
            frame = self.columns.frame()
        if damaged and not any("unreadable" in p for p in self.problems):
            self.problems.append(f"{damaged} trials unreadable")
        counts: dict[str, int] = {}
        for p in self.problems:
            counts[p] = counts.get(p, 0) + 1
        problem = "; ".join(p if n == 1 else f"{p} (x{n})" for p, n in counts.items()) or None
        return Run(
            path=self.path,
            info=self.info,
            trials=frame,
            scenario_text=scenario_text,
            manifest=manifest,
            complete=closed and problem is None and not damaged,
            problem=problem,
            records=tuple(self.records) if want_records else (),
            damaged=damaged,
            sequential=self.sequential,
            execution=tuple(self.execution),
        )

    _expected: int | None = None

    # -- the pieces of a file ------------------------------------------------------------------

    def _header(self, buf: Any) -> None:
        try:
            body, end = mcapio.record_at(buf, len(mcapio.MAGIC), mcapio.OP_HEADER, self.size)
            profile = mcapio.parse_header(buf, body, end)
        except Damaged:
            raise EvalHarnessError(f"{self.where}: damaged MCAP header") from None
        if profile != PROFILE:
            raise EvalHarnessError(
                f"{self.where} is an MCAP file but not an evalharness run file (wrong profile)"
            )
        self.header_end = end

    def _metadata(self, buf: Any, start: int, end: int) -> None:
        name, values = mcapio.parse_metadata(buf, start, end)
        if name == RUN_METADATA:
            self.info = _decode_info(values, self.where)
            self.version = int(self.info["schema_version"])
        elif name == SEQUENTIAL_METADATA:
            self.sequential = _decode_metadata(values, self.where)
        elif name == EXECUTION_METADATA:
            self.execution.append(_decode_metadata(values, self.where))

    def _attachment(self, buf: Any, start: int, end: int) -> None:
        try:
            name, data = mcapio.parse_attachment(buf, start, end)
        except Damaged as exc:
            self.problems.append(str(exc))
            return
        self.attachments[name] = data

    def _message(self, message: mcapio.Message) -> bool:
        """Decode and keep one trial message; False if it is invalid (counted as damaged)."""
        if message.channel_id not in self.trial_channels:
            return True
        try:
            data = decode_trial(json.loads(message.data), self.version)
        except ValueError as exc:
            self.problems.append(f"invalid trial message ({exc})")
            return False
        issue = check_trial(data)
        if issue is not None:
            self.problems.append(f"invalid trial message ({issue})")
            return False
        key = trial_key_string(data)
        if key in self.seen:
            self.problems.append(f"duplicate trial {key} (the copy is ignored)")
            self.sequences.append(message.sequence)  # read, not lost
            return True
        self.seen.add(key)
        self.records.append(data)
        self.columns.add(data)
        self.sequences.append(message.sequence)
        return True

    def _chunk(self, buf: Any, start: int, end: int, check_crc: bool = True) -> int:
        """Read the trials of one chunk body; returns the messages it held that were invalid."""
        data, first, last = mcapio.chunk_records(buf, start, end, check_crc)
        inner = list(mcapio.records(data, first, last))  # all or nothing: Damaged propagates
        bad = 0
        for _, opcode, body, body_end in inner:
            if opcode == mcapio.OP_CHANNEL:
                channel_id, topic = mcapio.parse_channel(data, body, body_end)
                if topic == TRIAL_TOPIC:
                    self.trial_channels.add(channel_id)
            elif opcode == mcapio.OP_MESSAGE:
                bad += not self._message(mcapio.parse_message(data, body, body_end))
        return bad

    # -- a closed file: through the summary ----------------------------------------------------

    def _indexed(
        self, buf: Any, footer: mcapio.Footer, summary: mcapio.Summary, want_records: bool
    ) -> pd.DataFrame | None:
        self.trial_channels = {i for i, topic in summary.channels.items() if topic == TRIAL_TOPIC}
        self._expected = sum(summary.message_counts.get(i, 0) for i in self.trial_channels)
        limit = footer.summary_start
        for offset, length, name in summary.metadata:
            try:
                body, end = mcapio.record_at(buf, offset, mcapio.OP_METADATA, limit)
                if offset + length > limit:
                    raise Damaged("metadata runs past the data section")
                self._metadata(buf, body, end)
            except Damaged as exc:
                if name == RUN_METADATA:
                    raise EvalHarnessError(f"{self.where}: run metadata damaged ({exc})") from None
                self.problems.append(f"metadata {name!r} damaged ({exc})")
        for offset, _, name in summary.attachments:
            try:
                body, end = mcapio.record_at(buf, offset, mcapio.OP_ATTACHMENT, limit)
            except Damaged as exc:
                self.problems.append(f"attachment {name!r} damaged ({exc})")
                continue
            self._attachment(buf, body, end)
        data_ok = mcapio.data_section_crc_ok(self.fh, footer)
        if data_ok is False:
            self.problems.append("data section CRC mismatch")
        table = self.attachments.get(TRIALS_ATTACHMENT)
        if not want_records and data_ok and table is not None:
            try:
                frame, n = frame_from_npz(table)
            except ValueError as exc:
                self.problems.append(str(exc))
            else:
                if n == self._expected:
                    return frame
                self.problems.append("trial table disagrees with the summary's message count")
        chunks: list[tuple[int, ...]] = []
        if summary.chunks is not None:
            chunks = sorted(map(tuple, summary.chunks.tolist()))
        for offset, length, index_offset, _ in chunks:
            try:
                body, end = mcapio.record_at(buf, offset, mcapio.OP_CHUNK, limit)
                if end != offset + length:
                    raise Damaged("chunk length differs from its index")
                self.lost += self._chunk(buf, body, end, check_crc=not data_ok)
            except Damaged as exc:
                self.problems.append(f"chunk at offset {offset} unreadable ({exc})")
                self.lost += self._count_lost(buf, index_offset, limit)
        return None

    def _count_lost(self, buf: Any, offset: int, limit: int) -> int:
        """Trial messages of a damaged chunk, from its message index (0 for another channel's
        chunk; 1 if the index is gone too: a run file's trial chunk holds one trial)."""
        try:
            body, end = mcapio.record_at(buf, offset, mcapio.OP_MESSAGE_INDEX, limit)
            channel, count = mcapio.message_index_count(buf, body, end)
        except (Damaged, OverflowError):
            return 1
        return count if channel in self.trial_channels else 0

    # -- a file without a valid summary: in file order -----------------------------------------

    def _stream(self, buf: Any) -> None:
        pos = self.header_end
        size = self.size
        damaged_chunk = False  # the last chunk was unreadable: its message index tells the loss
        while pos < size:
            if pos + len(mcapio.MAGIC) == size and buf[pos:size] == mcapio.MAGIC:
                return
            try:
                body, end = mcapio.record_at(buf, pos, None, size)
            except Damaged:
                found = self._resync(buf, pos + 1)
                if found is None:
                    self.problems.append(
                        f"file is truncated or damaged after {len(self.records)} trials"
                    )
                    return
                self.problems.append(f"damaged record at offset {pos}; skipped to {found}")
                self.lost += 1 if not damaged_chunk else 0
                damaged_chunk, pos = False, found
                continue
            opcode = buf[pos]
            try:
                if opcode == mcapio.OP_CHUNK:
                    damaged_chunk = False
                    self.lost += self._chunk(buf, body, end)
                elif opcode == mcapio.OP_MESSAGE_INDEX and damaged_chunk:
                    channel, count = mcapio.message_index_count(buf, body, end)
                    if channel not in self.trial_channels:
                        count = 0
                    self.lost += count - 1  # 1 was counted when the chunk failed
                    damaged_chunk = False
                elif opcode == mcapio.OP_MESSAGE:
                    if not self._message(mcapio.parse_message(buf, body, end)):
                        self.lost += 1
                elif opcode == mcapio.OP_CHANNEL:
                    channel_id, topic = mcapio.parse_channel(buf, body, end)
                    if topic == TRIAL_TOPIC:
                        self.trial_channels.add(channel_id)
                elif opcode == mcapio.OP_METADATA:
                    self._metadata(buf, body, end)
                elif opcode == mcapio.OP_ATTACHMENT:
                    self._attachment(buf, body, end)
                elif opcode == mcapio.OP_DATA_END:
                    return  # the summary that follows was unreadable
                elif opcode not in mcapio.KNOWN_OPCODES:
                    self.problems.append(f"unknown record (opcode 0x{opcode:02x}) at offset {pos}")
            except Damaged as exc:
                if opcode == mcapio.OP_CHUNK:  # skip it; its message index tells the loss
                    self.problems.append(f"chunk at offset {pos} unreadable ({exc})")
                    self.lost += 1
                    damaged_chunk = True
                else:
                    self.problems.append(f"record at offset {pos} unreadable ({exc})")
            pos = end

    def _resync(self, buf: Any, start: int) -> int | None:
        """The offset of the next intact chunk after a damaged length field (a chunk whose
        length, layout and CRC all check), or None."""
        pos = start
        while True:
            pos = buf.find(bytes([mcapio.OP_CHUNK]), pos, self.size)
            if pos < 0:
                return None
            try:
                body, end = mcapio.record_at(buf, pos, None, self.size)
                if body + 28 > end or not int.from_bytes(buf[body + 24 : body + 28], "little"):
                    raise Damaged("no CRC to trust")  # a chunk found by search must check
                mcapio.chunk_records(buf, body, end)
            except (Damaged, OverflowError, ValueError):
                pos += 1
                continue
            return pos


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
    """Flatten decoded trials into a DataFrame sorted by (task, episode, trial, repeat)."""
    columns = Columns()
    for data in records:
        columns.add(data)
    return columns.frame()
