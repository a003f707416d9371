"""Damaged and hostile logs: regression tests for the signatures of issue 14 (each built from a
minimised mutant of a small valid log, or by hand), and the reader's promises (a cut at any byte,
the summary section used when consistent, CRCs checked)."""
from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pipeline.cli.main import cli
from pipeline.errors import LogFormatError
from pipeline.io import contracts as C
from pipeline.io import logs as L
from pipeline.io import mcap_records as R
from pipeline.stages.extract import extract
from tests.helpers import run_main
from tests.pipeline.io import surgery as S
from tests.pipeline.io.fuzz import chunk_header, records, table_digest


def _digest(result) -> str:  # type: ignore[no-untyped-def]
    return table_digest([result.observations, result.actions, result.markers])


def _write(tmp_path: Path, data: bytes, name: str = "m.mcap") -> Path:
    p = tmp_path / name
    p.write_bytes(data)
    return p


@pytest.fixture(scope="module")
def original(small_log: Path):  # type: ignore[no-untyped-def]
    return extract(small_log)


# --- damaged chunks -----------------------------------------------------------------------------
def test_damaged_compressed_chunk_is_skipped_and_the_steps_keep_their_numbers(small_log: Path, original,
                                                                                tmp_path: Path) -> None:
    """Was: 485 zstandard.ZstdError from logs.py:_records."""
    data = small_log.read_bytes()
    c = S.chunks(data)[1]
    bad = _write(tmp_path, S.flip(data, chunk_header(data, c)["records"] + 40))
    result = extract(bad)
    d = result.summary.damage
    assert d.chunks_skipped == 1 and d.total >= 1 and d.steps_lost == 10
    assert d.topics[C.TOPIC_COMMAND] == 10 and d.topics[C.TOPIC_OBSERVED] == 10
    steps = result.actions.column("step").to_pylist()
    assert steps == [*range(10), *range(20, 30)]  # the lost chunk's step numbers stay unused
    kept = original.actions.filter(np.isin(original.actions.column("step").to_numpy(), steps))
    assert result.actions.equals(kept)
    with pytest.raises(LogFormatError, match=r"--strict: .*1 damaged chunk\(s\) skipped; 10 step\(s\) lost"):
        extract(bad, strict=True)


def test_chunk_whose_crc_does_not_match_is_damage_not_wrong_numbers(small_log: Path, tmp_path: Path) -> None:
    """Was: 524 silent changes (chunk CRCs not checked)."""
    data = small_log.read_bytes()
    c = S.chunks(data)[2]

    def change_a_number(inner: bytes) -> bytes:
        at, op, n = next(r for r in S.inner_records(inner) if r[1] == R.OP_MESSAGE and r[2] > 200)
        out = bytearray(inner)
        out[at + 9 + n - 3] ^= 0x01  # a low bit of the last float of a message: a plausible wrong number
        return bytes(out)

    result = extract(_write(tmp_path, S.rewrite_chunk(data, c, change_a_number, consistent=False)))
    assert result.summary.damage.chunks_skipped == 1 and "CRC mismatch" in result.summary.damage.reasons[0]
    assert result.summary.steps == 20


def test_unknown_compression_is_damage_with_the_steps_it_lost(small_log: Path, tmp_path: Path) -> None:
    """Was: a chunk with an unknown compression skipped silently, later steps renumbered."""
    data = bytearray(small_log.read_bytes())
    h = chunk_header(bytes(data), S.chunks(bytes(data))[0])
    data[h["compression"]:h["compression"] + 4] = b"zsxd"
    result = extract(_write(tmp_path, bytes(data)))
    d = result.summary.damage
    assert "unknown compression 'zsxd'" in d.reasons[0] and d.steps_lost == 10
    assert result.actions.column("step").to_pylist()[0] == 10


