"""MCAP records from a file that is not trusted (https://mcap.dev/spec).

The mcap library reads what a file says: a length field is allocated as given, a chunk's CRC is
not checked, a damaged compressed chunk raises from deep inside a decompressor. This module reads
the same format without believing it:

- every length is checked against the bytes that remain (of the file, the record or the chunk) and
  against the caps below before anything is read or allocated;
- chunks are decompressed at most to their declared size (itself capped) and their CRC is checked;
  attachments' CRCs and the data section's CRC (`DataEnd`) are checked where the writer put them;
- a damaged record is skipped, counted in `Damage`, and reading goes on from the next record that
  is intact: the damaged record's declared end if a sound record starts there, else the next chunk
  named by a consistent summary section, else the next offset at which a chunk reads back whole
  (sound lengths, a known compression, its CRC);
- a file cut at any byte reads up to its last complete chunk (`Damage.truncated`).

`scan` yields the records of the data section in file order (the records inside chunks in place
of their chunk) and `Skipped` markers where data was lost; `read_summary` gives the summary
section when it is consistent (a matching CRC, sound records, chunk offsets that point at chunks),
and says why not otherwise.
"""
from __future__ import annotations

import os
import re
import struct
import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

MAGIC = b"\x89MCAP0\r\n"

OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_MESSAGE_INDEX, OP_CHUNK_INDEX = range(1, 9)
OP_ATTACHMENT, OP_ATTACHMENT_INDEX, OP_STATISTICS, OP_METADATA, OP_METADATA_INDEX = range(9, 14)
OP_SUMMARY_OFFSET, OP_DATA_END = 14, 15
KNOWN_OPS = frozenset(range(1, 16))
CHUNK_OPS = frozenset((OP_SCHEMA, OP_CHANNEL, OP_MESSAGE))  # the only records a chunk may hold
_NAMES = {OP_CHUNK_INDEX: "ChunkIndex", OP_ATTACHMENT_INDEX: "AttachmentIndex", OP_STATISTICS: "Statistics",
          OP_METADATA_INDEX: "MetadataIndex", OP_SUMMARY_OFFSET: "SummaryOffset", OP_DATA_END: "DataEnd",
          OP_FOOTER: "Footer"}
SUMMARY_OPS = frozenset((OP_CHUNK_INDEX, OP_ATTACHMENT_INDEX, OP_STATISTICS, OP_METADATA_INDEX, OP_SUMMARY_OFFSET))

#: caps (documented in docs/reference/logs.md): a record that says it is bigger is damage
MAX_CHUNK_BYTES = 512 << 20  # a chunk, compressed or not (the recorder's are a few MB)
MAX_MESSAGE_BYTES = 256 << 20  # one message outside a chunk (a raw 8K frame is 100 MB)
MAX_ATTACHMENT_BYTES = 256 << 20
MAX_RECORD_BYTES = 64 << 20  # any other record (schemas, channels, metadata, indexes)
COMPRESSIONS = ("", "zstd", "lz4")

_FOOTER_BYTES = 9 + 20  # opcode, length, summary_start, summary_offset_start, summary_crc
_SCAN_WINDOW = 4 << 20
_DECOMPRESS_PIECE = 8 << 20


def record_cap(op: int) -> int:
    return {OP_CHUNK: MAX_CHUNK_BYTES, OP_MESSAGE: MAX_MESSAGE_BYTES,
            OP_ATTACHMENT: MAX_ATTACHMENT_BYTES}.get(op, MAX_RECORD_BYTES)


class Bad(Exception):
    """A record that does not read back as the format says (the message says why)."""

    def __init__(self, message: str, *, attachment: str | None = None) -> None:
        super().__init__(message)
        self.attachment = attachment  # the name of a damaged attachment, where it could still be read


# --- records ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class SchemaRecord:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class ChannelRecord:
    id: int
    schema_id: int
    topic: str
    message_encoding: str


@dataclass(frozen=True)
class MessageRecord:
    channel_id: int
    log_time: int
    data: bytes


@dataclass(frozen=True)
class AttachmentRecord:
    name: str
    media_type: str
    data: bytes


@dataclass(frozen=True)
class MetadataRecord:
    name: str
    metadata: dict[str, str]


