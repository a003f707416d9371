"""Records where the MCAP format puts none (an index or summary record inside the data section, a
DataEnd or footer with chunks after it) and message counts that disagree with the summary section's
statistics: reading goes on past them, they are reported as damage, and ``--strict`` fails on them.
The logs are written by the mcap library (the recorder) and then changed byte for byte."""
from __future__ import annotations

import json
import struct
from pathlib import Path

import pytest

from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.io import mcap_records as R
from tests.helpers import run_main
from tests.pipeline.io.fuzz import OP_CHUNK, records

OUT_OF_PLACE = {"chunk index": R.OP_CHUNK_INDEX, "attachment index": R.OP_ATTACHMENT_INDEX,
                "metadata index": R.OP_METADATA_INDEX, "statistics": R.OP_STATISTICS, "data end": R.OP_DATA_END}


def _insert_before_last_chunk(data: bytes, op: int) -> bytes:
    """A copy of the log's first record of opcode `op` (from its summary section) placed in front of
    its last chunk."""
    recs = records(data)
    rec = next(r for r in recs if r.op == op)
    last = [r for r in recs if r.op == OP_CHUNK][-1]
    blob = data[rec.offset:rec.offset + 9 + rec.length]
    return data[:last.offset] + blob + data[last.offset:]


def _frames(path: Path) -> int:
    reader = L.LogReader(path)
    return len(list(reader.messages([C.TOPIC_OBSERVED])))


@pytest.mark.parametrize("kind", sorted(OUT_OF_PLACE))
def test_a_summary_record_in_the_data_section_loses_nothing_and_is_damage(small_log: Path, tmp_path: Path,
                                                                        kind: str) -> None:
    data = small_log.read_bytes()
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(_insert_before_last_chunk(data, OUT_OF_PLACE[kind]))
    before = L.LogReader(small_log)
    n_before = sum(1 for _ in before.messages())
    reader = L.LogReader(bad)
    assert sum(1 for _ in reader.messages()) == n_before  # the chunk after it is read too
    assert reader.damage.out_of_place == 1 and reader.damage.total >= 1
    assert any("inside the data section" in r for r in reader.damage.reasons)


@pytest.mark.slow
def test_extract_inspect_and_detect_strict_fail_on_it_and_extract_counts_every_step(
        small_log: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(_insert_before_last_chunk(small_log.read_bytes(), R.OP_CHUNK_INDEX))
    r = run_main(["extract", str(bad), "-o", str(tmp_path / "x")])
    assert r.exit_code == 0, r.output
    summary = json.loads((tmp_path / "x" / "summary.json").read_text())
    good = run_main(["extract", str(small_log), "-o", str(tmp_path / "g")])
    assert good.exit_code == 0
    assert summary["steps"] == json.loads((tmp_path / "g" / "summary.json").read_text())["steps"]
    assert summary["damage"]["out_of_place"] == 1 and summary["damage"]["total"] >= 1
    assert summary["damage"]["steps_lost"] == 0
    for argv in (["extract", str(bad), "-o", str(tmp_path / "s"), "--strict"], ["inspect", str(bad), "--strict"],
                 ["detect", str(bad), "-o", str(tmp_path / "d"), "--strict"]):
        r = run_main(argv)
        assert r.exit_code == 1, (argv, r.output)
        assert "--strict" in r.output and "inside the data section" in r.output, r.output
        assert len(r.output.strip().splitlines()) == 1


def _statistics_claim_more(data: bytes, channel_id: int, more: int) -> bytes:
    """The summary section's statistics counting `more` messages on `channel_id` than the file holds
    (as if a chunk had vanished without a trace); the footer's summary CRC cleared to match."""
    out = bytearray(data)
    recs = records(data)
    stats = next(r for r in recs if r.op == R.OP_STATISTICS)
    c = stats.offset + 9
    struct.pack_into("<Q", out, c, struct.unpack_from("<Q", out, c)[0] + more)
    entries = c + 8 + 2 + 4 * 4 + 16
    (n,) = struct.unpack_from("<I", out, entries)
    for k in range(n // 10):
        at = entries + 4 + 10 * k
        cid, count = struct.unpack_from("<HQ", out, at)
        if cid == channel_id:
            struct.pack_into("<HQ", out, at, cid, count + more)
    footer = next(r for r in recs if r.op == R.OP_FOOTER)
    struct.pack_into("<I", out, footer.offset + 9 + 16, 0)
    return bytes(out)


@pytest.mark.slow
def test_messages_the_statistics_count_but_no_pass_reads_are_lost_steps(small_log: Path, tmp_path: Path) -> None:
    summary = L.LogReader(small_log).summary()
    assert summary is not None
    cid = next(c.id for c in summary.channels.values() if c.topic == C.TOPIC_OBSERVED)
    bad = tmp_path / "claims.mcap"
    bad.write_bytes(_statistics_claim_more(small_log.read_bytes(), cid, 10))
    reader = L.LogReader(bad)
    frames_read = sum(1 for m in reader.messages([C.TOPIC_OBSERVED]))
    assert reader.damage.summary_section == "used", reader.damage.summary_section
    assert frames_read == _frames(small_log)
    assert reader.damage.unaccounted == 1 and reader.damage.topics[C.TOPIC_OBSERVED] == 10
    r = run_main(["extract", str(bad), "-o", str(tmp_path / "x")])
    assert r.exit_code == 0, r.output
    doc = json.loads((tmp_path / "x" / "summary.json").read_text())
    assert doc["damage"]["steps_lost"] == 10 and doc["damage"]["unaccounted"] == 1
    r = run_main(["inspect", str(bad), "--strict"])
    assert r.exit_code == 1 and "statistics" in r.output, r.output


def test_more_messages_than_the_statistics_count_is_damage(small_log: Path, tmp_path: Path) -> None:
    summary = L.LogReader(small_log).summary()
    assert summary is not None
    cid = next(c.id for c in summary.channels.values() if c.topic == C.TOPIC_OBSERVED)
    bad = tmp_path / "claims.mcap"
    bad.write_bytes(_statistics_claim_more(small_log.read_bytes(), cid, -3))
    reader = L.LogReader(bad)
    assert sum(1 for _ in reader.messages()) > 0
    assert reader.damage.unaccounted == 1 and any("more than the summary" in r for r in reader.damage.reasons)