@pytest.mark.parametrize("length", [2**63, 2**64 - 1, 10**12, 3])
def test_record_length_past_the_end_or_huge_allocates_nothing(small_log: Path, tmp_path: Path, length: int) -> None:
    """Was: 59 struct.error/OverflowError, 109 memory blow-ups and 2 hangs from corrupted lengths."""
    data = small_log.read_bytes()
    c = S.chunks(data)[1]
    result = extract(_write(tmp_path, S.set_u64(data, c.offset + 1, length)))
    assert result.summary.damage.chunks_skipped == 1 and result.summary.steps == 20
    assert result.summary.damage.steps_lost == 10  # the summary's chunk index still tells what it held


def test_chunk_declaring_a_huge_uncompressed_size_is_refused_before_decompressing(small_log: Path,
                                                                                 tmp_path: Path) -> None:
    data = small_log.read_bytes()
    h = chunk_header(data, S.chunks(data)[0])
    for size in (2**40, R.MAX_CHUNK_BYTES + 1, 5):
        result = extract(_write(tmp_path, S.set_u64(data, h["uncompressed_size"], size)))
        assert result.summary.damage.chunks_skipped == 1
        assert "cap" in result.summary.damage.reasons[0] or "declares" in result.summary.damage.reasons[0]


def test_decompression_is_bounded_by_the_declared_size() -> None:
    import zstandard

    bomb = zstandard.compress(bytes(50_000_000))  # 50 MB of zeros in a few kB
    chunk = R.ChunkRecord(uncompressed_size=1000, uncompressed_crc=0, compression="zstd", data=bomb)
    with pytest.raises(R.Bad, match="more than the 1000 bytes it declares"):
        R.decompress(chunk)


def test_first_chunk_lost_schemas_and_channels_come_from_the_summary(small_log: Path, tmp_path: Path) -> None:
    data = small_log.read_bytes()
    bad = _write(tmp_path, S.flip(data, chunk_header(data, S.chunks(data)[0])["records"] + 7))
    result = extract(bad)
    assert result.summary.steps == 20 and result.summary.damage.summary_section == "used"


def test_a_damaged_summary_section_is_ignored_with_a_warning(small_log: Path, original, tmp_path: Path) -> None:
    data = small_log.read_bytes()
    footer = records(data)[-1]
    (summary_start,) = struct.unpack_from("<Q", data, footer.offset + 9)
    bad = _write(tmp_path, S.flip(data, summary_start + 30))
    reader = L.LogReader(bad)
    assert reader.summary() is None
    result = extract(bad)
    assert _digest(result) == _digest(original)  # the file is read through: nothing lost
    assert result.summary.damage.summary_section == "ignored: its CRC does not match"
    out = CliRunner().invoke(cli, ["extract", str(bad), "-o", str(tmp_path / "x")])
    assert out.exit_code == 0 and "summary section was ignored: its CRC does not match" in out.output


def test_damage_outside_the_chunks_is_found_by_the_data_section_crc(small_log: Path, original,
                                                                     tmp_path: Path) -> None:
    data = small_log.read_bytes()
    meta = next(r for r in records(data) if r.op == R.OP_METADATA)
    bad = _write(tmp_path, S.flip(data, meta.offset + 9 + meta.length - 2, 0x01))  # a metadata value
    result = extract(bad)
    assert _digest(result) == _digest(original)
    assert result.summary.damage.data_crc == "mismatch" and result.summary.damage.total == 1
    assert L.LogReader(small_log).summary() is not None
    assert extract(small_log).summary.damage.data_crc == "ok"


