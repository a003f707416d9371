"""Bag mutants for the fuzzer (`tests.pipeline.io.fuzz`): a ROS 1 ``.bag`` and a ROS 2 (SQLite) bag
directory made from a fuzz log, and structural mutations of them.

A bag is a dict of file name -> bytes (one ``.bag`` file, or a directory's ``metadata.yaml`` and
``.db3``). Bags carry no payload checksums: a flipped bit in a message changes a value and no
reader can tell (`SILENT_IS_UNDETECTABLE`); the fuzzer counts those changes instead of failing on them.
"""
from __future__ import annotations

import shutil
import struct
from collections.abc import Callable
from pathlib import Path

import numpy as np

Bag = dict[str, bytes]
BagMutation = Callable[[Bag, np.random.Generator], Bag]


def make_bags(log: Path, directory: Path) -> dict[str, Bag]:
    """``bag1`` (ROS 1, uncompressed chunks) and ``bag2`` (rosbag2, SQLite) holding every message of `log`."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    store1 = get_typestore(Stores.ROS1_NOETIC)
    if "tf2_msgs/msg/TFMessage" not in store1.types:  # the fuzz logs' observations are TF messages
        from rosbags.typesys import get_types_from_msg

        store1.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage"))
    directory.mkdir(parents=True, exist_ok=True)
    p1, p2 = directory / "bag1.bag", directory / "bag2"
    p1.unlink(missing_ok=True)
    shutil.rmtree(p2, ignore_errors=True)
    with AnyReader([log], default_typestore=store) as reader, Writer1(p1) as w1, \
            Writer2(p2, version=8, storage_plugin=StoragePlugin.SQLITE3) as w2:
        conns1, conns2 = {}, {}
        for c in reader.connections:
            conns1[c.id] = w1.add_connection(c.topic, c.msgtype, typestore=store1)
            conns2[c.id] = w2.add_connection(c.topic, c.msgtype, typestore=store)
        for c, t, raw in reader.messages():
            w2.write(conns2[c.id], t, raw)
            msg1 = _as_ros1(store.deserialize_cdr(raw, c.msgtype), store1)
            w1.write(conns1[c.id], t, store1.serialize_ros1(msg1, c.msgtype))
    bag2 = {p.name: p.read_bytes() for p in p2.iterdir()}
    return {"bag1": {"run.bag": p1.read_bytes()}, "bag2": bag2}


def _as_ros1(value: object, store1: object) -> object:
    """A ROS 2 message object as the ROS 1 type of the same name (fields by name, whatever their case;
    ROS 1's header ``seq`` set to 0)."""
    import dataclasses

    if not dataclasses.is_dataclass(value) or isinstance(value, type):
        return value
    typename = type(value).__msgtype__  # type: ignore[attr-defined]
    cls = store1.types[typename]  # type: ignore[attr-defined]
    have = {f.name.lower(): getattr(value, f.name) for f in dataclasses.fields(value)}  # CameraInfo: d / D
    args = {}
    for f in dataclasses.fields(cls):
        v = have.get(f.name.lower(), 0)
        args[f.name] = [_as_ros1(x, store1) for x in v] if isinstance(v, list) else _as_ros1(v, store1)
    return cls(**args)


def write_bag(directory: Path, stem: str, bag: Bag) -> Path:
    """The bag's files under `directory` (a ``.bag`` file, or a bag directory); returns its path."""
    if set(bag) == {"run.bag"}:
        path = directory / f"{stem}.bag"
        path.write_bytes(bag["run.bag"])
        return path
    path = directory / stem
    shutil.rmtree(path, ignore_errors=True)
    path.mkdir(parents=True)
    for name, data in bag.items():
        (path / name).write_bytes(data)
    return path


def remove_bag(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def _data_name(bag: Bag) -> str:
    return next(n for n in bag if n.endswith((".bag", ".db3")))


# --- mutations of any bag ------------------------------------------------------------------------
def bag_bit_flips(bag: Bag, rng: np.random.Generator) -> Bag:
    name = _data_name(bag)
    out = bytearray(bag[name])
    for _ in range(int(rng.integers(1, 9))):
        k = int(rng.integers(len(out)))
        out[k] ^= 1 << int(rng.integers(8))
    return {**bag, name: bytes(out)}


def bag_zeroed(bag: Bag, rng: np.random.Generator) -> Bag:
    name = _data_name(bag)
    data = bag[name]
    a = int(rng.integers(len(data)))
    n = int(rng.choice([4, 16, 64, 512, 4096]))
    return {**bag, name: data[:a] + bytes(min(n, len(data) - a)) + data[a + n:]}


def bag_truncated(bag: Bag, rng: np.random.Generator) -> Bag:
    name = _data_name(bag)
    data = bag[name]
    return {**bag, name: data[:int(rng.integers(1, len(data)))]}


# --- rosbag2: SQLite pages and metadata.yaml -----------------------------------------------------
def sqlite_page(bag: Bag, rng: np.random.Generator) -> Bag:
    """A page of the SQLite file damaged: zeroed, filled with noise, or its header garbled."""
    name = next((n for n in bag if n.endswith(".db3")), None)
    if name is None:
        return bag_bit_flips(bag, rng)
    data = bytearray(bag[name])
    (size,) = struct.unpack_from(">H", data, 16)
    size = 65536 if size == 1 else size
    pages = max(1, len(data) // size)
    k = int(rng.integers(pages))
    start = k * size
    what = int(rng.integers(3))
    if what == 0:
        data[start:start + size] = bytes(len(data[start:start + size]))
    elif what == 1:
        n = len(data[start:start + size])
        data[start:start + size] = bytes(rng.integers(0, 256, n, dtype=np.uint8))
    else:
        at = start + (100 if k == 0 else 0) + int(rng.integers(12))
        data[at] = int(rng.integers(256))
    return {**bag, name: bytes(data)}


def metadata_yaml(bag: Bag, rng: np.random.Generator) -> Bag:
    """metadata.yaml missing, not YAML, or with wrong values (counts, a type, the storage, a file name)."""
    if "metadata.yaml" not in bag:
        return ros1_record(bag, rng)
    text = bag["metadata.yaml"].decode()
    what = int(rng.integers(6))
    if what == 0:
        return {n: d for n, d in bag.items() if n != "metadata.yaml"}
    if what == 1:
        return {**bag, "metadata.yaml": b"rosbag2_bagfile_information: [\x00\xff"}
    import re

    if what == 2:
        text = re.sub(r"message_count: \d+", lambda m: f"message_count: {int(rng.integers(0, 10**6))}", text)
    elif what == 3:
        text = text.replace("sensor_msgs/msg/JointState", "geometry_msgs/msg/PoseArray", 1)
    elif what == 4:
        text = text.replace("storage_identifier: sqlite3", "storage_identifier: mcap")
    else:
        text = re.sub(r"relative_file_paths:\n  - .*", "relative_file_paths:\n  - missing.db3", text)
    return {**bag, "metadata.yaml": text.encode()}


# --- ROS 1: index, chunk info and connection records ---------------------------------------------
def _ros1_records(data: bytes) -> list[tuple[int, int, int, int]]:
    """(offset, op, header length, data length) of a ROS 1 bag's top-level records."""
    out, pos = [], 13
    while pos + 8 <= len(data):
        (hlen,) = struct.unpack_from("<I", data, pos)
        if pos + 4 + hlen + 4 > len(data):
            break
        header = data[pos + 4:pos + 4 + hlen]
        op = -1
        k = 0
        while k + 4 <= len(header):
            (flen,) = struct.unpack_from("<I", header, k)
            field = header[k + 4:k + 4 + flen]
            if field.startswith(b"op="):
                op = field[3]
            k += 4 + flen
        (dlen,) = struct.unpack_from("<I", data, pos + 4 + hlen)
        out.append((pos, op, hlen, dlen))
        pos += 8 + hlen + dlen
    return out


def ros1_record(bag: Bag, rng: np.random.Generator) -> Bag:
    """In a ROS 1 bag, an index, chunk info, connection or chunk record changed: a byte of its header
    fields, of its data, or a count or offset field set to a huge value."""
    if "run.bag" not in bag:
        return sqlite_page(bag, rng)
    data = bytearray(bag["run.bag"])
    recs = [r for r in _ros1_records(bytes(data)) if r[1] in (0x03, 0x04, 0x05, 0x06, 0x07)]
    pos, op, hlen, dlen = recs[int(rng.integers(len(recs)))]
    what = int(rng.integers(3))
    if what == 0:  # a byte of the header (a field's name, value or length)
        k = pos + 4 + int(rng.integers(hlen))
        data[k] ^= 1 << int(rng.integers(8))
    elif what == 1 and dlen:  # a byte of its data (an index entry, a connection's definition, ...)
        k = pos + 8 + hlen + int(rng.integers(dlen))
        data[k] = int(rng.integers(256))
    else:  # a 4- or 8-byte field of the header set huge (count=, size=, index_pos=, chunk_pos=, ...)
        header = bytes(data[pos + 4:pos + 4 + hlen])
        spots, k = [], 0
        while k + 4 <= len(header):
            (flen,) = struct.unpack_from("<I", header, k)
            field = header[k + 4:k + 4 + flen]
            eq = field.find(b"=")
            if eq > 0 and len(field) - eq - 1 in (4, 8):
                spots.append((pos + 4 + k + 4 + eq + 1, len(field) - eq - 1))
            k += 4 + flen
        if not spots:
            return bag_bit_flips(bag, rng)
        at, n = spots[int(rng.integers(len(spots)))]
        value = [2**(8 * n) - 1, 2**(8 * n - 1), int(rng.integers(0, 2**31))][int(rng.integers(3))]
        data[at:at + n] = value.to_bytes(n, "little")
    return {**bag, "run.bag": bytes(data)}


BAG_MUTATIONS: dict[str, BagMutation] = {
    "bag_bit_flips": bag_bit_flips, "bag_zeroed": bag_zeroed, "bag_truncated": bag_truncated,
    "sqlite_page": sqlite_page, "metadata_yaml": metadata_yaml, "ros1_record": ros1_record,
}


def bag_mutant(bag: Bag, seed: int, index: int) -> tuple[str, Bag]:
    """Mutant `index` of a bag: its operation and files (the kinds that do not apply to the bag's
    format fall back to one that does)."""
    rng = np.random.default_rng([seed, index, 2])
    names = list(BAG_MUTATIONS)
    op = names[int(rng.integers(len(names)))]
    if op in ("sqlite_page", "metadata_yaml") and "run.bag" in bag:
        op = "ros1_record"
    elif op == "ros1_record" and "run.bag" not in bag:
        op = ("sqlite_page", "metadata_yaml")[int(rng.integers(2))]
    return op, BAG_MUTATIONS[op](bag, rng)
