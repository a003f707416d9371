"""Reading and writing babbling logs: MCAP files with ROS 2 (CDR) messages of standard types.

The log contract (documented in the README) lives here, so that the recorder that writes logs and
the stages that read them agree by construction.
"""
from __future__ import annotations

import os
from collections.abc import Iterable, Iterator
from functools import cache
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer

from pipeline.errors import LogFormatError, OutputError
from pipeline.io.contracts import LogHeader, LogMessage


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
        self._ros = Ros2Writer(self._stream, chunk_size=64 * 1024 * 1024, compression=CompressionType.ZSTD)
        self._mcap: McapWriter = self._ros._writer
        self._schemas: dict[str, Schema] = {}
        self._started_messages = False
        self._closed = False

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        if self._started_messages:
            raise RuntimeError("metadata must be written before the first message")
        self._ros.add_metadata(name, {k: str(v) for k, v in data.items()})

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream") -> None:
        if self._started_messages:
            raise RuntimeError("attachments must be written before the first message")
        self._ros.add_attachment(create_time=0, log_time=0, name=name, media_type=media_type, data=data)

    def write(self, topic: str, typename: str, message: dict[str, Any], t_ns: int) -> None:
        schema = self._schemas.get(typename)
        if schema is None:
            schema = self._ros.register_msgdef(typename, msgdef(typename))
            self._schemas[typename] = schema
        self._started_messages = True
        self._ros.write_message(topic, schema, message, log_time=int(t_ns), publish_time=int(t_ns))

    def flush(self) -> None:
        """Close the current chunk and push it to the file."""
        self._mcap.flush()

    def close(self) -> None:
        if not self._closed:
            self._ros.finish()
            self._stream.close()
            self._closed = True

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- reading ----------------------------------------------------------------------------------
class LogReader:
    """Streams an MCAP log: header (metadata, attachments) and decoded messages.

    Reads files that were cut off (a recording killed mid-way): everything up to the last
    complete chunk is returned and `truncated` is set.  Memory stays flat: one chunk at a time.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise LogFormatError(f"{self.path}: no such file")
        with open(self.path, "rb") as f:
            magic = f.read(8)
        if magic != b"\x89MCAP0\r\n":
            raise LogFormatError(f"{self.path} is not an MCAP file (bad magic bytes)")
        self.truncated = False
        self._decoders = DecoderFactory()

    def _records(self) -> Iterator[Any]:
        self.truncated = False
        with open(self.path, "rb") as f:
            reader = StreamReader(f, skip_magic=False)
            try:
                yield from reader.records
            except (McapError, EOFError, ValueError, OSError):
                # a partial record at the end: everything before it was complete
                self.truncated = True

    def header(self) -> LogHeader:
        """Metadata and attachments (written before the first message by our recorder)."""
        out = LogHeader()
        for record in self._records():
            if isinstance(record, Metadata):
                out.metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Attachment):
                out.attachments[record.name] = bytes(record.data)
            elif isinstance(record, (Message, Chunk)):
                break
        return out

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[LogMessage]:
        wanted = None if topics is None else set(topics)
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        decoders: dict[int, Any] = {}
        for record in self._records():
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None or (wanted is not None and channel.topic not in wanted):
                    continue
                schema = schemas[channel.schema_id]
                decode = decoders.get(channel.id)
                if decode is None:
                    decode = self._decoders.decoder_for(channel.message_encoding, schema)
                    if decode is None:
                        raise LogFormatError(
                            f"{self.path}: cannot decode topic {channel.topic} "
                            f"(encoding {channel.message_encoding!r}, schema {schema.name!r})"
                        )
                    decoders[channel.id] = decode
                yield LogMessage(channel.topic, schema.name, record.log_time, decode(record.data))

    def topics(self) -> dict[str, tuple[str, int]]:
        """Topic -> (type, message count): from the summary section of a complete file, else by
        reading the whole file (a truncated one has no summary)."""
        summary = self._summary()
        if summary is not None and summary.statistics is not None:
            counts = summary.statistics.channel_message_counts
            return {c.topic: (summary.schemas[c.schema_id].name if c.schema_id in summary.schemas else "",
                              int(counts.get(cid, 0))) for cid, c in summary.channels.items()}
        return self._scan_topics()

    def _summary(self) -> Any:
        from mcap.reader import make_reader

        try:
            with open(self.path, "rb") as f:
                return make_reader(f).get_summary()
        except (McapError, EOFError, ValueError, OSError, AssertionError):
            return None

    def _scan_topics(self) -> dict[str, tuple[str, int]]:
        schemas: dict[int, str] = {}
        channels: dict[int, tuple[str, str]] = {}
        counts: dict[str, int] = {}
        for record in self._records():
            if isinstance(record, Schema):
                schemas[record.id] = record.name
            elif isinstance(record, Channel):
                channels[record.id] = (record.topic, schemas.get(record.schema_id, ""))
                counts.setdefault(record.topic, 0)
            elif isinstance(record, Message) and record.channel_id in channels:
                counts[channels[record.channel_id][0]] += 1
        return {topic: (typ, counts[topic]) for topic, typ in channels.values()}


class BagReader:
    """ROS 1 ``.bag`` files and ROS 2 bag directories, through rosbags' AnyReader.

    Same interface as `LogReader`; bags carry no attachments or recording metadata.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.truncated = False

    def _open(self) -> Any:
        from rosbags.highlevel import AnyReader

        try:
            return AnyReader([self.path])
        except Exception as exc:  # rosbags raises its own error types per format
            raise LogFormatError(f"{self.path}: cannot open as a bag: {exc}") from None

    def header(self) -> LogHeader:
        return LogHeader()

    def topics(self) -> dict[str, tuple[str, int]]:
        with self._open() as reader:
            out: dict[str, tuple[str, int]] = {}
            for c in reader.connections:
                typ, n = out.get(c.topic, (c.msgtype, 0))
                out[c.topic] = (typ, n + c.msgcount)
            return out

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[LogMessage]:
        wanted = None if topics is None else set(topics)
        with self._open() as reader:
            conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
            for conn, t_ns, raw in reader.messages(connections=conns):
                yield LogMessage(conn.topic, conn.msgtype, int(t_ns), reader.deserialize(raw, conn.msgtype))


def open_log(path: str | os.PathLike[str]) -> LogReader | BagReader:
    """An MCAP file, a ROS 1 ``.bag`` or a ROS 2 bag directory, by content rather than name."""
    p = Path(path)
    if p.is_dir():
        if not (p / "metadata.yaml").is_file():
            raise LogFormatError(f"{p} is a directory but not a ROS 2 bag (no metadata.yaml)")
        return BagReader(p)
    if not p.is_file():
        raise LogFormatError(f"{p}: no such file")
    with open(p, "rb") as f:
        head = f.read(13)
    if head.startswith(b"\x89MCAP0\r\n"):
        return LogReader(p)
    if head.startswith(b"#ROSBAG V2.0"):
        return BagReader(p)
    raise LogFormatError(f"{p} is neither an MCAP file nor a ROS bag (unrecognised first bytes)")