# --- cut files ----------------------------------------------------------------------------------
@pytest.mark.slow
def test_a_log_cut_at_any_byte_reads_up_to_its_last_complete_chunk(small_log: Path) -> None:
    """Was: a cut 5 bytes after a chunk end (or only the last byte dropped) gave struct.error."""
    data = small_log.read_bytes()
    recs = records(data)
    full = [m.log_time_ns for m in L.LogReader(small_log).messages([C.TOPIC_COMMAND])]
    ends = [c.offset + 9 + c.length for c in S.chunks(data)]
    per_chunk = len(full) // len(ends)
    data_end = next(r.offset + 9 + r.length for r in recs if r.op == R.OP_DATA_END)
    rng = np.random.default_rng(0)
    cuts = {len(data) - 1, 9, 17}
    for r in recs:  # around every record boundary, where the old reader failed
        cuts.update(range(max(1, r.offset - 6), min(len(data), r.offset + 10)))
    cuts.update(int(c) for c in rng.integers(1, len(data), 150))
    path = small_log.parent / "cut.mcap"
    for cut in sorted(cuts):
        path.write_bytes(data[:cut])
        try:
            reader = L.open_log(path)
        except LogFormatError:
            assert cut < 8  # only a cut inside the magic bytes is not an MCAP file any more
            continue
        got = [m.log_time_ns for m in reader.messages([C.TOPIC_COMMAND])]
        complete = sum(1 for e in ends if e <= cut)
        assert got == full[:complete * per_chunk], f"cut at byte {cut}"
        assert reader.truncated == (cut < data_end), f"cut at byte {cut}"  # a cut summary loses no data
        assert reader.damage.total == 0, f"cut at byte {cut}: {reader.damage.reasons}"
    path.unlink()


def test_cut_log_through_the_cli(small_log: Path, tmp_path: Path) -> None:
    data = small_log.read_bytes()
    end = S.chunks(data)[1].offset + 9 + S.chunks(data)[1].length
    cut = _write(tmp_path, data[:end + 5])
    out = CliRunner().invoke(cli, ["inspect", str(cut)])
    assert out.exit_code == 0 and "truncated" in out.output
    out = CliRunner().invoke(cli, ["extract", str(cut), "-o", str(tmp_path / "x")])
    assert out.exit_code == 0 and "truncated; kept its 20 complete steps" in out.output
    out = run_main(["extract", str(cut), "-o", str(tmp_path / "y"), "--strict"])
    assert out.exit_code == 1 and "cut off" in out.stderr and not (tmp_path / "y").exists()
    assert out.stderr.startswith("pipeline: error: --strict: ") and out.stderr.count("\n") == 1


# --- hostile content in chunks whose CRCs are right ------------------------------------------------
def _hostile_message(data: bytes, topic_index: int, change) -> bytes:  # type: ignore[no-untyped-def]
    """The file with `change(message bytes)` applied to the `topic_index`-th message of the first
    chunk, all CRCs recomputed."""
    c = S.chunks(data)[0]

    def edit(inner: bytes) -> bytes:
        msgs = [r for r in S.inner_records(inner) if r[1] == R.OP_MESSAGE]
        at, _, n = msgs[topic_index]
        body = change(bytearray(inner[at + 9:at + 9 + n]))
        return inner[:at] + struct.pack("<BQ", R.OP_MESSAGE, len(body)) + bytes(body) + inner[at + 9 + n:]

    return S.rewrite_chunk(data, c, edit, consistent=True)


def _observed_index(data: bytes) -> int:
    reader = L.LogReader(_write(Path(os.environ.get("TMPDIR", "/tmp")), data, "probe.mcap"))
    topics = [m.topic for m in reader.messages()]
    return topics.index(C.TOPIC_OBSERVED)


def test_cdr_string_that_is_not_utf8_skips_the_message(small_log: Path, tmp_path: Path) -> None:
    """Was: 51 UnicodeDecodeError from logs.py:messages (CDR strings)."""
    data = small_log.read_bytes()
    k = _observed_index(data)

    def bad_string(body: bytearray) -> bytearray:
        i = body.find(b"camera_optical")
        body[i:i + 2] = b"\xff\xfe"
        return body

    result = extract(_write(tmp_path, _hostile_message(data, k, bad_string)))
    d = result.summary.damage
    assert d.messages_skipped == 1 and d.topics == {C.TOPIC_OBSERVED: 1} and d.steps_lost == 1
    assert 0 not in result.actions.column("step").to_pylist()  # the step is lost, its number unused


