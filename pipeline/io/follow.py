"""Reading an MCAP log while it is still being written (``pipeline detect --follow``).

A writer such as the recorder (or ``ros2 bag record``) appends the header, the metadata and
attachments, then one chunk at a time, and at the end the summary section and the footer. A
`GrowingLog` reads the records as they become complete: a record whose length says it ends past
the current end of the file is waited for, never read half-written. It stops at the end of the
data section (a ``DataEnd`` record, the summary or the footer: the log is finished), or when the
file has not grown for `idle_timeout_s` seconds (the writer stopped or died). Unlike
`pipeline.io.logs.LogReader` it does not resynchronise after damage: a live log that is damaged
is a `LogFormatError` naming the byte (the finished file can be read offline, around the damage).
"""
from __future__ import annotations

import os
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

from mcap_ros2.decoder import DecoderFactory

from pipeline.errors import LogFormatError
from pipeline.io import contracts as C
from pipeline.io import mcap_records as R
from pipeline.io.logs import decoder_for


class GrowingLog:
    """An MCAP file being written: its header, then its messages as their chunks are completed.

    `finished` says whether the writer ended the data section (else it went idle); `steps_behind`
    is not known here: the writer's lag is the reader's chunk size at most, plus the poll period.
    """

    def __init__(self, path: str | os.PathLike[str], *, idle_timeout_s: float = 30.0, poll_s: float = 0.05,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep) -> None:
        self.path = Path(path)
        self.idle_timeout_s = float(idle_timeout_s)
        self.poll_s = float(poll_s)
        self._clock, self._sleep = clock, sleep
        self.header = C.LogHeader()
        self.topics: dict[str, tuple[str, int]] = {}  # topic -> (type, messages read so far)
        self.finished = False
        self.idle = False
        self.bytes_read = 0
        self._schemas: dict[int, R.SchemaRecord] = {}
        self._channels: dict[int, R.ChannelRecord] = {}

    def _wait_for(self, f: IO[bytes], end: int, since: list[float]) -> bool:
        """Wait until the file holds `end` bytes; False once it has been idle too long."""
        while True:
            size = os.fstat(f.fileno()).st_size
            if size >= end:
                since[0] = self._clock()
                return True
            if self._clock() - since[0] > self.idle_timeout_s:
                self.idle = True
                return False
            self._sleep(self.poll_s)

    def records(self) -> Iterator[R.SchemaRecord | R.ChannelRecord | R.MessageRecord]:
        """Schemas, channels and messages in file order, as they are written; metadata and
        attachments go into `header`."""
        since = [self._clock()]
        while not self.path.exists():  # the writer may not have started yet
            if self._clock() - since[0] > self.idle_timeout_s:
                raise LogFormatError(f"{self.path}: no such file (waited {self.idle_timeout_s:g} s for it to appear)")
            self._sleep(self.poll_s)
        try:
            f = open(self.path, "rb")
        except OSError as exc:
            raise LogFormatError(f"cannot read {self.path}: {exc.strerror or exc}") from None
        with f:
            if not R.MAGIC.startswith(f.read(8)):  # what is there already is not the start of an MCAP file
                raise LogFormatError(f"{self.path} is not an MCAP file (bad magic bytes)")
            f.seek(0)
            if not self._wait_for(f, 8, since):
                raise LogFormatError(f"{self.path}: nothing was written to it for {self.idle_timeout_s:g} s")
            if f.read(8) != R.MAGIC:
                raise LogFormatError(f"{self.path} is not an MCAP file (bad magic bytes)")
            pos = 8
            while True:
                if not self._wait_for(f, pos + 9, since):
                    return
                f.seek(pos)
                head = f.read(9)
                op, length = head[0], struct.unpack_from("<Q", head, 1)[0]
                if op not in R.KNOWN_OPS or length > R.record_cap(op):
                    raise LogFormatError(f"{self.path}: byte {pos}: a record (opcode 0x{op:02x}) of {length} bytes; "
                                         "the log is damaged")
                if op == R.OP_FOOTER or op == R.OP_DATA_END or op in R.SUMMARY_OPS:
                    self.finished = True
                    return
                if not self._wait_for(f, pos + 9 + length, since):
                    return
                content = f.read(length)
                try:
                    rec = R.parse_record(op, content)
                    inner = list(R.chunk_records(R.decompress(rec))) if isinstance(rec, R.ChunkRecord) else [rec]
                except R.Bad as exc:
                    raise LogFormatError(f"{self.path}: byte {pos}: {exc}; the log is damaged (read it offline, "
                                         "without --follow, to skip the damage)") from None
                for r in inner:  # a chunk's schemas and channels first: its topics are all known from its first message
                    if isinstance(r, R.SchemaRecord):
                        self._schemas.setdefault(r.id, r)
                    elif isinstance(r, R.ChannelRecord):
                        self._channels.setdefault(r.id, r)
                        schema = self._schemas.get(r.schema_id)
                        self.topics.setdefault(r.topic, (schema.name if schema else "", 0))
                    elif isinstance(r, R.MetadataRecord):
                        self.header.metadata.setdefault(r.name, dict(r.metadata))
                    elif isinstance(r, R.AttachmentRecord):
                        self.header.attachments.setdefault(r.name, r.data)
                for r in inner:
                    if isinstance(r, (R.SchemaRecord, R.ChannelRecord, R.MessageRecord)):
                        yield r
                pos += 9 + length
                self.bytes_read = pos

    def messages(self, topics: set[str] | None = None) -> Iterator[C.LogMessage]:
        """The decoded messages of `topics` (all if None) as they are written."""
        decoders: dict[int, Callable[[bytes], Any]] = {}
        factory = DecoderFactory()
        for rec in self.records():
            if not isinstance(rec, R.MessageRecord):
                continue
            channel = self._channels.get(rec.channel_id)
            if channel is None:
                raise LogFormatError(f"{self.path}: a message on channel {rec.channel_id}, which the log never declared")
            typename, n = self.topics.get(channel.topic, ("", 0))
            self.topics[channel.topic] = (typename, n + 1)
            if topics is not None and channel.topic not in topics:
                continue
            decode = decoders.get(channel.id)
            if decode is None:
                decode = decoder_for(self.path, factory, channel, self._schemas.get(channel.schema_id))
                decoders[channel.id] = decode
            try:
                message = decode(rec.data)
            except Exception as exc:  # a third-party decoder on untrusted bytes
                raise LogFormatError(f"{self.path}: a message on {channel.topic} does not decode "
                                     f"({type(exc).__name__})") from None
            yield C.LogMessage(channel.topic, self._schemas[channel.schema_id].name, rec.log_time, message)
