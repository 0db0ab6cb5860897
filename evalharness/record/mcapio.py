"""Low-level MCAP reading with every integrity check (https://mcap.dev/spec).

The python `mcap` package reads records well but skips attachment CRCs and the data section CRC,
stops at the first damaged chunk and parses a summary of a million chunk indexes record by
record. Run files need more: recover every intact chunk around a damaged one, say exactly what
was lost, and read the large files of a study fast. This module parses the records our files
use, from an in-memory view (`bytes` or `mmap`), and raises `Damaged` on anything it cannot
trust; `reader` decides what that means for a run.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import IO, Any

import numpy as np

MAGIC = b"\x89MCAP0\r\n"
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = (
    0x01,
    0x02,
    0x03,
    0x04,
    0x05,
    0x06,
)
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_ATTACHMENT, OP_ATTACHMENT_INDEX = 0x07, 0x08, 0x09, 0x0A
OP_STATISTICS, OP_METADATA, OP_METADATA_INDEX, OP_SUMMARY_OFFSET, OP_DATA_END = (
    0x0B,
    0x0C,
    0x0D,
    0x0E,
    0x0F,
)
KNOWN_OPCODES = frozenset(range(0x01, 0x10))
FOOTER_SIZE = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, crc
DATA_END_SIZE = 1 + 8 + 4
CRC_BLOCK = 16 << 20


class Damaged(Exception):
    """A record that cannot be trusted (bad length, CRC mismatch, wrong opcode)."""


class _Cursor:
    """Little-endian field reader over a slice of a buffer."""

    __slots__ = ("buf", "end", "pos")

    def __init__(self, buf: Any, pos: int, end: int) -> None:
        self.buf, self.pos, self.end = buf, pos, end

    def take(self, n: int) -> int:
        start = self.pos
        self.pos += n
        if self.pos > self.end:
            raise Damaged("record field runs past the end of its record")
        return start

    def u16(self) -> int:
        return int(struct.unpack_from("<H", self.buf, self.take(2))[0])

    def u32(self) -> int:
        return int(struct.unpack_from("<I", self.buf, self.take(4))[0])

    def u64(self) -> int:
        return int(struct.unpack_from("<Q", self.buf, self.take(8))[0])

    def raw(self, n: int) -> bytes:
        start = self.take(n)
        return bytes(self.buf[start : start + n])

    def string(self) -> str:
        try:
            return self.raw(self.u32()).decode("utf-8")
        except UnicodeDecodeError:
            raise Damaged("invalid UTF-8 in a string field") from None

    def string_map(self) -> dict[str, str]:
        end = self.u32() + self.pos
        if end > self.end:
            raise Damaged("map runs past the end of its record")
        out = {}
        while self.pos < end:
            key = self.string()
            out[key] = self.string()
        return out


def records(buf: Any, start: int, end: int) -> Iterator[tuple[int, int, int, int]]:
    """(offset, opcode, body start, body end) of each record in buf[start:end]. Raises Damaged
    where a record's length runs past `end` (a truncated or damaged file)."""
    pos = start
    while pos < end:
        if pos + 9 > end:
            raise Damaged(f"truncated record header at offset {pos}")
        opcode, length = struct.unpack_from("<BQ", buf, pos)
        body = pos + 9
        if body + length > end:
            raise Damaged(f"record at offset {pos} runs past the end")
        yield pos, opcode, body, body + length
        pos = body + length


def record_at(buf: Any, offset: int, opcode: int | None, limit: int) -> tuple[int, int]:
    """(body start, body end) of the record of `opcode` (None: any) at `offset`; Damaged
    otherwise."""
    if offset + 9 > limit:
        raise Damaged(f"no record at offset {offset}")
    op, length = struct.unpack_from("<BQ", buf, offset)
    if opcode is not None and op != opcode:
        raise Damaged(f"expected opcode 0x{opcode:02x} at offset {offset}, found 0x{op:02x}")
    if offset + 9 + length > limit:
        raise Damaged(f"record at offset {offset} runs past the end")
    return offset + 9, offset + 9 + length


@dataclass(frozen=True)
class Message:
    channel_id: int
    sequence: int
    log_time: int
    data: bytes


def parse_header(buf: Any, start: int, end: int) -> str:
    """The profile of a Header record body."""
    return _Cursor(buf, start, end).string()


def parse_channel(buf: Any, start: int, end: int) -> tuple[int, str]:
    """(id, topic) of a Channel record body."""
    c = _Cursor(buf, start, end)
    channel_id = c.u16()
    c.u16()  # schema id
    return channel_id, c.string()


def parse_message(buf: Any, start: int, end: int) -> Message:
    c = _Cursor(buf, start, end)
    channel_id, sequence, log_time = c.u16(), c.u32(), c.u64()
    c.u64()  # publish time
    return Message(channel_id, sequence, log_time, bytes(buf[c.pos : end]))