@pytest.mark.parametrize("value", [0xFFFFFFFF, 0x7FFFFFFF, 1000])
def test_cdr_sequence_length_past_the_end_skips_the_message(small_log: Path, tmp_path: Path, value: int) -> None:
    """Was: 8 struct.error from logs.py:messages (CDR fields)."""
    data = small_log.read_bytes()
    k = _observed_index(data)

    def long_sequence(body: bytearray) -> bytearray:
        struct.pack_into("<I", body, 22 + 4, value)  # the transforms' count, after the CDR header
        return body

    result = extract(_write(tmp_path, _hostile_message(data, k, long_sequence)))
    assert result.summary.damage.messages_skipped == 1


@pytest.mark.parametrize("definition,error", [
    (b"std_msgs/Header header\nstring[] 9name\n", "NameError"),
    (b"int32 a\n" + b"=" * 80 + b"\nMSG: bad name here\nint32 b\n", "InvalidResourceName"),
    (b"int32[-1] a\n", "TypeError"),
    (b"\xff\xfe", "UnicodeDecodeError"),
])
def test_message_definition_that_does_not_parse_is_one_line(tmp_path: Path, definition: bytes, error: str) -> None:
    """Was: 2 NameError and 1 InvalidResourceName from mcap_ros2's message-definition parser."""
    from mcap.writer import Writer

    path = tmp_path / "defs.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="test")
        sid = w.register_schema("sensor_msgs/msg/JointState", "ros2msg", definition)
        cid = w.register_channel(C.TOPIC_COMMAND, "cdr", sid)
        oid = w.register_channel(C.TOPIC_OBSERVED, "cdr", w.register_schema(
            C.TYPE_TF, "ros2msg", L.msgdef(C.TYPE_TF).encode()))
        w.add_message(cid, 1, b"\x00\x01\x00\x00" + bytes(40), 1)
        w.add_message(oid, 1, b"\x00\x01\x00\x00" + bytes(4), 1)
        w.finish()
    with pytest.raises(LogFormatError, match=f"message definition of topic {C.TOPIC_COMMAND}.*does not parse "
                                             f"\\({error}"):
        extract(path)
    out = run_main(["extract", str(path), "-o", str(tmp_path / "x")])
    assert out.exit_code == 1 and out.stderr.count("\n") == 1, out.stderr


# --- attachments --------------------------------------------------------------------------------
def _attachment(data: bytes, name: str) -> R.AttachmentRecord:
    for r in records(data):
        if r.op == R.OP_ATTACHMENT:
            rec = R.parse_record(r.op, data[r.offset + 9:r.offset + 9 + r.length])
            assert isinstance(rec, R.AttachmentRecord)
            if rec.name == name:
                return rec
    raise KeyError(name)


def _attachment_offset(data: bytes, name: str) -> int:
    for r in records(data):
        if r.op == R.OP_ATTACHMENT and name.encode() in data[r.offset:r.offset + 60 + len(name)]:
            return r.offset
    raise KeyError(name)


def test_damaged_json_attachment_the_stage_needs_is_one_line_naming_it(tmp_path: Path) -> None:
    """Was: 99 JSONDecodeError/UnicodeDecodeError from logs.py:json_attachment."""
    header = C.LogHeader(attachments={C.ATTACHMENT_FIDUCIALS: b"\xff{"})
    with pytest.raises(LogFormatError, match="fiducials.json attachment is not valid JSON"):
        header.json_attachment(C.ATTACHMENT_FIDUCIALS)
    header = C.LogHeader(damaged={C.ATTACHMENT_FIDUCIALS: "damaged (its CRC does not match)"})
    with pytest.raises(LogFormatError, match="fiducials.json attachment is damaged \\(its CRC does not match\\)"):
        header.json_attachment(C.ATTACHMENT_FIDUCIALS)