@dataclass(frozen=True)
class ChunkRecord:
    uncompressed_size: int
    uncompressed_crc: int
    compression: str
    data: bytes


@dataclass(frozen=True)
class MessageIndexRecord:
    channel_id: int
    count: int


@dataclass(frozen=True)
class ChunkIndexRecord:
    chunk_start_offset: int
    chunk_length: int
    message_index_offsets: dict[int, int]
    message_index_length: int
    compression: str


@dataclass(frozen=True)
class AttachmentIndexRecord:
    offset: int
    length: int
    name: str


@dataclass(frozen=True)
class StatisticsRecord:
    message_count: int
    channel_message_counts: dict[int, int]


@dataclass(frozen=True)
class DataEndRecord:
    data_section_crc: int


@dataclass(frozen=True)
class FooterRecord:
    summary_start: int
    summary_offset_start: int
    summary_crc: int


@dataclass(frozen=True)
class Skipped:
    """Data the reader could not read: `lost` counts the messages per channel id where the file
    still says (the message index after a damaged chunk), None where it does not."""

    offset: int
    reason: str
    lost: dict[int, int] | None


Record = (SchemaRecord | ChannelRecord | MessageRecord | AttachmentRecord | MetadataRecord | ChunkRecord
          | MessageIndexRecord | ChunkIndexRecord | AttachmentIndexRecord | StatisticsRecord | DataEndRecord
          | FooterRecord | None)


class _Cursor:
    """Little-endian fields of one record's content, each checked against the bytes left."""

    __slots__ = ("buf", "pos", "end")

    def __init__(self, buf: bytes, pos: int = 0, end: int | None = None) -> None:
        self.buf = buf
        self.pos = pos
        self.end = len(buf) if end is None else end

    def _take(self, n: int, what: str) -> int:
        if n < 0 or n > self.end - self.pos:
            raise Bad(f"{what} needs {n} bytes, {self.end - self.pos} left in the record")
        p = self.pos
        self.pos += n
        return p

    def u16(self, what: str) -> int:
        return int(struct.unpack_from("<H", self.buf, self._take(2, what))[0])

    def u32(self, what: str) -> int:
        return int(struct.unpack_from("<I", self.buf, self._take(4, what))[0])

    def u64(self, what: str) -> int:
        return int(struct.unpack_from("<Q", self.buf, self._take(8, what))[0])

    def raw(self, n: int, what: str) -> bytes:
        p = self._take(n, what)
        return bytes(self.buf[p:p + n])

    def string(self, what: str) -> str:
        n = self.u32(what)
        try:
            return self.raw(n, what).decode("utf-8")
        except UnicodeDecodeError:
            raise Bad(f"{what} is not UTF-8") from None

    def string_map(self, what: str) -> dict[str, str]:
        n = self.u32(what)
        inner = _Cursor(self.buf, self._take(n, what), self.pos)
        out: dict[str, str] = {}
        while inner.pos < inner.end:
            key = inner.string(what)
            out[key] = inner.string(what)
        return out

    def id_map(self, what: str) -> dict[int, int]:
        """A map<uint16, uint64>."""
        n = self.u32(what)
        if n % 10:
            raise Bad(f"{what} is {n} bytes, not a whole number of entries")
        p = self._take(n, what)
        return {int(k): int(v) for k, v in struct.iter_unpack("<HQ", self.buf[p:p + n])}


