"""A mutation fuzzer for `pipeline extract`: damaged copies of small valid logs, each extracted in a
forked child with a timeout and an address-space limit.

Each mutant is made by seeded operations on the bytes of a valid log (`MUTATIONS`): bit flips, a
record's or a chunk's length field, a field inside a chunk's header, a field or bytes inside a
chunk's records (recompressed, its CRC kept or recomputed), zeroed and duplicated ranges, cuts.
The outcome of one mutant (`Outcome.kind`):

- ``identical``: extract succeeded and the tables equal the original's (damage reported or not);
- ``damaged``: it succeeded with other tables and its summary reports damage (or a cut file);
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
    else:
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


MUTATIONS: dict[str, Mutation] = {
    "bit_flips": bit_flips, "record_length": record_length, "chunk_length": chunk_length, "chunk_field": chunk_field,
    "chunk_inner": chunk_inner, "zeroed_range": zeroed_range, "duplicated_range": duplicated_range,
    "truncation": truncation,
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


def _extract_in_child(path: Path, out: Path) -> None:
    from pipeline.errors import BodySchemaError
    from pipeline.stages.extract import extract

    try:
        r = extract(path)
        s = r.summary
        result = {"status": "ok", "digest": table_digest([r.observations, r.actions, r.markers]),
                  "damage": s.damage.total, "truncated": s.truncated, "skipped": s.damage.skipped,
                  "chunks_skipped": s.damage.chunks_skipped, "steps": s.steps}
    except BodySchemaError as exc:
        text = str(exc)
        result = {"status": "error", "message": text[:300], "lines": len(text.splitlines())}
    except MemoryError:
        result = {"status": "blowup"}
    except BaseException:
        result = {"status": "traceback", "traceback": traceback.format_exc()[-3000:]}
    out.write_text(json.dumps(result))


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


@dataclass
class Report:
    outcomes: list[Outcome] = field(default_factory=list)

    def counts(self) -> Counter[str]:
        return Counter(o.kind for o in self.outcomes)

    def failures(self) -> list[Outcome]:
        return [o for o in self.outcomes if o.kind in FAILURES]

    def figures(self) -> dict[str, int]:
        c = self.counts()
        ok = [o for o in self.outcomes if o.kind in ("identical", "damaged", "hostile")]
        return {"mutants": len(self.outcomes), "successes": len(ok),
                "identical successes": c["identical"], "successes reporting damage": c["damaged"],
                "skipped-chunk successes": sum(1 for o in ok if o.chunks_skipped > 0),
                "self-consistent hostile successes": c["hostile"], "clean errors": c["error"],
                **{k: c[k] for k in FAILURES}}


def run_corpus(originals: dict[str, bytes], plan: Sequence[tuple[str, int]], *, seed: int, workdir: Path,
               jobs: int = 2, cpu_limit_s: int = 20, wall_limit_s: float = 300.0, memory_budget: int = 1 << 30,
               progress: Callable[[int], None] | None = None) -> Report:
    """Extract every mutant of `plan` ((log name, mutant index) pairs) in forked children, `jobs` at
    a time, each limited to `cpu_limit_s` of CPU time (a hang: its CPU time, not the wall clock, so
    that a busy machine is not a hang), `wall_limit_s` of wall time (a hang that waits rather than
    computes) and its parent's address space plus `memory_budget` (a blow-up)."""
    from pipeline.stages.extract import extract

    workdir.mkdir(parents=True, exist_ok=True)
    reference = {}
    for name, data in originals.items():
        p = workdir / f"{name}.mcap"
        p.write_bytes(data)
        r = extract(p)
        reference[name] = table_digest([r.observations, r.actions, r.markers])
    limit = _vm_bytes() + memory_budget
    report = Report()
    running: dict[int, tuple[int, str, str, bool, Path, float]] = {}
    queue = list(plan)
    sys.stdout.flush()
    sys.stderr.flush()

    def reap(pid: int, status: int | None) -> None:
        index, name, ops, consistent, res, t0 = running.pop(pid)
        seconds = time.monotonic() - t0
        chunks = 0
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
            if r["status"] == "ok":
                if r["digest"] == reference[name]:
                    kind, detail = "identical", ""
                elif r["damage"] or r["truncated"]:
                    kind, detail = "damaged", f"damage {r['damage']}, truncated {r['truncated']}"
                elif consistent:
                    kind, detail = "hostile", "a self-consistent file with other content"
                else:
                    kind, detail = "silent", "the tables differ and no damage was reported"
            elif r["status"] == "error":
                kind, detail = ("error", r["message"]) if r["lines"] == 1 else ("traceback", "a multi-line error: "
                                                                                 + r["message"])
            else:
                kind, detail = r["status"], r.get("traceback", "")
        res.unlink(missing_ok=True)
        (workdir / f"m{index}-{name}.mcap").unlink(missing_ok=True)
        report.outcomes.append(Outcome(index, name, ops, kind, detail, seconds,
                                       chunks if kind in ("identical", "damaged", "hostile") else 0))
        if progress is not None:
            progress(1)

    while queue or running:
        while queue and len(running) < jobs:
            name, index = queue.pop(0)
            ops, data, consistent = mutant(originals[name], seed, index)
            path = workdir / f"m{index}-{name}.mcap"
            path.write_bytes(data)
            res = workdir / f"m{index}-{name}.json"
            pid = os.fork()
            if pid == 0:  # the child: limited, extracts, writes its result, exits without cleanup
                code = 0
                try:
                    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
                    resource.setrlimit(resource.RLIMIT_CPU, (cpu_limit_s, cpu_limit_s + 5))
                    _extract_in_child(path, res)
                except BaseException:
                    code = 3
                os._exit(code)
            running[pid] = (index, name, ops, consistent, res, time.monotonic())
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mutants", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--logs", type=Path, default=Path(tempfile.gettempdir()) / "bodyschema-fuzz-logs",
                    help="Where the original logs are recorded (and reused).")
    ap.add_argument("--json", type=Path, default=None, help="Write the figures and failures here.")
    args = ap.parse_args(argv)
    t0 = time.monotonic()
    originals = make_logs(args.logs)
    plan = corpus_plan(args.mutants, SHARES)
    done = [0]

    def tick(n: int) -> None:
        done[0] += n
        if done[0] % 500 == 0:
            print(f"  {done[0]}/{len(plan)} mutants, {time.monotonic() - t0:.0f} s", file=sys.stderr, flush=True)

    with tempfile.TemporaryDirectory(prefix="bodyschema-fuzz-") as tmp:
        report = run_corpus(originals, plan, seed=args.seed, workdir=Path(tmp), jobs=args.jobs, progress=tick)
    figures = report.figures()
    seconds = time.monotonic() - t0
    print(f"fuzz: {len(plan)} mutants of {', '.join(originals)} (seed {args.seed}) in {seconds:.0f} s")
    for k, v in figures.items():
        print(f"  {k:28s} {v}")
    by_op = Counter(o.ops.split("+")[0] for o in report.outcomes)
    print("  by first operation: " + ", ".join(f"{k} {v}" for k, v in sorted(by_op.items())))
    errors = Counter(o.detail.split(":")[-1].strip()[:60] for o in report.outcomes if o.kind == "error")
    print("  commonest clean errors: " + "; ".join(f"{v}x {k}" for k, v in errors.most_common(5)))
    for o in report.failures()[:20]:
        print(f"  FAILURE {o.kind} {o.log} #{o.index} ({o.ops}): {o.detail[-400:]}")
    if args.json is not None:  # a benchmark result (docs/results/fuzz.json for the results page)
        from pipeline.io.benchmarks import write_benchmark

        failures = report.failures()
        write_benchmark(
            args.json, name="fuzz", title="Mutation fuzzer: damaged logs through `pipeline extract`",
            script="-m tests.pipeline.io.fuzz", columns=["outcome", "mutants"],
            rows=[[k, v] for k, v in figures.items()],
            notes=[f"{len(plan)} mutants of {', '.join(originals)} (seed {args.seed}) in {seconds:.0f} s on "
                   f"{args.jobs} process(es); a failure is a traceback, a hang, a memory blow-up or a success "
                   "whose tables differ from the original's without a damage count",
                   "by first operation: " + ", ".join(f"{k} {v}" for k, v in sorted(by_op.items())),
                   *[f"failure: {o.kind} {o.log} #{o.index} ({o.ops}): {o.detail[-200:]}" for o in failures[:10]]],
            figures={"mutants": len(plan), "failures": len(failures), "seconds": round(seconds, 1)})
    return 1 if report.failures() else 0


if __name__ == "__main__":
    sys.exit(main())