def test_attachment_whose_crc_does_not_match_is_left_out_and_named(small_log: Path, original,
                                                                    tmp_path: Path) -> None:
    data = small_log.read_bytes()
    at = _attachment_offset(data, C.ATTACHMENT_GROUND_TRUTH)
    bad = _write(tmp_path, S.flip(data, at + 120))
    header = L.LogReader(bad).header()
    assert C.ATTACHMENT_GROUND_TRUTH not in header.attachments
    assert header.damaged[C.ATTACHMENT_GROUND_TRUTH] == "damaged (its CRC does not match)"
    with pytest.raises(LogFormatError, match="ground_truth.json attachment is damaged"):
        header.json_attachment(C.ATTACHMENT_GROUND_TRUTH)
    assert header.json_attachment(C.ATTACHMENT_CAMERA) is not None  # the others are intact
    result = extract(bad)  # a poses log does not need it: the tables are the original's, the damage said
    assert _digest(result) == _digest(original) and result.summary.damage.records_skipped == 1


# --- what the messages say ----------------------------------------------------------------------
def _poses_log(path: Path, frames: list[dict[str, tuple[list[float], list[float]]]], *,
               joints: list[str] | None = None, positions: list[list[float]] | None = None,
               times: list[int] | None = None) -> Path:
    joints = joints or ["a", "b"]
    with L.LogWriter(path) as w:
        for k, parts in enumerate(frames):
            t = times[k] if times is not None else 1_000_000_000 * (k + 1)
            pos = positions[k] if positions is not None else [0.1 * k] * len(joints)
            w.write(C.TOPIC_COMMAND, C.TYPE_JOINT_STATE, {"header": L.header(t), "name": joints, "position": pos,
                                                          "velocity": [], "effort": []}, t)
            w.write(C.TOPIC_OBSERVED, C.TYPE_TF, {"transforms": [
                {"header": L.header(t, "camera_optical"), "child_frame_id": n,
                 "transform": {"translation": dict(zip("xyz", tr)), "rotation": dict(zip("xyzw", q))}}
                for n, (tr, q) in parts.items()]}, t)
    return path


GOOD = ([0.1, 0.2, 1.0], [0.0, 0.0, 0.0, 1.0])


@pytest.mark.parametrize("pose,kind", [
    (([0.0, 0.0, 1.0], [0.0, 0.0, 0.0, 0.0]), "norm 0"),  # was: ValueError from matrix_from_pose (zero quaternion)
    (([0.0, 0.0, 1.0], [0.0, 0.0, 0.5, 0.5]), "norm 0.707"),
    (([1e308, 0.0, 1.0], [0.0, 0.0, 0.0, 1.0]), "m from the camera"),  # was: "math domain error" in fit/detect
])
def test_invalid_poses_are_dropped_and_counted(tmp_path: Path, pose, kind: str) -> None:  # type: ignore[no-untyped-def]
    path = _poses_log(tmp_path / "p.mcap", [{"p": GOOD, "q": pose}, {"p": GOOD, "q": GOOD}])
    result = extract(path)
    assert result.observations.num_rows == 3 and result.summary.damage.invalid == {"pose": 1}
    assert kind in result.summary.damage.reasons[0]
    with pytest.raises(LogFormatError, match="--strict: .*dropped as invalid: 1 pose"):
        extract(path, strict=True)


def test_non_finite_rotation_matrix_from_perception_is_not_a_pose() -> None:
    """Was: 192 ValueError from transforms.pose_from_matrix and 28 LinAlgError in extract."""
    from pipeline.perception.extraction import Invalid, checked_pose

    for m in (np.full((4, 4), np.nan), np.diag([1.0, 1.0, 0.0, 1.0]), np.diag([2.0, 1.0, 1.0, 1.0]),
              np.diag([1.0, 1.0, -1.0, 1.0])):
        with pytest.raises(Invalid):
            checked_pose(m)
    t, q = checked_pose(np.eye(4))
    assert t == (0.0, 0.0, 0.0) and q == (0.0, 0.0, 0.0, 1.0)