def parse_record(op: int, content: bytes) -> Record:
    """The record of opcode `op` from its content; `Bad` if its fields do not fit (fields the
    spec may add after the known ones are ignored)."""
    c = _Cursor(content)
    if op == OP_MESSAGE:
        channel_id = c.u16("message channel id")
        c.u32("message sequence")
        log_time = c.u64("message log time")
        c.u64("message publish time")
        return MessageRecord(channel_id, log_time, bytes(content[c.pos:]))
    if op == OP_CHUNK:
        c.u64("chunk start time")
        c.u64("chunk end time")
        size = c.u64("chunk uncompressed size")
        crc = c.u32("chunk CRC")
        compression = c.string("chunk compression")
        n = c.u64("chunk records length")
        return ChunkRecord(size, crc, compression, c.raw(n, "chunk records"))
    if op == OP_SCHEMA:
        sid = c.u16("schema id")
        name = c.string("schema name")
        encoding = c.string("schema encoding")
        return SchemaRecord(sid, name, encoding, c.raw(c.u32("schema data length"), "schema data"))
    if op == OP_CHANNEL:
        cid = c.u16("channel id")
        schema_id = c.u16("channel schema id")
        topic = c.string("channel topic")
        encoding = c.string("channel message encoding")
        c.string_map("channel metadata")
        return ChannelRecord(cid, schema_id, topic, encoding)
    if op == OP_ATTACHMENT:
        c.u64("attachment log time")
        c.u64("attachment create time")
        name = c.string("attachment name")
        media_type = c.string("attachment media type")
        data = c.raw(c.u64("attachment data length"), "attachment data")
        covered = c.pos
        crc = c.u32("attachment CRC")
        if crc and zlib.crc32(content[:covered]) != crc:
            raise Bad(f"attachment {name[:60]!r}: CRC mismatch", attachment=name)
        return AttachmentRecord(name, media_type, data)
    if op == OP_METADATA:
        name = c.string("metadata name")
        return MetadataRecord(name, c.string_map("metadata"))
    if op == OP_MESSAGE_INDEX:
        cid = c.u16("message index channel id")
        n = c.u32("message index length")
        if n % 16:
            raise Bad(f"message index is {n} bytes, not a whole number of entries")
        c._take(n, "message index entries")
        return MessageIndexRecord(cid, n // 16)
    if op == OP_CHUNK_INDEX:
        c.u64("chunk index start time")
        c.u64("chunk index end time")
        start = c.u64("chunk index offset")
        length = c.u64("chunk index length")
        offsets = c.id_map("chunk index message index offsets")
        mi_length = c.u64("chunk index message index length")
        compression = c.string("chunk index compression")
        return ChunkIndexRecord(start, length, offsets, mi_length, compression)
    if op == OP_ATTACHMENT_INDEX:
        offset = c.u64("attachment index offset")
        length = c.u64("attachment index length")
        c.u64("attachment index log time")
        c.u64("attachment index create time")
        c.u64("attachment index data size")
        return AttachmentIndexRecord(offset, length, c.string("attachment index name"))
    if op == OP_STATISTICS:
        count = c.u64("statistics message count")
        c.u16("statistics schema count")
        for what in ("channel", "attachment", "metadata", "chunk"):
            c.u32(f"statistics {what} count")
        c.u64("statistics start time")
        c.u64("statistics end time")
        return StatisticsRecord(count, c.id_map("statistics channel message counts"))
    if op == OP_DATA_END:
        return DataEndRecord(c.u32("data end CRC"))
    if op == OP_FOOTER:
        return FooterRecord(c.u64("footer summary start"), c.u64("footer summary offset start"),
                            c.u32("footer summary CRC"))
    if op == OP_HEADER:
        c.string("header profile")
        c.string("header library")
        return None
    if op in (OP_METADATA_INDEX, OP_SUMMARY_OFFSET):
        return None
    raise Bad(f"unknown record opcode 0x{op:02x}")


def decompress(chunk: ChunkRecord) -> bytes:
    """A chunk's records, decompressed to at most its declared (and capped) size, CRC checked."""
    size = chunk.uncompressed_size
    if size > MAX_CHUNK_BYTES:
        raise Bad(f"chunk declares {size} uncompressed bytes, more than the cap of {MAX_CHUNK_BYTES >> 20} MB")
    if chunk.compression == "":
        out = chunk.data
    elif chunk.compression == "zstd":
        out = _unzstd(chunk.data, size)
    elif chunk.compression == "lz4":
        out = _unlz4(chunk.data, size)
    else:
        raise Bad(f"chunk has unknown compression {chunk.compression[:20]!r}")
    if len(out) > size:
        raise Bad(f"chunk decompresses to more than the {size} bytes it declares")
    if len(out) < size:
        raise Bad(f"chunk decompresses to {len(out)} bytes, it declares {size}")
    if chunk.uncompressed_crc and zlib.crc32(out) != chunk.uncompressed_crc:
        raise Bad("chunk CRC mismatch")
    return out


def _unzstd(data: bytes, size: int) -> bytes:
    import zstandard

    pieces: list[bytes] = []
    got = 0
    try:
        with zstandard.ZstdDecompressor().stream_reader(data, read_across_frames=True) as reader:
            while got <= size:
                piece = reader.read(min(_DECOMPRESS_PIECE, size + 1 - got))
                if not piece:
                    break
                pieces.append(piece)
                got += len(piece)
    except zstandard.ZstdError as exc:
        raise Bad(f"chunk does not decompress (zstd: {str(exc)[:60]})") from None
    return b"".join(pieces)


def _unlz4(data: bytes, size: int) -> bytes:
    import lz4.frame

    try:
        out = lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=size + 1)
    except Exception as exc:  # lz4 raises RuntimeError (and others) for any damage
        raise Bad(f"chunk does not decompress (lz4: {str(exc)[:60]})") from None
    return bytes(out)


