"""A mutation fuzzer for `pipeline extract`: damaged copies of small valid logs, each extracted in a
forked child with a timeout and an address-space limit.

Each mutant is made by seeded operations on the bytes of a valid log (`MUTATIONS`): bit flips, a
record's or a chunk's length field, a field inside a chunk's header, a field or bytes inside a
chunk's records (recompressed, its CRC kept or recomputed), zeroed and duplicated ranges, cuts.
The outcome of one mutant (`Outcome.kind`):

- ``identical``: extract succeeded and the tables equal the original's (damage reported or not);
- ``damaged``: it succeeded with other tables and its summary reports damage (or a cut file);
- ``flagged``: a bag that succeeded with other tables and no damage, but whose semantic guards
  dropped values that cannot be right (``implausible_*`` invalid content in its summary);
- ``hostile``: a ``consistent`` mutant (below) that succeeded with other tables and no damage: a
  different, valid file, not a damaged one;
- ``error``: a one-line error of the project's own (`BodySchemaError`);
- ``silent``: it succeeded with other tables and reported nothing (a silent change: a failure);
- ``traceback``, ``hang``, ``blowup`` (MemoryError, or killed by the address-space limit): failures.

A mutant marked ``consistent`` had every CRC recomputed after its change (a hostile file rather than
a damaged one): there a change of the tables is not a silent change, only the failures count.

Run it standalone (``make fuzz``): ``python -m tests.pipeline.io.fuzz --mutants 20000``.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import shutil
import signal
import struct
import sys
import tempfile
import time
import traceback
import zlib
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

MAGIC = b"\x89MCAP0\r\n"
OP_CHUNK, OP_DATA_END, OP_FOOTER = 0x06, 0x0F, 0x02
FAILURES = ("silent", "traceback", "hang", "blowup")
#: a bag whose tables changed with nothing reported: no checksum covers a bag's payload (counted, not a failure)
UNFLAGGED = "unflagged"


# --- the structure of a valid log ------------------------------------------------------------------
@dataclass(frozen=True)
class Rec:
    offset: int
    op: int
    length: int  # content bytes


def records(data: bytes) -> list[Rec]:
    """The top-level records of a valid MCAP file, up to and including its footer."""
    out = []
    pos = 8
    while pos + 9 <= len(data) - 8:
        op = data[pos]
        (n,) = struct.unpack_from("<Q", data, pos + 1)
        out.append(Rec(pos, op, n))
        pos += 9 + n
        if op == OP_FOOTER:
            break
    return out


def chunk_header(data: bytes, rec: Rec) -> dict[str, int]:
    """Offsets of a chunk record's fields (absolute) and its compression string's length."""
    c = rec.offset + 9
    (clen,) = struct.unpack_from("<I", data, c + 28)
    return {"start_time": c, "end_time": c + 8, "uncompressed_size": c + 16, "crc": c + 24, "compression_len": c + 28,
            "compression": c + 32, "compression_bytes": clen, "records_len": c + 32 + clen,
            "records": c + 40 + clen}


# --- mutations --------------------------------------------------------------------------------------
Mutation = Callable[[bytes, np.random.Generator], tuple[bytes, bool]]  # -> mutant, consistent


def _lengths(rng: np.random.Generator, old: int, size: int) -> int:
    choice = int(rng.integers(8))
    return [int(rng.integers(0, 2**63)), max(0, old + int(rng.integers(-16, 17))), 0, 2**63 - 1, 2**64 - 1,
            old * 2, size, old ^ (1 << int(rng.integers(0, 64)))][choice] % 2**64


def bit_flips(data: bytes, rng: np.random.Generator) -> tuple[bytes, bool]:
    out = bytearray(data)
    for _ in range(int(rng.integers(1, 9))):
        k = int(rng.integers(len(out)))
        out[k] ^= 1 << int(rng.integers(8))
    return bytes(out), False


def record_length(data: bytes, rng: np.random.Generator) -> tuple[bytes, bool]:
    recs = records(data)
    rec = recs[int(rng.integers(len(recs)))]
    out = bytearray(data)
    struct.pack_into("<Q", out, rec.offset + 1, _lengths(rng, rec.length, len(data)))
    return bytes(out), False


def chunk_length(data: bytes, rng: np.random.Generator) -> tuple[bytes, bool]:
    chunks = [r for r in records(data) if r.op == OP_CHUNK]
    rec = chunks[int(rng.integers(len(chunks)))]
    h = chunk_header(data, rec)
    out = bytearray(data)
    which = ["record", "records_len", "uncompressed_size", "compression_len"][int(rng.integers(4))]
    if which == "record":
        struct.pack_into("<Q", out, rec.offset + 1, _lengths(rng, rec.length, len(data)))
    elif which == "compression_len":
        struct.pack_into("<I", out, h["compression_len"], _lengths(rng, h["compression_bytes"], len(data)) % 2**32)
    else:
        (old,) = struct.unpack_from("<Q", data, h[which])
        struct.pack_into("<Q", out, h[which], _lengths(rng, old, len(data)))
    return bytes(out), False


def chunk_field(data: bytes, rng: np.random.Generator) -> tuple[bytes, bool]:
    """A field of a chunk's header: its times, CRC or compression name."""
    chunks = [r for r in records(data) if r.op == OP_CHUNK]
    rec = chunks[int(rng.integers(len(chunks)))]
    h = chunk_header(data, rec)
    out = bytearray(data)
    which = int(rng.integers(4))
    if which == 0:
        struct.pack_into("<Q", out, h["start_time"], int(rng.integers(0, 2**63)))
    elif which == 1:
        struct.pack_into("<Q", out, h["end_time"], int(rng.integers(0, 2**63)))
    elif which == 2:
        struct.pack_into("<I", out, h["crc"], int(rng.integers(0, 2**32)))
    else:  # another compression name of the same length ("zstd" -> "lz4 ", "zsxd", ...)
        n = h["compression_bytes"]
        name = [b"lz4\x00", b"zsxd", b"none", b"ZSTD", bytes(rng.integers(0, 256, n, dtype=np.uint8))][
            int(rng.integers(5))][:n].ljust(n, b"\x00")
        out[h["compression"]:h["compression"] + n] = name
    return bytes(out), False