@pytest.mark.parametrize("positions,reason", [
    ([[0.1], [0.2, 0.2], [0.3, 0.3]], "names 2 joints but gives 1 positions"),  # was: IndexError in extract
    ([[0.1, float("nan")], [0.2, 0.2], [0.3, 0.3]], "position of b is nan"),
    ([[0.1, float("inf")], [0.2, 0.2], [0.3, 0.3]], "position of b is inf"),
])
def test_commands_that_cannot_be_used_are_dropped_never_paired(tmp_path: Path, positions, reason: str) -> None:  # type: ignore[no-untyped-def]
    path = _poses_log(tmp_path / "c.mcap", [{"p": GOOD}] * 3, positions=positions)
    result = extract(path)
    assert result.summary.damage.invalid == {"command": 1} and reason in result.summary.damage.reasons[0]
    act = result.actions.to_pandas()
    assert act["step"].tolist() == [1, 2] and np.isfinite(act[["a", "b"]].to_numpy()).all()
    assert result.summary.frames_without_command == 0 and result.summary.damage.steps_lost == 1


def test_duplicate_joint_names_are_one_line(tmp_path: Path) -> None:
    path = _poses_log(tmp_path / "d.mcap", [{"p": GOOD}] * 2, joints=["a", "a"])
    with pytest.raises(LogFormatError, match="names joint 'a' more than once"):
        extract(path)


def test_timestamps_that_repeat_or_go_back(tmp_path: Path) -> None:
    back = _poses_log(tmp_path / "b.mcap", [{"p": GOOD}] * 4, times=[1, 2, 5, 3])
    result = extract(back)
    assert result.summary.steps == 3 and result.summary.damage.invalid == {"timestamp": 2}  # frame and command
    same = _poses_log(tmp_path / "s.mcap", [{"p": GOOD}] * 6, times=[7] * 6)
    with pytest.raises(LogFormatError, match="timestamps do not increase"):
        extract(same)


def test_a_part_named_like_the_camera_or_given_twice(tmp_path: Path) -> None:
    path = _poses_log(tmp_path / "n.mcap", [{"camera_optical": GOOD, "p": GOOD}, {"p": GOOD, "": GOOD}])
    result = extract(path)
    assert result.observations.column("part").to_pylist() == ["p", "p"]
    assert result.summary.damage.invalid == {"pose": 2}


# --- special files and bags ---------------------------------------------------------------------
@pytest.mark.parametrize("command", [["inspect"], ["extract"], ["detect", "--no-report"]])
def test_fifo_and_dev_zero_are_refused_not_read_forever(tmp_path: Path, command: list[str]) -> None:
    """Was: detect on /dev/zero or a FIFO hung forever."""
    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    for source in (fifo, Path("/dev/zero")):
        out = run_main([*command, str(source), "-o", str(tmp_path / "out")] if command[0] != "inspect"
                       else [*command, str(source)])
        assert out.exit_code == 1, out.output
        assert "is not a regular file" in out.stderr and out.stderr.count("\n") == 1, out.stderr


def test_bag_that_rosbags_rejects_is_one_line(tmp_path: Path) -> None:
    """Was: AnyReaderError traceback from `inspect bad.bag` and damaged ROS 2 bag directories."""
    bag = tmp_path / "bad.bag"
    bag.write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 4)
    out = run_main(["inspect", str(bag)])
    assert out.exit_code == 1 and "cannot open as a bag" in out.stderr and out.stderr.count("\n") == 1
    d = tmp_path / "bag2"
    d.mkdir()
    (d / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 5, storage_identifier: mcap}\n")
    out = run_main(["extract", str(d), "-o", str(tmp_path / "x")])
    assert out.exit_code == 1 and "cannot open as a bag" in out.stderr and out.stderr.count("\n") == 1