def chunk_records(data: bytes) -> Iterator[SchemaRecord | ChannelRecord | MessageRecord]:
    """The records inside a decompressed chunk; `Bad` at the first one that does not fit."""
    pos = 0
    n = len(data)
    while pos < n:
        if n - pos < 9:
            raise Bad(f"{n - pos} stray bytes at the end of a chunk")
        op = data[pos]
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        if op not in CHUNK_OPS:
            raise Bad(f"a chunk holds a record of opcode 0x{op:02x} (only schemas, channels and messages belong there)")
        if length > n - pos - 9:
            raise Bad(f"a record in a chunk says it is {length} bytes, {n - pos - 9} are left")
        rec = parse_record(op, data[pos + 9:pos + 9 + length])
        assert isinstance(rec, (SchemaRecord, ChannelRecord, MessageRecord))
        yield rec
        pos += 9 + length


# --- accounting -------------------------------------------------------------------------------
@dataclass
class Damage:
    """What one pass over a file could not read."""

    chunks_skipped: int = 0
    records_skipped: int = 0
    bytes_skipped: int = 0
    truncated: bool = False
    data_crc: str = "absent"  # "ok", "mismatch", "absent" (not written), "unchecked" (damage before DataEnd)
    lost: Counter[int] = field(default_factory=Counter)  # channel id -> messages lost (where known)
    unknown_losses: int = 0  # skipped spans whose messages the file no longer tells
    out_of_place: int = 0  # records where the format puts none (an index inside the data section, ...)
    unaccounted: int = 0  # messages the summary's statistics count not read (or read beyond them): 1 each way
    reasons: list[str] = field(default_factory=list)  # the first few, "byte N: what"

    def note(self, offset: int, reason: str) -> None:
        if len(self.reasons) < 20:
            self.reasons.append(f"byte {offset}: {reason}")

    @property
    def total(self) -> int:
        return self.chunks_skipped + self.records_skipped + self.unaccounted + int(self.data_crc == "mismatch")


class _Source:
    """Reads at offsets of a regular file whose size was fixed when it was opened."""

    def __init__(self, stream: IO[bytes]) -> None:
        self.stream = stream
        self.size = os.fstat(stream.fileno()).st_size

    def read(self, offset: int, n: int) -> bytes:
        if offset < 0 or offset >= self.size or n <= 0:
            return b""
        self.stream.seek(offset)
        return self.stream.read(min(n, self.size - offset))


@dataclass
class _Pending:
    offset: int
    end: int
    reason: str
    lost: Counter[int] | None  # filled from the message index records that follow (None: they will not tell)
    seen: Counter[int] = field(default_factory=Counter)  # messages of the span that were read after all


@dataclass(frozen=True)
class Summary:
    """A consistent summary section: its schemas, channels, statistics and indexes."""

    schemas: dict[int, SchemaRecord]
    channels: dict[int, ChannelRecord]
    statistics: StatisticsRecord | None
    chunks: list[ChunkIndexRecord]
    attachments: list[AttachmentIndexRecord]


def read_summary(path: Path) -> tuple[Summary | None, str]:
    """The summary section if it is consistent, and "used", "absent" or why it was ignored."""
    with open(path, "rb") as stream:
        return summary_of(stream)