def parse_metadata(buf: Any, start: int, end: int) -> tuple[str, dict[str, str]]:
    c = _Cursor(buf, start, end)
    return c.string(), c.string_map()


def parse_attachment(buf: Any, start: int, end: int) -> tuple[str, bytes]:
    """(name, data) of an Attachment record body, its CRC verified (0 means none)."""
    c = _Cursor(buf, start, end)
    c.u64(), c.u64()  # log time, create time
    name = c.string()
    c.string()  # media type
    size = c.u64()
    data_start = c.take(size)
    crc_at = c.take(4)
    expected = struct.unpack_from("<I", buf, crc_at)[0]
    if expected and zlib.crc32(memoryview(buf)[start:crc_at]) != expected:
        raise Damaged(f"attachment {name!r}: CRC mismatch")
    return name, bytes(buf[data_start : data_start + size])


def chunk_records(buf: Any, start: int, end: int, check_crc: bool = True) -> tuple[Any, int, int]:
    """(buffer, records start, records end) of a Chunk record body, CRC verified; the buffer is
    `buf` itself, or the decompressed records of a compressed chunk (zstd, lz4: e.g. after
    `mcap compress`; evalharness writes uncompressed chunks)."""
    c = _Cursor(buf, start, end)
    c.u64(), c.u64()  # message start / end time
    size = c.u64()  # uncompressed size
    crc = c.u32()
    compression = c.string()
    length = c.u64()
    first = c.take(length)
    data: Any = buf
    if compression:
        data = _decompress(compression, bytes(buf[first : first + length]), size)
        first, length = 0, len(data)
    if length != size:
        raise Damaged("chunk size mismatch")
    if check_crc and crc and zlib.crc32(memoryview(data)[first : first + length]) != crc:
        raise Damaged("chunk CRC mismatch")
    return data, first, first + length


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    try:
        if compression == "zstd":
            import zstandard

            return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
        if compression == "lz4":
            import lz4.frame

            return bytes(lz4.frame.decompress(data))
    except Exception as exc:
        raise Damaged(f"{compression} chunk does not decompress ({type(exc).__name__})") from None
    raise Damaged(f"unknown chunk compression {compression!r}")


def message_index_count(buf: Any, start: int, end: int) -> tuple[int, int]:
    """(channel id, entries) of a MessageIndex record body: one entry per message of that
    channel in the chunk."""
    c = _Cursor(buf, start, end)
    channel = c.u16()
    size = c.u32()
    if c.pos + size > end or size % 16:
        raise Damaged("bad message index")
    return channel, size // 16


@dataclass(frozen=True)
class Footer:
    summary_start: int
    summary_offset_start: int
    summary_crc: int
    offset: int


def read_footer(fh: IO[bytes], size: int) -> Footer | None:
    """The footer of a file closed cleanly, or None (truncated, or still being written)."""
    if size < len(MAGIC) * 2 + FOOTER_SIZE:
        return None
    offset = size - len(MAGIC) - FOOTER_SIZE
    fh.seek(offset)
    tail = fh.read(FOOTER_SIZE + len(MAGIC))
    if tail[FOOTER_SIZE:] != MAGIC:
        return None
    opcode, length, start, offset_start, crc = struct.unpack("<BQQQI", tail[:FOOTER_SIZE])
    if opcode != OP_FOOTER or length != FOOTER_SIZE - 9 or not (0 < start <= offset):
        return None
    return Footer(start, offset_start, crc, offset)


# A chunk index of a chunk that holds one channel, uncompressed: every chunk of a run file.
CHUNK_INDEX_DTYPE = np.dtype(
    [
        ("opcode", "u1"),
        ("length", "<u8"),
        ("start_time", "<u8"),
        ("end_time", "<u8"),
        ("offset", "<u8"),
        ("chunk_length", "<u8"),
        ("index_map_length", "<u4"),
        ("index_channel", "<u2"),
        ("index_offset", "<u8"),
        ("index_length", "<u8"),
        ("compression_length", "<u4"),
        ("compressed_size", "<u8"),
        ("uncompressed_size", "<u8"),
    ]
)


@dataclass
class Summary:
    """What a run reader needs from the summary section."""

    channels: dict[int, str] = field(default_factory=dict)
    message_counts: dict[int, int] = field(default_factory=dict)
    chunk_count: int = 0
    attachments: list[tuple[int, int, str]] = field(default_factory=list)  # offset, length, name
    metadata: list[tuple[int, int, str]] = field(default_factory=list)
    chunks: np.ndarray | None = None  # (offset, length, index offset, index length) per chunk


