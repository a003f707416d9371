"""Surgical changes to a valid MCAP file for the hand-made damaged and hostile inputs of the tests:
a field set, a chunk's records rewritten (CRC kept or recomputed), a whole log rewritten message by
message."""
from __future__ import annotations

import struct
import zlib
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from tests.pipeline.io.fuzz import OP_CHUNK, Rec, _fix_data_crc, _rewrite_chunk, chunk_header, records


def chunks(data: bytes) -> list[Rec]:
    return [r for r in records(data) if r.op == OP_CHUNK]


def set_u64(data: bytes, offset: int, value: int) -> bytes:
    out = bytearray(data)
    struct.pack_into("<Q", out, offset, value)
    return bytes(out)


def flip(data: bytes, offset: int, mask: int = 0x10) -> bytes:
    out = bytearray(data)
    out[offset] ^= mask
    return bytes(out)


def chunk_records(data: bytes, rec: Rec) -> bytes:
    import zstandard

    h = chunk_header(data, rec)
    (size,) = struct.unpack_from("<Q", data, h["uncompressed_size"])
    (n,) = struct.unpack_from("<Q", data, h["records_len"])
    return zstandard.ZstdDecompressor().decompress(data[h["records"]:h["records"] + n], max_output_size=size)


def rewrite_chunk(data: bytes, rec: Rec, change: Callable[[bytes], bytes], *, consistent: bool) -> bytes:
    """`data` with `change` applied to chunk `rec`'s records; `consistent`: the chunk's and the data
    section's CRCs recomputed (a hostile file rather than a damaged one)."""
    out = _rewrite_chunk(data, rec, change(chunk_records(data, rec)), crc=consistent)
    return _fix_data_crc(out) if consistent else out


def inner_records(inner: bytes) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of the records inside a decompressed chunk."""
    out, pos = [], 0
    while pos + 9 <= len(inner):
        op = inner[pos]
        (n,) = struct.unpack_from("<Q", inner, pos + 1)
        out.append((pos, op, n))
        pos += 9 + n
    return out


def crc32(data: bytes) -> int:
    return zlib.crc32(data)


def as_dict(value: Any) -> Any:
    """A decoded message as the plain dicts and lists the writer takes."""
    if isinstance(value, SimpleNamespace):
        return {k: as_dict(v) for k, v in vars(value).items()}
    if isinstance(value, (list, tuple)):
        return [as_dict(v) for v in value]
    return value


def rewrite_log(src: Path, dst: Path, change: Callable[[str, dict[str, Any], int], dict[str, Any] | None], *,
                attachments: dict[str, bytes] | None = None) -> None:
    """Copy a log message by message through the recorder's writer: ``change(topic, message, t_ns)``
    returns the message to write (None drops it). Metadata and attachments are kept (`attachments`
    replaces those it names)."""
    from pipeline.io import logs as L

    reader = L.LogReader(src)
    header = reader.header()
    with L.LogWriter(dst) as w:
        for name, data in header.metadata.items():
            w.add_metadata(name, data)
        for name, blob in {**header.attachments, **(attachments or {})}.items():
            w.add_attachment(name, blob)
        for m in reader.messages():
            msg = change(m.topic, as_dict(m.message), m.log_time_ns)
            if msg is not None:
                w.write(m.topic, m.typename, msg, m.log_time_ns)