def test_every_error_is_ours(small_log: Path, tmp_path: Path) -> None:
    """A sample of damaged variants through the CLI: exit 0 or one line and exit 1, never a traceback."""
    from tests.pipeline.io.fuzz import mutant

    data = small_log.read_bytes()
    codes = set()
    for index in range(12):
        _, m, _ = mutant(data, 99, index)
        p = _write(tmp_path, m, f"m{index}.mcap")
        for args in (["inspect", str(p)], ["inspect", "--strict", str(p)],
                     ["extract", str(p), "-o", str(tmp_path / f"x{index}")]):
            out = run_main(args)
            assert out.exit_code in (0, 1) and "Traceback" not in out.stderr, out.stderr
            if out.exit_code == 1:
                assert out.stderr.startswith("pipeline: error: ") and out.stderr.count("\n") == 1, out.stderr
            codes.add(out.exit_code)
    assert codes == {0, 1}


def test_a_hostile_layout_gives_a_part_order_never_a_keyerror() -> None:
    """Was: 1 KeyError in extract.py (part order)."""
    from pipeline.perception.extraction import layout_part_order

    for layout in (b'{"parts": [{"name": "a"}, {"name": "a"}, {"nom": "b"}, 7, {"name": 3}]}', b'{"parts": 5}',
                   b"[1, 2]", b"\xff", b'{"parts": [' * 5000):
        order = layout_part_order(C.LogHeader(attachments={C.ATTACHMENT_FIDUCIALS: layout}))
        assert order in ([], ["a", "a", "3"])


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["ros2", "ros1"])
def test_damaged_bags_are_one_line_or_read_as_far_as_they_go(tmp_path: Path, kind: str) -> None:
    """rosbags reads the container: a damaged one is one line, or read up to the damage and said."""
    from rosbags.typesys import Stores, get_typestore

    from tests.pipeline.stages.test_extract import _bag_messages

    store = get_typestore(Stores.ROS2_HUMBLE if kind == "ros2" else Stores.ROS1_NOETIC)
    if kind == "ros2":
        from rosbags.rosbag2 import Writer

        path, writer = tmp_path / "bag2", Writer(tmp_path / "bag2", version=8)
    else:
        from rosbags.rosbag1 import Writer as Writer1

        path, writer = tmp_path / "run.bag", Writer1(tmp_path / "run.bag")
    with writer:
        c_cmd = writer.add_connection("/cmd", "sensor_msgs/msg/JointState", typestore=store)
        c_obs = writer.add_connection("/markers", "geometry_msgs/msg/PoseArray", typestore=store)
        ser = store.serialize_cdr if kind == "ros2" else store.serialize_ros1
        for t, cmd, arr in _bag_messages(store, 40):
            writer.write(c_cmd, t, ser(cmd, "sensor_msgs/msg/JointState"))
            writer.write(c_obs, t, ser(arr, "geometry_msgs/msg/PoseArray"))
    data_file = next(p for p in path.iterdir() if p.suffix in (".mcap", ".db3")) if kind == "ros2" else path
    original = data_file.read_bytes()
    outcomes = set()
    for k, at in enumerate(range(200, len(original) - 10, max(1, len(original) // 25))):
        data_file.write_bytes(original[:at] + bytes(64) + original[at + 64:])
        res = run_main(["extract", str(path), "-o", str(tmp_path / f"x{k}"), "--command-topic", "/cmd",
                        "--observed-topic", "/markers"])
        assert res.exit_code in (0, 1) and "Traceback" not in res.stderr, res.stderr
        if res.exit_code == 1:
            assert res.stderr.startswith("pipeline: error: ") and res.stderr.count("\n") == 1, res.stderr
        outcomes.add(res.exit_code)
        res = run_main(["inspect", str(path)])
        assert res.exit_code in (0, 1) and "Traceback" not in res.stderr, res.stderr
    assert outcomes == {0, 1}  # read around the damage, or refused in one line