def read_summary(fh: IO[bytes], footer: Footer) -> Summary:
    """Parse the summary section, its CRC verified. Raises Damaged."""
    fh.seek(footer.summary_start)
    buf = fh.read(footer.offset - footer.summary_start + 1 + 8 + 8 + 8)
    if footer.summary_crc and zlib.crc32(buf) != footer.summary_crc:
        raise Damaged("summary CRC mismatch")
    end = footer.offset - footer.summary_start
    summary = Summary()
    chunk_parts: list[np.ndarray] = []
    pos = 0
    while pos < end:
        offset = pos
        if offset + 9 > end:
            raise Damaged("truncated summary record")
        opcode, length = struct.unpack_from("<BQ", buf, offset)
        body, body_end = offset + 9, offset + 9 + length
        if body_end > end:
            raise Damaged("summary record runs past the end")
        pos = body_end
        if opcode == OP_CHUNK_INDEX:  # a group of them, parsed in one go
            group, pos = _chunk_index_group(buf, offset, end)
            chunk_parts.append(group)
            continue
        c = _Cursor(buf, body, body_end)
        if opcode == OP_CHANNEL:
            channel_id, topic = parse_channel(buf, body, body_end)
            summary.channels[channel_id] = topic
        elif opcode == OP_STATISTICS:
            c.u64()  # message count
            c.u16()  # schema count
            c.u32()  # channel count
            c.u32(), c.u32()  # attachment / metadata count
            summary.chunk_count = c.u32()
            c.u64(), c.u64()  # message start / end time
            counts_end = c.u32() + c.pos
            while c.pos < counts_end:
                channel_id = c.u16()
                summary.message_counts[channel_id] = c.u64()
        elif opcode == OP_ATTACHMENT_INDEX:
            offset_, length = c.u64(), c.u64()
            c.u64(), c.u64(), c.u64()  # log time, create time, data size
            summary.attachments.append((offset_, length, c.string()))
        elif opcode == OP_METADATA_INDEX:
            offset_, length = c.u64(), c.u64()
            summary.metadata.append((offset_, length, c.string()))
    if chunk_parts:
        summary.chunks = np.concatenate(chunk_parts)
    return summary


def _chunk_index_group(buf: Any, start: int, end: int) -> tuple[np.ndarray, int]:
    """The consecutive ChunkIndex records from `start`, as an array of (offset, length, index
    offset, index length), and the position after them. Fixed-layout records (one channel,
    no compression: what our writer makes) are decoded with numpy in one go."""
    width = CHUNK_INDEX_DTYPE.itemsize
    count = 0
    rows = np.zeros(0, CHUNK_INDEX_DTYPE)
    # fast path: how many fixed-width chunk index records follow
    n_max = (end - start) // width
    if n_max:
        rows = np.frombuffer(buf, dtype=CHUNK_INDEX_DTYPE, count=n_max, offset=start)
        good = (
            (rows["opcode"] == OP_CHUNK_INDEX)
            & (rows["length"] == width - 9)
            & (rows["index_map_length"] == 10)
            & (rows["compression_length"] == 0)
        )
        bad = np.flatnonzero(~good)
        count = int(bad[0]) if len(bad) else n_max
    out = [
        np.stack(
            [
                rows["offset"][:count],
                rows["chunk_length"][:count],
                rows["index_offset"][:count],
                rows["index_length"][:count],
            ],
            axis=1,
        ).astype(np.int64)
        if count
        else np.zeros((0, 4), np.int64)
    ]
    pos = start + count * width
    extra = []  # any other chunk index records (other layouts), parsed one by one
    for offset, opcode, body, body_end in records(buf, pos, end):
        if opcode != OP_CHUNK_INDEX:
            pos = offset
            break
        c = _Cursor(buf, body, body_end)
        c.u64(), c.u64()
        chunk_offset, chunk_length = c.u64(), c.u64()
        map_end = c.u32() + c.pos
        index_offset = 0
        if c.pos < map_end:
            c.u16()
            index_offset = c.u64()
        c.pos = map_end
        index_length = c.u64()
        extra.append((chunk_offset, chunk_length, index_offset, index_length))
        pos = body_end
    if extra:
        out.append(np.array(extra, dtype=np.int64))
    return np.concatenate(out), pos


def data_section_crc_ok(fh: IO[bytes], footer: Footer) -> bool | None:
    """Verify the data section CRC (in the DataEnd record just before the summary): True, False,
    or None when the writer recorded none (CRC 0)."""
    at = footer.summary_start - DATA_END_SIZE
    if at < len(MAGIC):
        return False
    fh.seek(at)
    opcode, length, expected = struct.unpack("<BQI", fh.read(DATA_END_SIZE))
    if opcode != OP_DATA_END or length != 4:
        return False
    if not expected:
        return None
    fh.seek(0)
    crc, left = 0, at
    while left:
        block = fh.read(min(CRC_BLOCK, left))
        if not block:
            return False
        crc = zlib.crc32(block, crc)
        left -= len(block)
    return crc == expected
