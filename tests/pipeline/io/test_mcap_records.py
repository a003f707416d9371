"""The distrustful MCAP record reader on files of other writers' making: chunks compressed with lz4
or not at all, chunks without CRCs, unchunked files, records of unknown opcodes."""
from __future__ import annotations

import struct
from pathlib import Path

import pytest
from mcap.writer import CompressionType, Writer

from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.io import mcap_records as R
from tests.pipeline.io import surgery as S
from tests.pipeline.io.fuzz import records


def _write(path: Path, *, compression: CompressionType = CompressionType.ZSTD, chunking: bool = True,
           crcs: bool = True, n: int = 30) -> Path:
    from mcap_ros2._dynamic import serialize_dynamic

    encode = serialize_dynamic(C.TYPE_STRING, L.msgdef(C.TYPE_STRING))[C.TYPE_STRING]
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=200, compression=compression, use_chunking=chunking, enable_crcs=crcs,
                   enable_data_crcs=crcs)
        w.start(profile="ros2", library="test")
        sid = w.register_schema(C.TYPE_STRING, "ros2msg", L.msgdef(C.TYPE_STRING).encode())
        cid = w.register_channel("/text", "cdr", sid)
        for k in range(n):
            w.add_message(cid, k + 1, encode({"data": f"message {k}"}), k + 1)
        w.finish()
    return path


def _texts(path: Path) -> tuple[list[str], L.LogReader]:
    reader = L.LogReader(path)
    return [m.message.data for m in reader.messages()], reader


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
@pytest.mark.parametrize("chunking", [True, False])
def test_other_writers_files_read_whole(tmp_path: Path, compression: CompressionType, chunking: bool) -> None:
    path = _write(tmp_path / "w.mcap", compression=compression, chunking=chunking)
    texts, reader = _texts(path)
    assert texts == [f"message {k}" for k in range(30)] and reader.damage.total == 0 and not reader.truncated
    assert reader.damage.data_crc == "ok" and reader.damage.summary_section == "used"
    assert reader.topics() == {"/text": (C.TYPE_STRING, 30)}


@pytest.mark.parametrize("compression", [CompressionType.LZ4, CompressionType.NONE])
def test_damaged_lz4_and_uncompressed_chunks_are_found_by_their_crc(tmp_path: Path,
                                                                     compression: CompressionType) -> None:
    data = _write(tmp_path / "w.mcap", compression=compression).read_bytes()
    chunk = S.chunks(data)[1]
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(S.flip(data, chunk.offset + chunk.length - 3))
    texts, reader = _texts(bad)
    assert reader.damage.chunks_skipped == 1 and 0 < len(texts) < 30
    assert sum(reader.damage.topics.values()) == 30 - len(texts)  # the message index said what was lost


def test_chunks_without_crcs_still_read_and_a_damaged_length_is_found(tmp_path: Path) -> None:
    data = _write(tmp_path / "w.mcap", crcs=False).read_bytes()
    texts, reader = _texts(tmp_path / "w.mcap")
    assert len(texts) == 30 and reader.damage.data_crc == "absent"
    chunk = S.chunks(data)[0]
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(S.set_u64(data, chunk.offset + 1, chunk.length + 5))
    texts, reader = _texts(bad)
    # the chunk reads back whole (its own fields agree); the record after it is where the reader stumbles,
    # and the summary's index says that nothing was lost there
    assert len(texts) == 30 and reader.damage.records_skipped == 1 and reader.damage.unknown_losses == 0
    assert reader.damage.total == 1 and not reader.damage.topics


def test_a_record_of_an_unknown_opcode_is_damage_not_skipped_silently(tmp_path: Path) -> None:
    data = _write(tmp_path / "w.mcap").read_bytes()
    chunk = S.chunks(data)[1]
    bad = bytearray(data)
    bad[chunk.offset] = 0x86  # a chunk's opcode: a future record type, or a flipped bit
    (tmp_path / "bad.mcap").write_bytes(bytes(bad))
    texts, reader = _texts(tmp_path / "bad.mcap")
    assert reader.damage.records_skipped == 1 and "unknown record opcode 0x86" in reader.damage.reasons[0]


def test_summary_inconsistent_with_itself_is_ignored(tmp_path: Path) -> None:
    data = _write(tmp_path / "w.mcap").read_bytes()
    footer = records(data)[-1]
    bad = bytearray(data)
    struct.pack_into("<Q", bad, footer.offset + 9, len(data) + 100)  # the summary starts past the end
    (tmp_path / "bad.mcap").write_bytes(bytes(bad))
    summary, why = R.read_summary(tmp_path / "bad.mcap")
    assert summary is None and why == "ignored: the footer points outside the file"
    texts, reader = _texts(tmp_path / "bad.mcap")
    assert len(texts) == 30 and reader.damage.summary_section == why and reader.damage.total == 0