def _rewrite_chunk(data: bytes, rec: Rec, inner: bytes, *, crc: bool) -> bytes:
    """`data` with chunk `rec`'s records replaced by `inner` (zstd), lengths fixed, the CRC
    recomputed or kept as it was."""
    import zstandard

    h = chunk_header(data, rec)
    packed = zstandard.compress(inner)
    head = bytearray(data[rec.offset + 9:h["records"]])
    base = rec.offset + 9
    struct.pack_into("<Q", head, h["uncompressed_size"] - base, len(inner))
    if crc:
        struct.pack_into("<I", head, h["crc"] - base, zlib.crc32(inner))
    struct.pack_into("<Q", head, h["records_len"] - base, len(packed))
    content = bytes(head) + packed
    return data[:rec.offset] + struct.pack("<BQ", OP_CHUNK, len(content)) + content + data[rec.offset + 9 + rec.length:]


def _fix_data_crc(data: bytes) -> bytes:
    """The DataEnd record's CRC recomputed (a file consistent with itself but for its summary offsets)."""
    for r in records(data):
        if r.op == OP_DATA_END:
            out = bytearray(data)
            struct.pack_into("<I", out, r.offset + 9, zlib.crc32(data[:r.offset]))
            return bytes(out)
    return data


def chunk_inner(data: bytes, rng: np.random.Generator) -> tuple[bytes, bool]:
    """Fields inside a chunk's records (a length, a message's bytes, a schema's text), recompressed:
    its CRC kept (damage), or every CRC recomputed (a hostile but self-consistent file)."""
    import zstandard

    chunks = [r for r in records(data) if r.op == OP_CHUNK]
    rec = chunks[int(rng.integers(len(chunks)))]
    h = chunk_header(data, rec)
    (size,) = struct.unpack_from("<Q", data, h["uncompressed_size"])
    (n,) = struct.unpack_from("<Q", data, h["records_len"])
    inner = bytearray(zstandard.ZstdDecompressor().decompress(data[h["records"]:h["records"] + n], max_output_size=size))
    spots = []  # (record offset, opcode, length) inside the chunk
    pos = 0
    while pos + 9 <= len(inner):
        op = inner[pos]
        (length,) = struct.unpack_from("<Q", inner, pos + 1)
        spots.append((pos, op, length))
        pos += 9 + length
    at, op, length = spots[int(rng.integers(len(spots)))]
    original = bytes(inner)
    what = int(rng.integers(6))
    if what == 0:  # the record's length
        struct.pack_into("<Q", inner, at + 1, _lengths(rng, length, len(inner)))
    elif what == 1 and op == 0x05 and length > 22:  # a message's CDR bytes (after the 22-byte message header)
        for _ in range(int(rng.integers(1, 5))):
            k = at + 9 + 22 + int(rng.integers(length - 22))
            inner[k] = int(rng.integers(256))
    elif what == 2 and op == 0x05 and length > 30:  # a CDR length prefix: a string's or a sequence's
        k = at + 9 + 22 + 4 * int(rng.integers((length - 22) // 4))
        struct.pack_into("<I", inner, k, [0, 1, 0xFFFFFFFF, 0x7FFFFFFF, int(rng.integers(0, 2**32))][int(rng.integers(5))])
    elif what == 3 and op == 0x03:  # a schema's text
        k = at + 9 + int(rng.integers(length))
        inner[k] = int(rng.choice(list(b" :#[]<=/\x00\xff0aZ")))
    elif what == 4:  # a zeroed span
        k = at + int(rng.integers(length + 9))
        n = int(rng.integers(1, 64))
        inner[k:k + n] = bytes(len(inner[k:k + n]))
    if what == 5 or bytes(inner) == original:  # a flipped bit (also where the field chosen was not there)
        k = int(rng.integers(len(inner)))
        inner[k] ^= 1 << int(rng.integers(8))
    consistent = bool(rng.integers(2))
    out = _rewrite_chunk(data, rec, bytes(inner), crc=consistent)
    return (_fix_data_crc(out), True) if consistent else (out, False)


def zeroed_range(data: bytes, rng: np.random.Generator) -> tuple[bytes, bool]:
    a = int(rng.integers(len(data)))
    n = int(rng.choice([1, 4, 8, 16, 64, 512, 4096]))
    return data[:a] + bytes(min(n, len(data) - a)) + data[a + n:], False


def duplicated_range(data: bytes, rng: np.random.Generator) -> tuple[bytes, bool]:
    a = int(rng.integers(len(data)))
    n = int(rng.choice([1, 9, 64, 512, 4096, 32768]))
    piece = data[a:a + n]
    b = int(rng.integers(len(data)))
    if rng.integers(2):  # inserted: the rest of the file shifts
        return data[:b] + piece + data[b:], False
    return data[:b] + piece + data[b + len(piece):], False


def truncation(data: bytes, rng: np.random.Generator) -> tuple[bytes, bool]:
    cut = int(rng.integers(1, len(data)))
    if rng.integers(3) == 0:  # near a record boundary (the README's promise: any byte)
        recs = records(data)
        cut = min(len(data) - 1, max(1, recs[int(rng.integers(len(recs)))].offset + int(rng.integers(-9, 10))))
    return data[:cut], False


OP_MESSAGE_INDEX = 0x07
#: records of the summary section (and the ends of the data section) that a mutant puts among the chunks
OUT_OF_PLACE_OPS = (0x08, 0x0A, 0x0B, 0x0D, 0x0E, 0x0F)


def _chunk_blocks(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of each chunk with the message index records that follow it."""
    recs = records(data)
    out = []
    for k, r in enumerate(recs):
        if r.op != OP_CHUNK:
            continue
        end = r.offset + 9 + r.length
        for nxt in recs[k + 1:]:
            if nxt.op != OP_MESSAGE_INDEX:
                break
            end = nxt.offset + 9 + nxt.length
        out.append((r.offset, end))
    return out


def record_out_of_place(data: bytes, rng: np.random.Generator) -> tuple[bytes, bool]:
    """A copy of a summary-section record (a chunk, attachment or metadata index, the statistics, a
    summary offset, the DataEnd) inserted in front of a chunk: the records after it must still be read."""
    recs = records(data)
    movable = [r for r in recs if r.op in OUT_OF_PLACE_OPS]
    rec = movable[int(rng.integers(len(movable)))]
    blob = data[rec.offset:rec.offset + 9 + rec.length]
    at = _chunk_blocks(data)[int(rng.integers(len(_chunk_blocks(data))))][0]
    return data[:at] + blob + data[at:], False


def chunks_reordered(data: bytes, rng: np.random.Generator) -> tuple[bytes, bool]:
    """Two chunks (with their message indexes) swapped, the data section's CRC recomputed: a file
    consistent with itself but for its summary's offsets, whose messages go back in time."""
    blocks = _chunk_blocks(data)
    if len(blocks) < 2:
        raise ValueError("one chunk")
    i, j = sorted(int(x) for x in rng.choice(len(blocks), 2, replace=False))
    (a0, a1), (b0, b1) = blocks[i], blocks[j]
    out = data[:a0] + data[b0:b1] + data[a1:b0] + data[a0:a1] + data[b1:]
    return _fix_data_crc(out), True


def chunk_duplicated(data: bytes, rng: np.random.Generator) -> tuple[bytes, bool]:
    """A chunk (with its message indexes) copied in after another one, the data CRC recomputed."""
    blocks = _chunk_blocks(data)
    a0, a1 = blocks[int(rng.integers(len(blocks)))]
    at = blocks[int(rng.integers(len(blocks)))][1]
    return _fix_data_crc(data[:at] + data[a0:a1] + data[at:]), True


def huge_value(data: bytes, rng: np.random.Generator) -> tuple[bytes, bool]:
    """A time or a size in an otherwise valid record set to a huge value, every CRC recomputed: a
    message's log time (>= 2^63 ns), a chunk's start or end time, a statistics count."""
    huge = [2**63, 2**63 + int(rng.integers(1, 2**32)), 2**64 - 1, 2**62 + int(rng.integers(2**32))][int(rng.integers(4))]
    which = int(rng.integers(3))
    chunks = [r for r in records(data) if r.op == OP_CHUNK]
    if which == 0:  # a message's log time, inside a chunk
        import zstandard

        rec = chunks[int(rng.integers(len(chunks)))]
        h = chunk_header(data, rec)
        (size,) = struct.unpack_from("<Q", data, h["uncompressed_size"])
        (n,) = struct.unpack_from("<Q", data, h["records_len"])
        inner = bytearray(zstandard.ZstdDecompressor().decompress(data[h["records"]:h["records"] + n],
                                                                  max_output_size=size))
        spots, pos = [], 0
        while pos + 9 <= len(inner):
            op = inner[pos]
            (length,) = struct.unpack_from("<Q", inner, pos + 1)
            if op == 0x05:
                spots.append(pos)
            pos += 9 + length
        at = spots[int(rng.integers(len(spots)))]
        struct.pack_into("<Q", inner, at + 9 + 6, huge)  # after the channel id (2) and the sequence (4)
        return _fix_data_crc(_rewrite_chunk(data, rec, bytes(inner), crc=True)), True
    out = bytearray(data)
    if which == 1:
        rec = chunks[int(rng.integers(len(chunks)))]
        h = chunk_header(data, rec)
        struct.pack_into("<Q", out, h["start_time" if rng.integers(2) else "end_time"], huge)
        return _fix_data_crc(bytes(out)), True
    stats = [r for r in records(data) if r.op == 0x0B]
    if not stats:
        raise ValueError("no statistics")
    struct.pack_into("<Q", out, stats[0].offset + 9, huge)  # the message count (the summary CRC now fails)
    return bytes(out), False


MUTATIONS: dict[str, Mutation] = {
    "bit_flips": bit_flips, "record_length": record_length, "chunk_length": chunk_length, "chunk_field": chunk_field,
    "chunk_inner": chunk_inner, "zeroed_range": zeroed_range, "duplicated_range": duplicated_range,
    "truncation": truncation, "record_out_of_place": record_out_of_place, "chunks_reordered": chunks_reordered,
    "chunk_duplicated": chunk_duplicated, "huge_value": huge_value,
}


def mutant(data: bytes, seed: int, index: int) -> tuple[str, bytes, bool]:
    """Mutant `index` of the corpus of `seed`: its operations, bytes, and whether it is consistent."""
    rng = np.random.default_rng([seed, index])
    names = list(MUTATIONS)
    ops = [names[int(rng.integers(len(names)))] for _ in range(1 if rng.random() < 0.8 else 2)]
    out, consistent = data, False
    for k, op in enumerate(ops):
        try:
            out, c = MUTATIONS[op](out, rng)
        except Exception:  # a second operation on a file the first one broke (no chunk left, ...)
            ops[k] = "bit_flips"
            out, c = bit_flips(out, rng)
        consistent = consistent or c
    return "+".join(ops), out, consistent


# --- running ----------------------------------------------------------------------------------------
def table_digest(tables: Iterable[Any]) -> str:
    """sha256 of tables' schemas and values (None for an absent table)."""
    h = hashlib.sha256()
    for t in tables:
        if t is None:
            h.update(b"none")
            continue
        h.update(str(t.schema).encode())
        for col in t.columns:
            h.update(repr(col.to_pylist()).encode())
    return h.hexdigest()


def _extract_in_child(path: Path, out: Path, schema: Path | None = None) -> None:
    """Extract `path` (and, as ``inspect --strict`` does, read and decode every message; with a
    `schema`, replay the extraction through ``detect --initial``), writing what happened to `out`."""
    from pipeline.errors import BodySchemaError
    from pipeline.stages.extract import extract

    r = None
    try:
        r = extract(path)
        s = r.summary
        result = {"status": "ok", "digest": table_digest([r.observations, r.actions, r.markers]),
                  "damage": s.damage.total, "truncated": s.truncated, "skipped": s.damage.skipped,
                  "chunks_skipped": s.damage.chunks_skipped, "steps": s.steps,
                  "invalid": sum(s.damage.invalid.values()),
                  "implausible": sum(n for k, n in s.damage.invalid.items() if k.startswith("implausible"))}
    except BodySchemaError as exc:
        text = str(exc)
        result = {"status": "error", "message": text[:300], "lines": len(text.splitlines())}
    except MemoryError:
        result = {"status": "blowup"}
    except BaseException:
        result = {"status": "traceback", "traceback": traceback.format_exc()[-3000:]}
    if result["status"] in ("ok", "error"):
        result.update(_inspect_strict(path))
    if result["status"] == "ok" and schema is not None and r is not None:
        result.update(_detect(r, out.with_suffix(".run"), schema))
    out.write_text(json.dumps(result))


def _inspect_strict(path: Path) -> dict[str, Any]:
    """``inspect --strict``'s pass: whether it finds damage (None: a one-line error), or its failure."""
    from pipeline.cli.inspect import strict_topics
    from pipeline.errors import BodySchemaError
    from pipeline.io.logs import open_log

    try:
        reader = open_log(path)
        reader.header()
        invalid: dict[str, int] = {}
        strict_topics(reader, invalid, [])
        return {"inspect_damage": bool(reader.damage.total or reader.truncated or invalid)}
    except BodySchemaError as exc:
        return {"inspect_damage": None} if len(str(exc).splitlines()) == 1 else \
            {"status": "traceback", "traceback": "inspect: a multi-line error: " + str(exc)[:300]}
    except MemoryError:
        return {"status": "blowup"}
    except BaseException:
        return {"status": "traceback", "traceback": "inspect: " + traceback.format_exc()[-3000:]}


def _detect(r: Any, work: Path, schema: Path) -> dict[str, Any]:
    """``detect --initial SCHEMA`` on a mutant's extraction: a one-line error or a run, never a traceback."""
    from pipeline.errors import BodySchemaError
    from pipeline.io.extracted import write_extracted
    from pipeline.monitor import MonitorParams
    from pipeline.stages.detect import run_detect

    try:
        write_extracted(r, work / "x")
        run_detect(work / "x", work / "run", MonitorParams(), cache_root=work / "cache", initial=schema)
        return {"detect": "ok"}
    except BodySchemaError as exc:
        if len(str(exc).splitlines()) != 1:
            return {"status": "traceback", "traceback": "detect: a multi-line error: " + str(exc)[:300]}
        return {"detect": "error"}
    except MemoryError:
        return {"status": "blowup"}
    except BaseException:
        return {"status": "traceback", "traceback": "detect: " + traceback.format_exc()[-3000:]}


def _vm_bytes() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmSize:"):
            return int(line.split()[1]) * 1024
    return 0


@dataclass
class Outcome:
    index: int
    log: str
    ops: str
    kind: str
    detail: str = ""
    seconds: float = 0.0
    chunks_skipped: int = 0
    detected: bool = False  # also replayed through detect
    disagree: bool = False  # extract found damage and inspect --strict did not, or the other way


@dataclass
class Report:
    outcomes: list[Outcome] = field(default_factory=list)

    def counts(self) -> Counter[str]:
        return Counter(o.kind for o in self.outcomes)

    def failures(self) -> list[Outcome]:
        return [o for o in self.outcomes if o.kind in FAILURES]

    def figures(self) -> dict[str, int]:
        c = self.counts()
        ok = [o for o in self.outcomes if o.kind in ("identical", "damaged", "hostile", "flagged")]
        return {"mutants": len(self.outcomes), "successes": len(ok),
                "identical successes": c["identical"], "successes reporting damage": c["damaged"],
                "skipped-chunk successes": sum(1 for o in ok if o.chunks_skipped > 0),
                "self-consistent hostile successes": c["hostile"], "clean errors": c["error"],
                "replayed by detect": sum(1 for o in self.outcomes if o.detected),
                "bag changes flagged by the semantic guards": c["flagged"],
                "bag changes no checksum can catch": c[UNFLAGGED],
                "extract and inspect --strict disagree": sum(1 for o in self.outcomes if o.disagree),
                **{k: c[k] for k in FAILURES}}


def _schema_of(r: Any, out: Path) -> Path:
    """The body schema learned from an original's extraction (fit, select): detect's --initial."""
    from pipeline.io.extracted import write_extracted
    from pipeline.learn.candidates import FitParams
    from pipeline.stages.fit import run_fit
    from pipeline.stages.select import run_select

    write_extracted(r, out / "x")
    run_fit(out / "x", out / "fit", FitParams(), force=True)
    run_select(out / "fit")
    return out / "fit"


def run_corpus(originals: dict[str, Any], plan: Sequence[tuple[str, int]], *, seed: int, workdir: Path,
               jobs: int = 2, cpu_limit_s: int = 20, wall_limit_s: float = 300.0, memory_budget: int = 1 << 30,
               progress: Callable[[int], None] | None = None, detect_every: int = 0,
               bags_from: str = "fast60", budget_s: float | None = None) -> Report:
    """Extract every mutant of `plan` ((log name, mutant index) pairs) in forked children, `jobs` at
    a time, each limited to `cpu_limit_s` of CPU time (a hang: its CPU time, not the wall clock, so
    that a busy machine is not a hang), `wall_limit_s` of wall time (a hang that waits rather than
    computes) and its parent's address space plus `memory_budget` (a blow-up)."""
    from pipeline.stages.extract import extract
    from tests.pipeline.io import fuzz_bags as FB

    workdir.mkdir(parents=True, exist_ok=True)
    reference = {}
    schemas: dict[str, Path] = {}
    for name, data in originals.items():
        if isinstance(data, dict):
            p = FB.write_bag(workdir, name, data)
        else:
            p = workdir / f"{name}.mcap"
            p.write_bytes(data)
        r = extract(p)
        reference[name] = table_digest([r.observations, r.actions, r.markers])
        if detect_every and not isinstance(data, dict):
            schemas[name] = _schema_of(r, workdir / f"schema-{name}")
    for name in originals:  # a bag is made from a log of the corpus: that log's schema
        if name not in schemas and bags_from in schemas:
            schemas[name] = schemas[bags_from]
    limit = _vm_bytes() + memory_budget
    report = Report()
    running: dict[int, tuple[int, str, str, bool, Path, float, Path]] = {}
    queue = list(plan)
    sys.stdout.flush()
    sys.stderr.flush()

    def reap(pid: int, status: int | None) -> None:
        index, name, ops, consistent, res, t0, path = running.pop(pid)
        seconds = time.monotonic() - t0
        chunks = 0
        detected = disagree = False
        if status is None:
            kind, detail = "hang", f"no result after {wall_limit_s:.0f} s of wall time"
        elif os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGXCPU:
            kind, detail = "hang", f"more than {cpu_limit_s} s of CPU time"
        elif os.WIFSIGNALED(status):
            kind, detail = "blowup", f"killed by signal {os.WTERMSIG(status)}"
        elif not res.exists():
            kind, detail = "traceback", "the child exited without a result"
        else:
            r = json.loads(res.read_text())
            chunks = int(r.get("chunks_skipped", 0))
            detected = "detect" in r
            reported = bool(r.get("damage") or r.get("truncated"))
            # inspect --strict reads every topic, extract only its own: only damage extract saw and inspect did not
            disagree = r["status"] == "ok" and r.get("inspect_damage") is not None and reported and \
                bool(r["inspect_damage"]) != reported
            if r["status"] == "ok":
                if r["digest"] == reference[name]:
                    kind, detail = "identical", ""
                elif r.get("implausible") and not reported and isinstance(originals[name], dict):
                    kind, detail = "flagged", f"the semantic guards dropped {r['implausible']} value(s)"
                elif reported or r.get("skipped") or r.get("invalid"):
                    kind, detail = "damaged", f"damage {r['damage']}, skipped {r.get('skipped')}, truncated " \
                                              f"{r['truncated']}"
                elif consistent:
                    kind, detail = "hostile", "a self-consistent file with other content"
                elif isinstance(originals[name], dict):  # no checksum can tell: counted, not a failure
                    kind, detail = "unflagged", "the tables differ and the bag has no checksum that says so"
                else:
                    kind, detail = "silent", "the tables differ and no damage was reported"
            elif r["status"] == "error":
                kind, detail = ("error", r["message"]) if r["lines"] == 1 else ("traceback", "a multi-line error: "
                                                                                 + r["message"])
            else:
                kind, detail = r["status"], r.get("traceback", "")
        res.unlink(missing_ok=True)
        FB.remove_bag(path)
        shutil.rmtree(res.with_suffix(".run"), ignore_errors=True)
        report.outcomes.append(Outcome(index, name, ops, kind, detail, seconds,
                                       chunks if kind in ("identical", "damaged", "hostile", "flagged") else 0,
                                       detected=detected, disagree=disagree))
        if progress is not None:
            progress(1)

    started = time.monotonic()
    while queue or running:
        if budget_s is not None and time.monotonic() - started > budget_s:
            queue.clear()  # out of time: the mutants started finish, the rest are not run (the figures say how many)
        while queue and len(running) < jobs:
            name, index = queue.pop(0)
            if isinstance(originals[name], dict):
                ops, files = FB.bag_mutant(originals[name], seed, index)
                path, consistent = FB.write_bag(workdir, f"m{index}-{name}", files), False
            else:
                ops, data, consistent = mutant(originals[name], seed, index)
                path = workdir / f"m{index}-{name}.mcap"
                path.write_bytes(data)
            res = workdir / f"m{index}-{name}.json"
            schema = schemas.get(name) if detect_every and index % detect_every == 0 else None
            pid = os.fork()
            if pid == 0:  # the child: limited, extracts, writes its result, exits without cleanup
                code = 0
                try:
                    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
                    resource.setrlimit(resource.RLIMIT_CPU, (cpu_limit_s, cpu_limit_s + 5))
                    _extract_in_child(path, res, schema)
                except BaseException:
                    code = 3
                os._exit(code)
            running[pid] = (index, name, ops, consistent, res, time.monotonic(), path)
        time.sleep(0.002)
        for pid in list(running):
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                reap(pid, status)
            elif time.monotonic() - running[pid][5] > wall_limit_s:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
                reap(pid, None)
    report.outcomes.sort(key=lambda o: (o.log, o.index))
    return report


def make_logs(directory: Path) -> dict[str, bytes]:
    """The corpus' originals: a 60-step and a 150-step fast-mode log and a 30-step rendered one."""
    from recorder.babble import ObserveMode
    from tests.helpers import record_log

    directory.mkdir(parents=True, exist_ok=True)
    specs = {"fast60": dict(steps=60, seed=11, noise_mm=5.0, noise_deg=1.0, dropout=0.2),
             "fast150": dict(steps=150, seed=12, noise_mm=5.0, noise_deg=1.0, dropout=0.2),
             "rendered30": dict(steps=30, seed=13, observe=ObserveMode.CAMERA)}
    out = {}
    for name, spec in specs.items():
        path = directory / f"{name}.mcap"
        if not path.exists():
            record_log(path, teleport=True, **spec)  # type: ignore[arg-type]
        out[name] = path.read_bytes()
    return out


def corpus_plan(n: int, shares: dict[str, float]) -> list[tuple[str, int]]:
    """`n` (log, index) pairs split by `shares`, interleaved."""
    counts = {k: int(round(n * v)) for k, v in shares.items()}
    counts[next(iter(counts))] += n - sum(counts.values())
    plan = [(k, i) for k, c in counts.items() for i in range(c)]
    plan.sort(key=lambda p: (p[1] / max(counts[p[0]], 1), p[0]))
    return plan


SHARES = {"fast60": 0.75, "fast150": 0.20, "rendered30": 0.05}  # a rendered mutant costs ten fast ones
BAG_SHARES = {"bag1": 0.5, "bag2": 0.5}  # bags of fast60: a ROS 1 .bag, a rosbag2 (SQLite) directory


def _without_logs(args: Sequence[str]) -> list[str]:
    """The command's arguments without ``--logs DIR`` (a place on this machine, not part of the recipe)."""
    out, skip = [], False
    for a in args:
        if skip:
            skip = False
        elif a == "--logs":
            skip = True
        elif not a.startswith("--logs="):
            out.append(a)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mutants", type=int, default=10000, help="MCAP mutants.")
    ap.add_argument("--bag-mutants", type=int, default=2000, help="Bag mutants (half ROS 1, half rosbag2).")
    ap.add_argument("--budget-min", type=float, default=None,
                    help="Stop starting mutants after this many minutes (on a busy machine); the figures say how many ran.")
    ap.add_argument("--detect-every", type=int, default=20,
                    help="Also replay every N-th mutant's extraction through detect --initial (0: never).")
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--logs", type=Path, default=Path(tempfile.gettempdir()) / "bodyschema-fuzz-logs",
                    help="Where the original logs are recorded (and reused).")
    ap.add_argument("--json", type=Path, default=None, help="Write the figures and failures here.")
    args = ap.parse_args(argv)
    t0 = time.monotonic()
    from tests.pipeline.io.fuzz_bags import make_bags

    originals: dict[str, Any] = dict(make_logs(args.logs))
    originals.update(make_bags(args.logs / "fast60.mcap", args.logs / "bags"))
    plan = corpus_plan(args.mutants, SHARES) + (corpus_plan(args.bag_mutants, BAG_SHARES) if args.bag_mutants else [])
    total = Counter(name for name, _ in plan)
    plan.sort(key=lambda p: (p[1] / total[p[0]], p[0]))  # bags interleaved: a run stopped early has some of each
    done = [0]

    def tick(n: int) -> None:
        done[0] += n
        if done[0] % 50 == 0:
            print(f"  {done[0]}/{len(plan)} mutants, {time.monotonic() - t0:.0f} s", file=sys.stderr, flush=True)

    with tempfile.TemporaryDirectory(prefix="bodyschema-fuzz-") as tmp:
        report = run_corpus(originals, plan, seed=args.seed, workdir=Path(tmp), jobs=args.jobs, progress=tick,
                            detect_every=args.detect_every,
                            budget_s=None if args.budget_min is None else 60 * args.budget_min)
    asked = Counter("bag" if name.startswith("bag") else "mcap" for name, _ in plan)
    ran = Counter("bag" if o.log.startswith("bag") else "mcap" for o in report.outcomes)
    figures = report.figures()
    seconds = time.monotonic() - t0
    n_bags = ran["bag"]
    ran_all = f"{ran['mcap']} MCAP and {n_bags} bag mutants" + (
        "" if ran == asked else f" (of {asked['mcap']} and {asked['bag']} asked for: the time budget ended the run)")
    print(f"fuzz: {ran_all} of {', '.join(originals)} (seed {args.seed}) in {seconds:.0f} s")
    for k, v in figures.items():
        print(f"  {k:28s} {v}")
    by_op = Counter(o.ops.split("+")[0] for o in report.outcomes)
    print("  by first operation: " + ", ".join(f"{k} {v}" for k, v in sorted(by_op.items())))
    errors = Counter(o.detail.split(":")[-1].strip()[:60] for o in report.outcomes if o.kind == "error")
    print("  commonest clean errors: " + "; ".join(f"{v}x {k}" for k, v in errors.most_common(5)))
    for o in [o for o in report.outcomes if o.disagree][:10]:
        print(f"  disagreement {o.log} #{o.index} ({o.ops}): extract {o.kind}, {o.detail[-200:]}")
    for o in report.failures()[:20]:
        print(f"  FAILURE {o.kind} {o.log} #{o.index} ({o.ops}): {o.detail[-400:]}")
    if args.json is not None:  # a benchmark result (docs/results/fuzz.json for the results page)
        from pipeline.io.benchmarks import write_benchmark

        failures = report.failures()
        write_benchmark(
            args.json, name="fuzz",
            title="Mutation fuzzer: damaged logs and bags through `pipeline extract`, `inspect --strict` and `detect`",
            script="-m tests.pipeline.io.fuzz", columns=["outcome", "mutants"],
            rows=[[k, v] for k, v in figures.items()],
            notes=[f"{ran_all} of {', '.join(originals)} (seed {args.seed}) "
                   f"in {seconds:.0f} s on {args.jobs} process(es), every one extracted and read as inspect --strict "
                   f"does, every {args.detect_every}th also replayed by detect --initial; a failure is a traceback, a "
                   "hang, a memory blow-up or an MCAP success whose tables differ from the original's without a "
                   "damage count or dropped invalid content; a bag's changed tables without one are either flagged "
                   "by the semantic guards (implausible values dropped) or counted as what no checksum can catch",
                   "by first operation: " + ", ".join(f"{k} {v}" for k, v in sorted(by_op.items())),
                   *[f"failure: {o.kind} {o.log} #{o.index} ({o.ops}): {o.detail[-200:]}" for o in failures[:10]]],
            argv=_without_logs(sys.argv[1:] if argv is None else argv),
            figures={"mutants": len(report.outcomes), "mcap_mutants": ran["mcap"], "bag_mutants": n_bags,
                     "mcap_mutants_asked": asked["mcap"], "bag_mutants_asked": asked["bag"],
                     "failures": len(failures), "unflagged_bag_changes": figures["bag changes no checksum can catch"],
                     "flagged_bag_changes": figures["bag changes flagged by the semantic guards"],
                     "seconds": round(seconds, 1)})
    return 1 if report.failures() else 0


if __name__ == "__main__":
    sys.exit(main())