def summary_of(stream: IO[bytes]) -> tuple[Summary | None, str]:
    """`read_summary` of an open file."""
    src = _Source(stream)
    size = src.size
    tail = src.read(size - 8 - _FOOTER_BYTES, 8 + _FOOTER_BYTES) if size >= 16 + _FOOTER_BYTES else b""
    if len(tail) != 8 + _FOOTER_BYTES or tail[-8:] != MAGIC or tail[0] != OP_FOOTER:
        return None, "absent"
    (length,) = struct.unpack_from("<Q", tail, 1)
    if length != 20:
        return None, "ignored: the footer is damaged"
    footer = parse_record(OP_FOOTER, tail[9:29])
    assert isinstance(footer, FooterRecord)
    footer_at = size - 8 - _FOOTER_BYTES
    if footer.summary_start == 0:
        return None, "absent"
    if not 8 <= footer.summary_start <= footer_at:
        return None, "ignored: the footer points outside the file"
    if footer_at - footer.summary_start > MAX_CHUNK_BYTES:
        return None, "ignored: the summary section is larger than the cap"
    section = src.read(footer.summary_start, footer_at - footer.summary_start)
    if footer.summary_crc and zlib.crc32(tail[:9 + 16], zlib.crc32(section)) != footer.summary_crc:
        return None, "ignored: its CRC does not match"
    schemas: dict[int, SchemaRecord] = {}
    channels: dict[int, ChannelRecord] = {}
    statistics = None
    chunks: list[ChunkIndexRecord] = []
    attachments: list[AttachmentIndexRecord] = []
    pos = 0
    try:
        while pos < len(section):
            if len(section) - pos < 9:
                raise Bad("stray bytes")
            op = section[pos]
            (n,) = struct.unpack_from("<Q", section, pos + 1)
            if op not in KNOWN_OPS or n > len(section) - pos - 9:
                raise Bad("a record does not fit")
            rec = parse_record(op, section[pos + 9:pos + 9 + n])
            if isinstance(rec, SchemaRecord):
                schemas[rec.id] = rec
            elif isinstance(rec, ChannelRecord):
                channels[rec.id] = rec
            elif isinstance(rec, StatisticsRecord):
                statistics = rec
            elif isinstance(rec, ChunkIndexRecord):
                chunks.append(rec)
            elif isinstance(rec, AttachmentIndexRecord):
                attachments.append(rec)
            pos += 9 + n
    except Bad as exc:
        return None, f"ignored: {exc}"
    if any(c.schema_id not in schemas and c.schema_id != 0 for c in channels.values()):
        return None, "ignored: a channel names a schema it does not have"
    if statistics is not None and any(cid not in channels for cid in statistics.channel_message_counts):
        return None, "ignored: its statistics count a channel it does not have"
    end = 8
    for ci in sorted(chunks, key=lambda c: c.chunk_start_offset):  # where the data still agrees is checked on use
        if ci.chunk_start_offset < end or ci.chunk_start_offset + ci.chunk_length > footer.summary_start:
            return None, "ignored: its chunk index overlaps or points outside the data section"
        end = ci.chunk_start_offset + ci.chunk_length
    chunks.sort(key=lambda c: c.chunk_start_offset)
    return Summary(schemas, channels, statistics, chunks, attachments), "used"


