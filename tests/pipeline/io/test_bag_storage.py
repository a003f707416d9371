"""A rosbag2 directory's storage checked before it is read: a FIFO in place of the ``.db3`` is
refused in one line (F7: extract and inspect hung on it), a damaged SQLite page is damage that
``--strict`` refuses, and a hostile ``metadata.yaml`` is one line."""
from __future__ import annotations

import os
import signal
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.helpers import run_main

ARGS = ["--command-topic", "/cmd", "--observed-topic", "/markers"]


@pytest.fixture
def no_hang() -> Iterator[None]:
    """A test that would hang fails after 60 s instead."""
    def stop(*_: object) -> None:
        raise TimeoutError("hung")

    old = signal.signal(signal.SIGALRM, stop)
    signal.alarm(60)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def _sqlite_bag(path: Path, n: int = 40) -> Path:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from tests.pipeline.stages.test_extract import _bag_messages

    store = get_typestore(Stores.ROS2_HUMBLE)
    with Writer(path, version=8, storage_plugin=StoragePlugin.SQLITE3) as writer:
        c_cmd = writer.add_connection("/cmd", "sensor_msgs/msg/JointState", typestore=store)
        c_obs = writer.add_connection("/markers", "geometry_msgs/msg/PoseArray", typestore=store)
        for t, cmd, arr in _bag_messages(store, n):
            writer.write(c_cmd, t, store.serialize_cdr(cmd, "sensor_msgs/msg/JointState"))
            writer.write(c_obs, t, store.serialize_cdr(arr, "geometry_msgs/msg/PoseArray"))
    return path


def _one_line(argv: list[str], *words: str) -> None:
    r = run_main(argv)
    assert r.exit_code == 1 and len(r.output.strip().splitlines()) == 1 and "Traceback" not in r.output, r.output
    assert all(w in r.output for w in words), r.output


@pytest.mark.slow
def test_a_fifo_in_place_of_the_database_is_refused(tmp_path: Path, no_hang: None) -> None:
    bag = _sqlite_bag(tmp_path / "bag")
    db = next(bag.glob("*.db3"))
    db.unlink()
    os.mkfifo(db)
    _one_line(["extract", str(bag), "-o", str(tmp_path / "x"), *ARGS], "not a regular file", db.name)
    _one_line(["inspect", str(bag)], "not a regular file")


@pytest.mark.slow
def test_a_damaged_sqlite_page_is_damage(tmp_path: Path, no_hang: None) -> None:
    bag = _sqlite_bag(tmp_path / "bag")
    assert run_main(["extract", str(bag), "-o", str(tmp_path / "good"), *ARGS, "--strict"]).exit_code == 0
    db = next(bag.glob("*.db3"))
    data = bytearray(db.read_bytes())
    page = 4096
    assert len(data) > 3 * page
    data[2 * page + 8:2 * page + 40] = b"\xa5" * 32  # inside a b-tree page: its cell pointers
    db.write_bytes(bytes(data))
    r = run_main(["inspect", str(bag), "--strict"])
    assert r.exit_code == 1 and "SQLite" in r.output and len(r.output.strip().splitlines()) == 1, r.output
    r = run_main(["extract", str(bag), "-o", str(tmp_path / "s"), *ARGS, "--strict"])
    assert r.exit_code == 1 and "--strict" in r.output, r.output
    r = run_main(["extract", str(bag), "-o", str(tmp_path / "x"), *ARGS])
    assert r.exit_code in (0, 1) and "Traceback" not in r.output, r.output
    if r.exit_code == 0:
        assert "SQLite" in r.output  # read as far as it goes, and said


@pytest.mark.parametrize("text,expected", [
    ("a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{chr(98 + k)}: &{chr(98 + k)} [{', '.join(['*' + chr(97 + k)] * 9)}]\n" for k in range(9)),
     "expands to more than"),
    ("rosbag2_bagfile_information: [1, 2\n", "not valid YAML"),
])
def test_a_hostile_metadata_yaml_is_one_line(tmp_path: Path, text: str, expected: str) -> None:
    bag = _sqlite_bag(tmp_path / "bag", n=5)
    (bag / "metadata.yaml").write_text(text)
    _one_line(["inspect", str(bag)], "metadata.yaml", expected)


@pytest.mark.slow
def test_counts_that_disagree_with_the_bag_index_are_damage(tmp_path: Path) -> None:
    """A rosbag2 metadata.yaml or a ROS 1 chunk info record that counts more messages than the
    storage holds: the shortfall is lost messages and damage, and --strict refuses it."""
    import re
    import struct

    from pipeline.io.logs import open_log
    from tests.pipeline.io.fuzz_bags import _ros1_records

    bag = _sqlite_bag(tmp_path / "bag", n=20)
    meta = bag / "metadata.yaml"
    meta.write_text(re.sub(r"message_count: 20\b", "message_count: 25", meta.read_text(), count=1))
    reader = open_log(bag)
    assert sum(1 for _ in reader.messages()) == 40
    assert reader.damage.unaccounted == 1 and sum(reader.damage.topics.values()) == 5, reader.damage
    r = run_main(["extract", str(bag), "-o", str(tmp_path / "x"), *ARGS, "--strict"])
    assert r.exit_code == 1 and "index counts" in r.output, r.output

    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.typesys import Stores, get_typestore

    from tests.pipeline.stages.test_extract import _bag_messages

    store = get_typestore(Stores.ROS1_NOETIC)
    path = tmp_path / "run.bag"
    with Writer1(path) as writer:
        c_cmd = writer.add_connection("/cmd", "sensor_msgs/msg/JointState", typestore=store)
        for t, cmd, _ in _bag_messages(store, 20):
            writer.write(c_cmd, t, store.serialize_ros1(cmd, "sensor_msgs/msg/JointState"))
    data = bytearray(path.read_bytes())
    pos, _, hlen, dlen = next(r for r in _ros1_records(bytes(data)) if r[1] == 0x06)  # a chunk info record
    at = pos + 8 + hlen + 4  # its first (connection, count) entry's count
    struct.pack_into("<I", data, at, struct.unpack_from("<I", data, at)[0] + 3)
    path.write_bytes(bytes(data))
    reader = open_log(path)
    got = sum(1 for _ in reader.messages())
    assert reader.damage.total >= 1 or reader.truncated, (got, reader.damage)
    r = run_main(["inspect", str(path), "--strict"])
    assert r.exit_code == 1 and len(r.output.strip().splitlines()) == 1, r.output
