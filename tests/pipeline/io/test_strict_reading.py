"""What ``--strict`` refuses beyond a damaged container: a message time beyond the signed 64-bit
clock (F2: was an OverflowError traceback), frames that claim absurd sizes or do not decode and
messages that do not decode (F9: ``inspect --strict`` exited 0 on them)."""
from __future__ import annotations

import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.writer import Writer

from pipeline.io import contracts as C
from pipeline.io import logs as L
from tests.helpers import run_main
from tests.pipeline.io.surgery import as_dict


def _png(w: int, h: int) -> bytes:
    ok, buf = cv2.imencode(".png", np.full((h, w), 128, np.uint8))
    assert ok
    return bytes(buf)


def _claims(w: int, h: int) -> bytes:
    """A PNG whose header (with a valid CRC) declares w x h pixels, with almost no data."""
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return (b"\x89PNG\r\n\x1a\n" + struct.pack(">I", len(ihdr)) + chunk + struct.pack(">I", zlib.crc32(chunk))
            + struct.pack(">I", 0) + b"IEND" + struct.pack(">I", zlib.crc32(b"IEND")))


def _log(path: Path, frames: list[bytes], *, garbage: bool = False) -> Path:
    with L.LogWriter(path) as w:
        for k, data in enumerate(frames):
            w.write(C.TOPIC_IMAGE, C.TYPE_COMPRESSED_IMAGE,
                    {"header": L.header(k + 1, "camera"), "format": "png", "data": data}, k + 1)
    if garbage:  # a String message whose CDR is cut short, written by the mcap library itself
        with open(path, "wb") as f:
            mw = Writer(f)
            mw.start(profile="ros2", library="test")
            sid = mw.register_schema(C.TYPE_STRING, "ros2msg", L.msgdef(C.TYPE_STRING).encode())
            cid = mw.register_channel("/text", "cdr", sid)
            mw.add_message(cid, 1, b"\x00\x01\x00\x00\xff\xff\xff\x7f", 1)
            mw.finish()
    return path


def _strict_fails(log: Path, *words: str) -> None:
    r = run_main(["inspect", str(log), "--strict"])
    assert r.exit_code == 1 and len(r.output.strip().splitlines()) == 1, r.output
    assert "Traceback" not in r.output and all(w in r.output for w in words), r.output


def test_inspect_strict_decodes_every_frame(tmp_path: Path) -> None:
    good = _log(tmp_path / "good.mcap", [_png(64, 48)] * 3)
    assert run_main(["inspect", str(good), "--strict"]).exit_code == 0
    _strict_fails(_log(tmp_path / "huge.mcap", [_png(64, 48), _claims(65535, 65535)]), "invalid", "65535x65535")
    _strict_fails(_log(tmp_path / "broken.mcap", [_png(64, 48), _png(64, 48)[:-30]]), "image", "does not decode")
    assert run_main(["inspect", str(tmp_path / "huge.mcap")]).exit_code == 0  # without --strict: a summary


def test_inspect_strict_decodes_every_message(tmp_path: Path) -> None:
    _strict_fails(_log(tmp_path / "garbage.mcap", [], garbage=True), "undecodable message")


@pytest.mark.slow
def test_a_time_beyond_int64_is_damage_not_a_traceback(small_log: Path, tmp_path: Path) -> None:
    bad = tmp_path / "late.mcap"
    reader = L.LogReader(small_log)
    header = reader.header()
    frames = sum(1 for m in L.LogReader(small_log).messages([C.TOPIC_OBSERVED]))
    k = 0
    with L.LogWriter(bad) as w:
        for name, data in header.metadata.items():
            w.add_metadata(name, data)
        for name, blob in header.attachments.items():
            w.add_attachment(name, blob)
        for m in reader.messages():
            t = m.log_time_ns
            if m.topic == C.TOPIC_OBSERVED:
                k += 1
                t = 2**63 + 5 if k == frames else t  # the last frame
            w.write(m.topic, m.typename, as_dict(m.message), t)
    r = run_main(["extract", str(bad), "-o", str(tmp_path / "x")])
    assert r.exit_code == 0 and "Traceback" not in r.output, r.output
    assert "beyond the signed 64-bit range" in r.output and "1 step(s) lost" in r.output
    for argv in (["extract", str(bad), "-o", str(tmp_path / "y"), "--strict"], ["inspect", str(bad), "--strict"]):
        r = run_main(argv)
        assert r.exit_code == 1 and "beyond the signed 64-bit range" in r.output, r.output


@pytest.mark.slow
def test_a_newline_in_a_topic_name_keeps_the_error_on_one_line(small_log: Path, tmp_path: Path) -> None:
    bad = tmp_path / "topic.mcap"
    reader = L.LogReader(small_log)
    header = reader.header()
    with L.LogWriter(bad) as w:
        for name, data in header.metadata.items():
            w.add_metadata(name, data)
        for name, blob in header.attachments.items():
            w.add_attachment(name, blob)
        for m in reader.messages():
            topic = "/arm/joint\ncommand" if m.topic == C.TOPIC_COMMAND else m.topic
            w.write(topic, m.typename, as_dict(m.message), m.log_time_ns)
    r = run_main(["extract", str(bad), "-o", str(tmp_path / "x")])
    assert r.exit_code == 1 and len(r.output.strip().splitlines()) == 1, r.output
    assert "/arm/joint\\ncommand" in r.output, r.output


def test_a_warning_is_one_line_too(capsys: pytest.CaptureFixture[str]) -> None:
    from pipeline.cli.common import warn

    warn("a topic /arm/joint\ncommand\x1b[2J", program="recorder")
    assert capsys.readouterr().err == "recorder: warning: a topic /arm/joint\\ncommand\\x1b[2J\n"