# --- the data section ------------------------------------------------------------------------
class Scan:
    """One pass over the data section of an MCAP file (see the module's docstring).

    `records` yields schemas, channels, messages, attachments and metadata in file order (those of a
    chunk in its place) and a `Skipped` for every span it could not read; `damage` counts them."""

    def __init__(self, stream: IO[bytes], summary: Summary | None = None) -> None:
        self.src = _Source(stream)
        self.summary = summary
        self.damage = Damage()
        self._validated: tuple[int, bytes] | None = None  # a chunk found by resynchronising, decompressed
        self.damaged_attachments: list[str] = []
        self.read_counts: Counter[int] = Counter()  # messages read per channel id
        size = self.src.size
        tail = self.src.read(size - 8 - _FOOTER_BYTES, 8 + _FOOTER_BYTES)
        self.complete = len(tail) == 8 + _FOOTER_BYTES and tail[-8:] == MAGIC and tail[0] == OP_FOOTER
        top = max(size, 1).bit_length()
        zeros = max(0, 8 - (top + 7) // 8)  # high bytes of any length that fits in the file
        self._candidate = re.compile(b"[\x06\x0f\x02]" + b"." * (8 - zeros) + b"\x00" * zeros, re.DOTALL)

    def records(self, *, until_first_chunk: bool = False) -> Iterator[
            SchemaRecord | ChannelRecord | MessageRecord | AttachmentRecord | MetadataRecord | Skipped]:
        """The data section's records; with `until_first_chunk`, only those before the first chunk
        (a log's metadata and attachments)."""
        src, d = self.src, self.damage
        size = src.size
        pos = 8
        crc: int | None = zlib.crc32(MAGIC)
        pending: _Pending | None = None  # a skipped chunk: the message index records after it say what it held
        while pos < size:
            head = src.read(pos, 9)
            rec: Record = None
            inner = b""
            problem: str | None = None
            op = head[0]
            end: int | None = None
            if len(head) < 9:
                problem = "the file ends inside a record header"
            elif op == OP_CHUNK and until_first_chunk:
                break  # the first chunk: what it holds (and whether it is damaged) is not the header's
            else:
                end = pos + 9 + struct.unpack_from("<Q", head, 1)[0]
                length = end - pos - 9
                if op not in KNOWN_OPS:
                    problem = f"unknown record opcode 0x{op:02x}"
                elif length > record_cap(op):
                    problem = f"a record (opcode 0x{op:02x}) says it is {length} bytes, more than the cap"
                elif end > size:
                    problem = f"a record (opcode 0x{op:02x}) says it is {length} bytes, {size - pos - 9} are left"
                else:
                    content = src.read(pos + 9, length)
                    try:
                        rec = parse_record(op, content)
                        if isinstance(rec, ChunkRecord):
                            inner = self._inner(pos, rec)
                    except Bad as exc:
                        problem = str(exc)
                        if exc.attachment is not None:
                            self.damaged_attachments.append(exc.attachment)
                    if problem is None and crc is not None and op != OP_DATA_END:
                        crc = zlib.crc32(content, zlib.crc32(head, crc))
            if problem is None and pending is not None and not isinstance(rec, MessageIndexRecord):
                yield from self._settle(pending)
                pending = None
            if problem is not None:
                crc = None
                if pending is not None:
                    yield from self._settle(pending)
                    pending = None
                nxt = self._resync(pos, end if end is not None and end <= size else None)
                if nxt is None:
                    if self.complete:
                        self._count(op, len(head) == 9)
                        d.note(pos, f"{problem}; nothing after it could be read")
                        d.unknown_losses += 1
                    else:  # a cut file: everything before this record was complete
                        d.truncated = True
                        d.note(pos, f"the file is cut here ({problem})")
                    d.bytes_skipped += size - pos
                    break
                self._count(op, len(head) == 9)
                d.note(pos, problem)
                d.bytes_skipped += nxt - pos
                pending = _Pending(pos, nxt, problem, Counter() if nxt == end and op == OP_CHUNK else None)
                if pending.lost is None or until_first_chunk:
                    yield from self._settle(pending)
                    pending = None
                pos = nxt
                continue
            if isinstance(rec, ChunkRecord):
                seen: Counter[int] = Counter()
                try:
                    for r in chunk_records(inner):
                        if isinstance(r, MessageRecord):
                            seen[r.channel_id] += 1
                            self.read_counts[r.channel_id] += 1
                        yield r
                except Bad as exc:
                    d.records_skipped += 1
                    d.note(pos, f"inside a chunk: {exc}")
                    assert end is not None
                    pending = _Pending(pos, end, str(exc), Counter(), seen)
            elif isinstance(rec, MessageIndexRecord):
                if pending is not None and pending.lost is not None:
                    pending.lost[rec.channel_id] += rec.count
            elif isinstance(rec, (SchemaRecord, ChannelRecord, MessageRecord, AttachmentRecord, MetadataRecord)):
                yield rec
            elif (op in SUMMARY_OPS or op in (OP_DATA_END, OP_FOOTER)) and not self._data_ends(pos, op, end):
                # a record of the summary section (or an end) with data after it: damage, not the end
                crc = None
                d.records_skipped += 1
                d.out_of_place += 1
                d.note(pos, f"a {_NAMES.get(op, f'0x{op:02x}')} record inside the data section (chunks follow it); "
                            "skipped")
            elif isinstance(rec, DataEndRecord):
                if crc is None:
                    d.data_crc = "unchecked"
                elif rec.data_section_crc == 0:
                    d.data_crc = "absent"
                elif rec.data_section_crc == crc:
                    d.data_crc = "ok"
                else:
                    d.data_crc = "mismatch"
                    d.note(pos, "the data section's CRC does not match: a record outside the chunks' data is "
                                "damaged (a chunk's header, an index, the metadata)")
                break
            elif op in SUMMARY_OPS or op == OP_FOOTER:
                break  # the summary section: the data ended (without a DataEnd record)
            if isinstance(rec, MessageRecord):
                self.read_counts[rec.channel_id] += 1
            assert end is not None
            pos = end
        else:
            if not self.complete:
                d.truncated = True
        if pending is not None:
            yield from self._settle(pending)
        if not until_first_chunk:
            yield from self._shortfall()

    def _shortfall(self) -> Iterator[Skipped]:
        """What the summary's statistics count and this pass neither read nor counted as lost (a span
        the reader never saw as damaged), and messages beyond what they count: damage either way."""
        if self.summary is None or self.summary.statistics is None:
            return
        d = self.damage
        stated = self.summary.statistics.channel_message_counts
        missing: dict[int, int] = {}
        for cid, n in stated.items():
            short = int(n) - self.read_counts.get(cid, 0) - d.lost.get(cid, 0)
            if short > 0:
                missing[cid] = short
        extra = sum(max(0, n - int(stated.get(cid, 0))) for cid, n in self.read_counts.items())
        if extra:
            d.unaccounted += 1
            d.note(self.src.size, f"{extra} message(s) more than the summary's statistics count (a chunk "
                                  "duplicated?)")
        if missing:
            d.lost.update(missing)
            d.unaccounted += 1
            d.note(self.src.size, f"{sum(missing.values())} message(s) the summary's statistics count were not read")
            yield Skipped(self.src.size, "messages the summary counts were not read", missing)

    def _data_ends(self, pos: int, op: int, end: int | None) -> bool:
        """Whether the data section really ends at the record of opcode `op` at `pos` (a DataEnd,
        a summary-section record or the footer): only summary-section records follow it up to the
        footer (or the end of a cut file), and no chunk, message, attachment or DataEnd does."""
        size = self.src.size
        if op == OP_FOOTER:
            return pos == size - 8 - _FOOTER_BYTES
        q = pos if op != OP_DATA_END else end
        while q is not None and q < size:
            if q == size - 8 and self.src.read(q, 8) == MAGIC:
                return True
            head = self.src.read(q, 9)
            if len(head) < 9:
                return True  # cut inside the summary section: the data section was whole
            nop = head[0]
            (n,) = struct.unpack_from("<Q", head, 1)
            if nop == OP_FOOTER:
                return q == size - 8 - _FOOTER_BYTES or not self.complete
            if nop not in SUMMARY_OPS | {OP_SCHEMA, OP_CHANNEL} or n > record_cap(nop) or q + 9 + n > size:
                if nop in (OP_CHUNK, OP_MESSAGE, OP_MESSAGE_INDEX, OP_ATTACHMENT, OP_METADATA, OP_DATA_END) \
                        and n <= record_cap(nop) and q + 9 + n <= size:
                    return False
                nxt = self._scan(q + 1)  # a damaged record: data ended here unless a chunk reads back later
                return nxt is None or self.src.read(nxt, 1)[:1] in (bytes([OP_FOOTER]), b"")
            q += 9 + n
        return True

    def _count(self, op: int, whole_header: bool) -> None:
        if whole_header and op == OP_CHUNK:
            self.damage.chunks_skipped += 1
        else:
            self.damage.records_skipped += 1

    def _settle(self, p: _Pending) -> Iterator[Skipped]:
        """Count what a skipped span lost (from the message index after it, or from the summary's
        chunk index) and yield it if anything was (or may have been) lost."""
        lost: dict[int, int] | None = None
        if p.lost:
            lost = {cid: n - p.seen.get(cid, 0) for cid, n in p.lost.items() if n > p.seen.get(cid, 0)}
        elif self.summary is not None:
            lost = self._lost_from_summary(p.offset, p.end)
        if lost is None:
            self.damage.unknown_losses += 1
        elif not lost:
            return
        else:
            self.damage.lost.update(lost)
        yield Skipped(p.offset, p.reason, lost)

    def _lost_from_summary(self, start: int, end: int) -> dict[int, int] | None:
        """The messages of the chunks the summary's index places in ``[start, end)`` ({} if none is)."""
        assert self.summary is not None
        out: Counter[int] = Counter()
        for ci in self.summary.chunks:
            if not (start <= ci.chunk_start_offset < end
                    or ci.chunk_start_offset <= start < ci.chunk_start_offset + ci.chunk_length):
                continue
            for cid, at in ci.message_index_offsets.items():
                head = self.src.read(at, 9)
                if len(head) != 9 or head[0] != OP_MESSAGE_INDEX:
                    return None
                (n,) = struct.unpack_from("<Q", head, 1)
                if n > MAX_RECORD_BYTES:
                    return None
                try:
                    rec = parse_record(OP_MESSAGE_INDEX, self.src.read(at + 9, n))
                except Bad:
                    return None
                if not isinstance(rec, MessageIndexRecord) or rec.channel_id != cid:
                    return None
                out[cid] += rec.count
        return dict(out)

    def _inner(self, pos: int, chunk: ChunkRecord) -> bytes:
        if self._validated is not None and self._validated[0] == pos:
            return self._validated[1]
        return decompress(chunk)

    def _resync(self, pos: int, declared_end: int | None) -> int | None:
        """Where reading goes on after a damaged record at `pos` (None: nowhere)."""
        if declared_end is not None and self._sound_at(declared_end):
            return declared_end
        if self.summary is not None:
            for ci in self.summary.chunks:
                if ci.chunk_start_offset > pos and self._sound_at(ci.chunk_start_offset):
                    return ci.chunk_start_offset
        return self._scan(pos + 1)

    def _sound_at(self, q: int) -> bool:
        """Whether a record that reads back whole starts at `q` (a chunk: decompressed and CRC-checked)."""
        size = self.src.size
        if q == size or (q == size - 8 and self.src.read(q, 8) == MAGIC):
            return True
        head = self.src.read(q, 9)
        if len(head) != 9 or head[0] not in KNOWN_OPS:
            return False
        op = head[0]
        (length,) = struct.unpack_from("<Q", head, 1)
        if length > record_cap(op) or q + 9 + length > size:
            return False
        try:
            rec = parse_record(op, self.src.read(q + 9, length))
            if isinstance(rec, ChunkRecord):
                self._validated = (q, decompress(rec))
            elif isinstance(rec, DataEndRecord):
                return length == 4
        except Bad:
            return False
        return True

    def _scan(self, start: int) -> int | None:
        """The next offset after `start` where a chunk reads back whole, or the data section ends."""
        size = self.src.size
        q = start
        while q < size:
            window = self.src.read(q, _SCAN_WINDOW + 16)
            for m in self._candidate.finditer(window):
                at = q + m.start()
                op = window[m.start()]
                (length,) = struct.unpack_from("<Q", window, m.start() + 1)
                if op == OP_FOOTER:
                    if length == 20 and at == size - 8 - _FOOTER_BYTES and self.complete:
                        return at
                elif op == OP_DATA_END:
                    if length == 4 and self._sound_at(at + 13) and self._summary_follows(at + 13):
                        return at
                elif at + 9 + length <= size and length <= MAX_CHUNK_BYTES and self._sound_at(at):
                    return at
            if len(window) <= 16:
                break
            q += _SCAN_WINDOW
        return None

    def _summary_follows(self, q: int) -> bool:
        head = self.src.read(q, 1)
        return not head or head[0] in SUMMARY_OPS or head[0] in (OP_SCHEMA, OP_CHANNEL, OP_FOOTER) or q == \
            self.src.size - 8
