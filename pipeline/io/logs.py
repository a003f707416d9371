"""Reading and writing babbling logs: MCAP files with ROS 2 (CDR) messages of standard types.

The log contract (documented in the README) lives here, so that the recorder that writes logs and
the stages that read them agree by construction.
"""
from __future__ import annotations

import io
import os
import stat
import struct
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager, redirect_stderr
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import IO, Any, cast

from mcap.records import Schema
from mcap.well_known import SchemaEncoding
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2.decoder import DecoderFactory

from pipeline.errors import LogFormatError, OutputError
from pipeline.io import cdr
from pipeline.io import mcap_records as R
from pipeline.io.contracts import LogGap, LogHeader, LogMessage

#: the last time (ns) a log may hold: times are signed 64-bit integers in every table (MCAP's are unsigned)
MAX_TIME_NS = 2**63 - 1


def stamp_from_ns(t_ns: int) -> dict[str, int]:
    """``builtin_interfaces/Time`` from integer nanoseconds."""
    return {"sec": int(t_ns // 1_000_000_000), "nanosec": int(t_ns % 1_000_000_000)}


def ns_from_stamp(stamp: Any) -> int:
    sec = stamp["sec"] if isinstance(stamp, dict) else stamp.sec
    nsec = stamp["nanosec"] if isinstance(stamp, dict) else stamp.nanosec
    return int(sec) * 1_000_000_000 + int(nsec)


def header(t_ns: int, frame_id: str = "") -> dict[str, Any]:
    return {"stamp": stamp_from_ns(t_ns), "frame_id": frame_id}




@cache
def msgdef(typename: str) -> str:
    """ROS 2 message definition text (with dependencies) of a standard type, from rosbags."""
    from rosbags.typesys import Stores, get_typestore

    text, _ = get_typestore(Stores.ROS2_HUMBLE).generate_msgdef(typename, ros_version=2)
    return text


# --- writing ----------------------------------------------------------------------------------
class LogWriter:
    """Writes a log in place, chunk by chunk, like ``ros2 bag record``.

    Metadata and attachments go first; every `flush` closes a chunk, so a recording killed
    mid-way leaves a file that `LogReader` reads up to the last complete chunk.
    """

    def __init__(self, path: str | os.PathLike[str], *, force: bool = False) -> None:
        self.path = Path(path)
        if self.path.exists() and not force:
            raise OutputError(f"{self.path} exists; pass --force to overwrite it")
        blocking = next((p for p in self.path.parents if p.exists() and not p.is_dir()), None)
        if blocking is not None:
            raise OutputError(f"cannot write {self.path}: {blocking} is a file, not a directory")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._stream: IO[bytes] = open(self.path, "wb")
        except OSError as exc:
            raise OutputError(f"cannot write {self.path}: {exc.strerror or exc}") from None
        # data CRCs too: with them a damaged attachment, metadata record or chunk header is found as well
        self._mcap = McapWriter(self._stream, chunk_size=64 * 1024 * 1024, compression=CompressionType.ZSTD,
                                enable_crcs=True, enable_data_crcs=True)
        self._failed = False
        with self._writing():
            self._mcap.start(profile="ros2", library="bodyschema recorder")
        self._schemas: dict[str, tuple[int, Callable[[Any], bytes]]] = {}
        self._channels: dict[str, int] = {}
        self._started_messages = False
        self._closed = False

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        if self._started_messages:
            raise RuntimeError("metadata must be written before the first message")
        with self._writing():
            self._mcap.add_metadata(name, {k: str(v) for k, v in data.items()})

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream") -> None:
        if self._started_messages:
            raise RuntimeError("attachments must be written before the first message")
        with self._writing():
            self._mcap.add_attachment(create_time=0, log_time=0, name=name, media_type=media_type, data=data)

    def write(self, topic: str, typename: str, message: dict[str, Any], t_ns: int) -> None:
        from mcap_ros2._dynamic import serialize_dynamic  # what mcap_ros2's own writer uses

        schema = self._schemas.get(typename)
        if schema is None:
            text = msgdef(typename)
            schema_id = self._mcap.register_schema(typename, SchemaEncoding.ROS2, text.encode())
            schema = (schema_id, serialize_dynamic(typename, text)[typename])
            self._schemas[typename] = schema
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._mcap.register_channel(topic=topic, message_encoding="cdr", schema_id=schema[0])
            self._channels[topic] = channel
        self._started_messages = True
        with self._writing():
            self._mcap.add_message(channel_id=channel, log_time=int(t_ns), publish_time=int(t_ns), sequence=0,
                                   data=schema[1](message))

    def flush(self) -> None:
        """Close the current chunk and push it to the file (where a reader following the log sees it)."""
        with self._writing():
            self._mcap.flush()
            self._stream.flush()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                if not self._failed:  # after a failed write the file is lost anyway: no summary to add
                    with self._writing():
                        self._mcap.finish()
            finally:
                try:
                    self._stream.close()
                except OSError:  # the write that failed has been reported; closing may fail the same way
                    pass

    @contextmanager
    def _writing(self) -> Iterator[None]:
        """A full disk (or any failing write) is one `OutputError` naming the log."""
        try:
            yield
        except OSError as exc:
            self._failed = True
            raise OutputError(f"cannot write {self.path}: {exc.strerror or exc}") from None

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- reading ----------------------------------------------------------------------------------
@dataclass
class LogDamage:
    """What a pass over a log could not read (all zero for an intact log); see `DamageDoc`."""

    chunks_skipped: int = 0
    records_skipped: int = 0
    messages_skipped: int = 0  # undecodable messages of the topics read (CDR, unknown channel)
    bytes_skipped: int = 0
    truncated: bool = False
    data_crc: str = "absent"
    summary_section: str = "absent"
    topics: Counter[str] = field(default_factory=Counter)  # messages lost per topic, where known
    unknown_losses: int = 0  # skipped spans whose messages the file no longer tells
    out_of_place: int = 0  # records skipped because they stand where the format puts none
    unaccounted: int = 0  # message counts that disagree with the summary's statistics
    reasons: list[str] = field(default_factory=list)

    @property
    def total(self) -> int:
        return (self.chunks_skipped + self.records_skipped + self.messages_skipped + self.unaccounted
                + int(self.data_crc == "mismatch"))

    def note(self, reason: str) -> None:
        if len(self.reasons) < 20:
            self.reasons.append(reason)


def decoder_for(path: Path, factory: DecoderFactory, channel: R.ChannelRecord,
                schema: R.SchemaRecord | None) -> Callable[[bytes], Any]:
    """The decoder of a channel's messages (ours for the contract's standard types, else mcap_ros2's);
    a definition that does not parse is a `LogFormatError` naming the log `path`."""
    if schema is None:
        raise LogFormatError(f"{path}: topic {channel.topic} names schema {channel.schema_id}, which the log "
                             "does not hold (a damaged file?)")
    if channel.message_encoding == "cdr" and schema.encoding == SchemaEncoding.ROS2:
        fast = cdr.decoder_for(schema.name, schema.data)
        if fast is not None:
            return fast
    try:
        with redirect_stderr(io.StringIO()):  # its parser prints its complaint before raising
            decode = factory.decoder_for(channel.message_encoding,
                                         Schema(id=schema.id, name=schema.name, encoding=schema.encoding,
                                                data=schema.data))
    except Exception as exc:  # mcap_ros2's message-definition parser raises NameError, InvalidResourceName, ...
        raise LogFormatError(f"{path}: the message definition of topic {channel.topic} "
                             f"({schema.name[:60]}) does not parse ({type(exc).__name__}: "
                             f"{str(exc).splitlines()[0][:80] if str(exc) else ''})") from None
    if decode is None:
        raise LogFormatError(f"{path}: cannot decode topic {channel.topic} "
                             f"(encoding {channel.message_encoding!r}, schema {schema.name!r})")
    return cast(Callable[[bytes], Any], decode)


class LogReader:
    """Streams an MCAP log: header (metadata, attachments) and decoded messages.

    The file is not trusted (`pipeline.io.mcap_records`): a damaged chunk, record or message is
    skipped and counted in `damage` (of the last pass), never a traceback, an allocation the file
    asks for, or wrong data (CRCs are checked). A file cut off (a recording killed mid-way) reads
    up to its last complete chunk and sets `truncated`. Memory stays flat: one chunk at a time.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        _check_regular(self.path)
        with self._open() as f:
            magic = f.read(8)
        if magic != R.MAGIC:
            raise LogFormatError(f"{self.path} is not an MCAP file (bad magic bytes)")
        self.truncated = False
        self.damage = LogDamage()
        self._summary: tuple[R.Summary | None, str] | None = None

    def _open(self) -> IO[bytes]:
        try:
            return open(self.path, "rb")
        except OSError as exc:
            raise LogFormatError(f"cannot read {self.path}: {exc.strerror or exc}") from None

    def summary(self) -> R.Summary | None:
        """The summary section if it is consistent (else None; `damage.summary_section` says why)."""
        if self._summary is None:
            with self._open() as f:
                self._summary = R.summary_of(f)
        return self._summary[0]

    def _pass(self, f: IO[bytes]) -> R.Scan:
        summary = self.summary()
        assert self._summary is not None
        self.damage = LogDamage(summary_section=self._summary[1])
        return R.Scan(f, summary)

    def _finish(self, scan: R.Scan, channels: dict[int, R.ChannelRecord]) -> None:
        d, s = self.damage, scan.damage
        d.chunks_skipped += s.chunks_skipped
        d.records_skipped += s.records_skipped
        d.bytes_skipped += s.bytes_skipped
        d.truncated = s.truncated
        d.data_crc = s.data_crc
        d.unknown_losses += s.unknown_losses
        d.out_of_place += s.out_of_place
        d.unaccounted += s.unaccounted
        for cid, n in s.lost.items():
            d.topics[channels[cid].topic if cid in channels else f"(channel {cid})"] += n
        d.reasons[:0] = s.reasons
        self.truncated = s.truncated

    def header(self) -> LogHeader:
        """Metadata and attachments (written before the first chunk by our recorder); an attachment
        that is damaged is left out and named in ``damaged``."""
        out = LogHeader()
        with self._open() as f:
            scan = self._pass(f)
            for rec in scan.records(until_first_chunk=True):
                if isinstance(rec, R.MetadataRecord):
                    out.metadata.setdefault(rec.name, dict(rec.metadata))
                elif isinstance(rec, R.AttachmentRecord):
                    out.attachments.setdefault(rec.name, rec.data)
            self._finish(scan, {})
        summary = self.summary()
        for name in scan.damaged_attachments:
            out.damaged.setdefault(name, "damaged (its CRC does not match)")
        named = {a.name for a in summary.attachments} if summary is not None else set()
        for name in sorted(named - set(out.attachments)):
            out.damaged.setdefault(name, "damaged (it could not be read back)")
        if scan.damage.total and not out.damaged:
            out.damaged[""] = "the records before the first chunk are damaged"
        return out

    def stream(self, topics: Iterable[str] | None = None) -> Iterator[LogMessage | LogGap]:
        """The messages of `topics` (all if None) in file order, and a `LogGap` wherever messages
        were lost (a damaged chunk, an undecodable message); `damage` counts them."""
        wanted = None if topics is None else set(topics)
        summary = self.summary()
        schemas: dict[int, R.SchemaRecord] = dict(summary.schemas) if summary is not None else {}
        channels: dict[int, R.ChannelRecord] = dict(summary.channels) if summary is not None else {}
        decoders: dict[int, Callable[[bytes], Any]] = {}
        factory = DecoderFactory()
        with self._open() as f:
            scan = self._pass(f)
            try:
                for rec in scan.records():
                    if isinstance(rec, R.MessageRecord):
                        channel = channels.get(rec.channel_id)
                        if channel is None:
                            self._skip_message(f"(channel {rec.channel_id})", "a message on a channel the log never "
                                                                              "declared")
                            yield LogGap(None, "a message on an undeclared channel")
                            continue
                        if wanted is not None and channel.topic not in wanted:
                            continue
                        if rec.log_time > MAX_TIME_NS:
                            self._skip_message(channel.topic, f"a message's log time {rec.log_time} ns is beyond "
                                                              "the signed 64-bit range of the log's clock")
                            yield LogGap({channel.topic: 1}, "a message with an impossible log time")
                            continue
                        decode = decoders.get(channel.id)
                        if decode is None:
                            decode = self._decoder(factory, channel, schemas.get(channel.schema_id))
                            decoders[channel.id] = decode
                        try:
                            message = decode(rec.data)
                        except Exception as exc:  # a third-party decoder on untrusted bytes: any error is damage
                            self._skip_message(channel.topic, f"a message does not decode ({type(exc).__name__})")
                            yield LogGap({channel.topic: 1}, "an undecodable message")
                            continue
                        yield LogMessage(channel.topic, schemas[channel.schema_id].name, rec.log_time, message)
                    elif isinstance(rec, R.SchemaRecord):
                        schemas.setdefault(rec.id, rec)
                    elif isinstance(rec, R.ChannelRecord):
                        channels.setdefault(rec.id, rec)
                    elif isinstance(rec, R.Skipped):
                        lost = None if rec.lost is None else {
                            channels[c].topic if c in channels else f"(channel {c})": n for c, n in rec.lost.items()}
                        if lost is None or wanted is None or wanted & set(lost) or any(
                                t.startswith("(channel") for t in lost):
                            yield LogGap(lost, rec.reason)
            finally:
                self._finish(scan, channels)

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[LogMessage]:
        """The decoded messages of `topics` (all if None) in file order; what was lost is in `damage`."""
        for m in self.stream(topics):
            if isinstance(m, LogMessage):
                yield m

    def _skip_message(self, topic: str, reason: str) -> None:
        self.damage.messages_skipped += 1
        self.damage.topics[topic] += 1
        self.damage.note(f"{topic}: {reason}")

    def _decoder(self, factory: DecoderFactory, channel: R.ChannelRecord,
                 schema: R.SchemaRecord | None) -> Callable[[bytes], Any]:
        return decoder_for(self.path, factory, channel, schema)

    def topics(self) -> dict[str, tuple[str, int]]:
        """Topic -> (type, message count): from the summary section where it is consistent, else by
        reading the whole file (a truncated one has no summary)."""
        summary = self.summary()
        if summary is not None and summary.statistics is not None:
            counts = summary.statistics.channel_message_counts
            return {c.topic: (summary.schemas[c.schema_id].name if c.schema_id in summary.schemas else "",
                              int(counts.get(cid, 0))) for cid, c in summary.channels.items()}
        return self.scan_topics()

    def scan_topics(self) -> dict[str, tuple[str, int]]:
        """Topic -> (type, message count) by reading every chunk (each one checked; see `damage`)."""
        schemas: dict[int, str] = {}
        channels: dict[int, R.ChannelRecord] = {}
        counts: Counter[str] = Counter()
        with self._open() as f:
            scan = self._pass(f)
            for rec in scan.records():
                if isinstance(rec, R.SchemaRecord):
                    schemas.setdefault(rec.id, rec.name)
                elif isinstance(rec, R.ChannelRecord):
                    channels.setdefault(rec.id, rec)
                elif isinstance(rec, R.MessageRecord) and rec.channel_id in channels:
                    counts[channels[rec.channel_id].topic] += 1
            self._finish(scan, channels)
        return {c.topic: (schemas.get(c.schema_id, ""), counts[c.topic]) for c in channels.values()}


def _check_regular(path: Path) -> None:
    """A log must be a regular file (a FIFO or a device would never end)."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise LogFormatError(f"{path}: no such file") from None
    except OSError as exc:
        raise LogFormatError(f"cannot read {path}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(mode):
        raise LogFormatError(f"{path} is not a regular file (a pipe or a device?); expected a log")


class BagReader:
    """ROS 1 ``.bag`` files and ROS 2 bag directories, through rosbags' AnyReader.

    Same interface as `LogReader`; bags carry no attachments or recording metadata. rosbags reads
    the container; an error it raises while opening is one line, one while reading ends the pass
    (counted in `damage` like a cut file) and an undecodable message is skipped and counted.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.truncated = False
        self.damage = LogDamage()
        self._storage_problems = check_bag_files(self.path)

    @contextmanager
    def _open(self) -> Iterator[Any]:
        from rosbags.highlevel import AnyReader

        for problem in self._storage_problems:  # the pass's damage starts with what the storage check found
            self.damage.records_skipped += 1
            self.damage.note(problem)
        try:
            reader = AnyReader([self.path])
            reader.open()
        except Exception as exc:  # rosbags raises its own error types per format, and OSError
            raise LogFormatError(f"{self.path}: cannot open as a bag: {str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__}") from None
        try:
            yield reader
        finally:
            try:
                reader.close()
            except Exception:  # closing a damaged bag may fail again; nothing is left to do
                pass

    def header(self) -> LogHeader:
        return LogHeader()

    def topics(self) -> dict[str, tuple[str, int]]:
        with self._open() as reader:
            out: dict[str, tuple[str, int]] = {}
            for c in reader.connections:
                typ, n = out.get(c.topic, (c.msgtype, 0))
                out[c.topic] = (typ, n + int(c.msgcount or 0))
            return out

    def scan_topics(self) -> dict[str, tuple[str, int]]:
        """Topic -> (type, message count) by reading and decoding every message (see `damage`)."""
        out: dict[str, tuple[str, int]] = {}
        for m in self.stream():
            if isinstance(m, LogMessage):
                typ, n = out.get(m.topic, (m.typename, 0))
                out[m.topic] = (typ, n + 1)
        return out

    def stream(self, topics: Iterable[str] | None = None) -> Iterator[LogMessage | LogGap]:
        wanted = None if topics is None else set(topics)
        self.damage = LogDamage()
        self.truncated = False
        with self._open() as reader:
            if self.damage.records_skipped:
                yield LogGap(None, "the bag's storage is damaged")
            conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
            it = iter(reader.messages(connections=conns))
            read: Counter[int] = Counter()  # messages per connection, decoded or not
            while True:
                try:
                    conn, t_ns, raw = next(it)
                except StopIteration:
                    yield from self._check_counts(conns, read)
                    break
                except Exception as exc:  # a damaged bag: what was read so far stands
                    self.truncated = self.damage.truncated = True
                    self.damage.note(f"the bag cannot be read further ({type(exc).__name__})")
                    yield LogGap(None, "the bag cannot be read further")
                    break
                read[id(conn)] += 1
                if not 0 <= int(t_ns) <= MAX_TIME_NS:
                    self.damage.messages_skipped += 1
                    self.damage.topics[conn.topic] += 1
                    self.damage.note(f"{conn.topic}: a message's time {int(t_ns)} ns is outside 0 .. 2^63-1")
                    yield LogGap({conn.topic: 1}, "a message with an impossible time")
                    continue
                try:
                    message = reader.deserialize(raw, conn.msgtype)
                except Exception as exc:  # rosbags' deserialisers on untrusted bytes
                    self.damage.messages_skipped += 1
                    self.damage.topics[conn.topic] += 1
                    self.damage.note(f"{conn.topic}: a message does not decode ({type(exc).__name__})")
                    yield LogGap({conn.topic: 1}, "an undecodable message")
                    continue
                yield LogMessage(conn.topic, conn.msgtype, int(t_ns), message)

    def _check_counts(self, conns: list[Any], read: Counter[int]) -> Iterator[LogGap]:
        """The bag's own message counts (a ROS 1 bag's index and chunk info records, a rosbag2
        ``metadata.yaml``) against what was read: the index and the data disagree, which is damage;
        messages it counts that were not read are lost."""
        missing: dict[str, int] = {}
        for c in conns:
            stated = int(c.msgcount or 0)
            got = read.get(id(c), 0)
            if stated != got:
                self.damage.note(f"{c.topic}: the bag's index counts {stated} message(s), {got} were read")
                if stated > got:
                    missing[c.topic] = missing.get(c.topic, 0) + stated - got
        if missing or any(int(c.msgcount or 0) != read.get(id(c), 0) for c in conns):
            self.damage.unaccounted += 1
            self.damage.topics.update(missing)
            if missing:
                yield LogGap(missing, "messages the bag's index counts were not read")

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[LogMessage]:
        for m in self.stream(topics):
            if isinstance(m, LogMessage):
                yield m


#: how long a rosbag2 SQLite file may stay locked before reading it is given up (s)
SQLITE_TIMEOUT_S = 5.0


def check_bag_files(path: Path) -> list[str]:
    """A ROS 2 bag directory's storage files checked before rosbags opens them: ``metadata.yaml`` read
    with limits, every file it names (and every ``.db3``/``.mcap`` beside it) a regular file (a FIFO
    would never end: a one-line `LogFormatError`), each SQLite file opened read-only with a timeout
    and its integrity checked. Returns the problems that are damage rather than refusal (a failed
    integrity check), one line each. A ROS 1 ``.bag`` has nothing to check here."""
    from pipeline.errors import InputFileError
    from pipeline.io.files import read_yaml, regular_file

    path = Path(path)
    if not path.is_dir():
        return ros1_index_problems(path) if path.is_file() else []
    try:
        meta = read_yaml(path / "metadata.yaml", what="rosbag2 metadata.yaml", limit=4 << 20)
    except InputFileError as exc:
        raise LogFormatError(str(exc)) from None
    info = meta.get("rosbag2_bagfile_information") if isinstance(meta, dict) else None
    named = info.get("relative_file_paths") if isinstance(info, dict) else None
    names = [n for n in named if isinstance(n, str)] if isinstance(named, list) else []
    files = {path / n for n in names if "/" not in n and n not in ("", ".", "..")}
    files |= {p for p in path.iterdir() if p.suffix in (".db3", ".mcap")}
    problems = []
    for f in sorted(files):
        if not os.path.lexists(f):
            continue  # rosbags says which file is missing
        try:
            regular_file(f, "bag storage file")
        except InputFileError as exc:
            raise LogFormatError(str(exc)) from None
        if f.suffix == ".db3":
            problem = _sqlite_problem(f)
            if problem:
                problems.append(f"{f.name}: {problem}")
    return problems


def _ros1_fields(header: bytes) -> dict[str, bytes]:
    fields, k = {}, 0
    while k + 4 <= len(header):
        (n,) = struct.unpack_from("<I", header, k)
        field = header[k + 4:k + 4 + n]
        if n > len(header) - k - 4 or b"=" not in field:
            raise ValueError("a header field does not fit")
        name, _, value = field.partition(b"=")
        fields[name.decode("latin-1")] = value
        k += 4 + n
    return fields


def ros1_index_problems(path: Path, *, max_records: int = 10_000_000) -> list[str]:
    """A ROS 1 bag's chunk and index records checked against each other (rosbags trusts the index
    data records alone): every chunk info must point at a chunk and count, per connection, what the
    index data records after that chunk count; the bag header's connection and chunk counts must be
    the number of connection and chunk info records. Reads record headers only (chunks are skipped
    by their lengths). Returns the problems, one line each (at most a few)."""
    problems: list[str] = []
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if f.read(13) != b"#ROSBAG V2.0\n":
                return []
            pos = 13
            chunks: dict[int, Counter[int]] = {}  # chunk position -> messages per connection (index data)
            infos: list[tuple[int, dict[int, int]]] = []
            header: dict[str, bytes] | None = None
            n_conns = 0
            last_chunk: int | None = None
            for _ in range(max_records):
                if pos + 8 > size:
                    break
                f.seek(pos)
                (hlen,) = struct.unpack("<I", f.read(4))
                if hlen > min(size - pos - 8, 1 << 20):
                    return [f"byte {pos}: a ROS 1 record header of {hlen} bytes does not fit"]
                fields = _ros1_fields(f.read(hlen))
                (dlen,) = struct.unpack("<I", f.read(4))
                if dlen > size - pos - 8 - hlen:
                    return [f"byte {pos}: a ROS 1 record of {dlen} data bytes does not fit"]
                op = fields.get("op", b"\xff")[:1]
                if op == b"\x03":
                    header = fields
                elif op == b"\x05":
                    last_chunk = pos
                    chunks[pos] = Counter()
                elif op == b"\x04" and last_chunk is not None:
                    conn = struct.unpack("<I", fields.get("conn", b"\0\0\0\0")[:4].ljust(4, b"\0"))[0]
                    count = struct.unpack("<I", fields.get("count", b"\0\0\0\0")[:4].ljust(4, b"\0"))[0]
                    chunks[last_chunk][conn] += count
                elif op == b"\x07":
                    n_conns += 1
                elif op == b"\x06":
                    chunk_pos = struct.unpack("<Q", fields.get("chunk_pos", b"")[:8].ljust(8, b"\0"))[0]
                    f.seek(pos + 8 + hlen)
                    data = f.read(dlen)
                    entries = {int(c): int(n) for c, n in struct.iter_unpack("<II", data[:len(data) // 8 * 8])}
                    infos.append((chunk_pos, entries))
                pos += 8 + hlen + dlen
    except (OSError, ValueError, struct.error):
        return ["the ROS 1 index records cannot be read"]
    for chunk_pos, entries in infos:
        counted = chunks.get(chunk_pos)
        if counted is None:
            problems.append(f"a ROS 1 chunk info record points at byte {chunk_pos}, where no chunk starts")
        elif dict(counted) != {c: n for c, n in entries.items() if n}:
            problems.append(f"the ROS 1 chunk at byte {chunk_pos}: its chunk info and its index records count "
                            "different messages")
    if header is not None and infos:
        for key, found in (("conn_count", n_conns), ("chunk_count", len(infos))):
            value = header.get(key, b"")
            if len(value) == 4 and struct.unpack("<I", value)[0] != found:
                problems.append(f"the ROS 1 bag header's {key} is {struct.unpack('<I', value)[0]}, the bag holds "
                                f"{found}")
    return problems[:5]


def _sqlite_problem(path: Path) -> str | None:
    """Why a rosbag2 SQLite file is damaged (its integrity check's first complaint), None if sound."""
    import sqlite3

    try:
        con = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True, timeout=SQLITE_TIMEOUT_S)
    except sqlite3.Error as exc:
        raise LogFormatError(f"{path}: cannot open as SQLite ({str(exc)[:80]})") from None
    try:
        rows = con.execute("PRAGMA quick_check(3)").fetchall()
    except sqlite3.DatabaseError as exc:
        return f"SQLite: {str(exc)[:100]}"
    finally:
        con.close()
    first = str(rows[0][0]) if rows else "no answer"
    return None if first == "ok" else f"SQLite integrity check: {first[:100]}"


def open_log(path: str | os.PathLike[str]) -> LogReader | BagReader:
    """An MCAP file, a ROS 1 ``.bag`` or a ROS 2 bag directory, by content rather than name."""
    p = Path(path)
    if p.is_dir():
        if not (p / "metadata.yaml").is_file():
            raise LogFormatError(f"{p} is a directory but not a ROS 2 bag (no metadata.yaml)")
        return BagReader(p)
    _check_regular(p)
    try:
        with open(p, "rb") as f:
            head = f.read(13)
    except OSError as exc:
        raise LogFormatError(f"cannot read {p}: {exc.strerror or exc}") from None
    if head.startswith(b"\x89MCAP0\r\n"):
        return LogReader(p)
    if head.startswith(b"#ROSBAG V2.0"):
        return BagReader(p)
    raise LogFormatError(f"{p} is neither an MCAP file nor a ROS bag (unrecognised first bytes)")
