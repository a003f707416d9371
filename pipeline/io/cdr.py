"""Strict CDR decoders for the standard ROS 2 messages a babbling log carries.

mcap_ros2 decodes any message definition, one field at a time through generated classes: about
0.7 ms for a ``TFMessage`` of seven transforms, most of what `pipeline extract` spends on a log that
carries poses. The decoders here know the few standard definitions of the log contract and read
them with precompiled `struct` formats (``benchmarks/bench_cdr.py``: the ratio against mcap_ros2),
every length checked against the bytes left before a sequence is read. `decoder_for` returns one
only for a schema whose text is exactly the standard definition (as our recorder writes it); any
other schema is decoded by mcap_ros2. Messages come back as `types.SimpleNamespace` objects with
the fields' names, the values of the same Python types as mcap_ros2's (lists of floats, bytes for
``uint8[]``).
"""
from __future__ import annotations

import struct
from collections.abc import Callable
from types import SimpleNamespace
from typing import Any


class CdrError(ValueError):
    """CDR bytes that do not hold a message of the expected type."""


_FORMATS: dict[str, dict[str, struct.Struct]] = {
    e: {k: struct.Struct(e + k) for k in ("I", "i", "II", "iI", "3d", "4d", "7d", "B")} for e in "<>"}


class _Reader:
    __slots__ = ("data", "pos", "end", "fmt", "order")

    def __init__(self, data: bytes) -> None:
        if len(data) < 4:
            raise CdrError(f"{len(data)} bytes cannot hold a CDR header")
        self.data = data
        self.pos = 4
        self.end = len(data)
        self.order = "<" if data[1] & 1 else ">"
        self.fmt = _FORMATS[self.order]

    def _align(self, size: int) -> None:
        r = (self.pos - 4) % size
        if r:
            self.pos += size - r

    def _need(self, n: int) -> int:
        if n > self.end - self.pos:
            raise CdrError(f"a field needs {n} bytes, {self.end - self.pos} are left")
        p = self.pos
        self.pos += n
        return p

    def u32(self) -> int:
        self._align(4)
        return int(self.fmt["I"].unpack_from(self.data, self._need(4))[0])

    def stamp(self) -> SimpleNamespace:
        self._align(4)
        sec, nanosec = self.fmt["iI"].unpack_from(self.data, self._need(8))
        return SimpleNamespace(sec=sec, nanosec=nanosec)

    def header(self) -> SimpleNamespace:
        stamp = self.stamp()
        return SimpleNamespace(stamp=stamp, frame_id=self.string())

    def string(self) -> str:
        n = self.u32()
        p = self._need(n)
        if n <= 1:
            return ""
        try:
            return self.data[p:p + n - 1].decode("utf-8")
        except UnicodeDecodeError:
            raise CdrError("a string is not UTF-8") from None

    def count(self, item_bytes: int) -> int:
        """A sequence's length, checked against the bytes left (each item needs `item_bytes`)."""
        n = self.u32()
        if n * item_bytes > self.end - self.pos:
            raise CdrError(f"a sequence of {n} items cannot fit in {self.end - self.pos} bytes")
        return n

    def doubles(self, n: int) -> list[float]:
        if n == 0:
            return []
        self._align(8)
        return list(struct.unpack_from(f"{self.order}{n}d", self.data, self._need(8 * n)))

    def double_seq(self) -> list[float]:
        return self.doubles(self.count(8))

    def vector(self, k: int) -> tuple[float, ...]:
        self._align(8)
        return tuple(self.fmt[f"{k}d"].unpack_from(self.data, self._need(8 * k)))

    def octets(self) -> bytes:
        n = self.count(1)
        p = self._need(n)
        return bytes(self.data[p:p + n])

    def u8(self) -> int:
        return int(self.data[self._need(1)])


def _string_msg(r: _Reader) -> Any:
    return SimpleNamespace(data=r.string())


def _joint_state(r: _Reader) -> Any:
    header = r.header()
    names = [r.string() for _ in range(r.count(4))]
    return SimpleNamespace(header=header, name=names, position=r.double_seq(), velocity=r.double_seq(),
                           effort=r.double_seq())


def _tf_message(r: _Reader) -> Any:
    transforms = []
    for _ in range(r.count(72)):
        header = r.header()
        child = r.string()
        x, y, z, qx, qy, qz, qw = r.vector(7)
        transforms.append(SimpleNamespace(
            header=header, child_frame_id=child,
            transform=SimpleNamespace(translation=SimpleNamespace(x=x, y=y, z=z),
                                      rotation=SimpleNamespace(x=qx, y=qy, z=qz, w=qw))))
    return SimpleNamespace(transforms=transforms)


def _camera_info(r: _Reader) -> Any:
    header = r.header()
    height, width = r.u32(), r.u32()
    model = r.string()
    d = r.double_seq()
    k, rect, p = r.doubles(9), r.doubles(9), r.doubles(12)
    bx, by = r.u32(), r.u32()
    roi = SimpleNamespace(x_offset=r.u32(), y_offset=r.u32(), height=r.u32(), width=r.u32(), do_rectify=r.u8() != 0)
    return SimpleNamespace(header=header, height=height, width=width, distortion_model=model, d=d, k=k, r=rect, p=p,
                           binning_x=bx, binning_y=by, roi=roi)


def _compressed_image(r: _Reader) -> Any:
    header = r.header()
    return SimpleNamespace(header=header, format=r.string(), data=r.octets())


def _pose(r: _Reader) -> Any:
    x, y, z, qx, qy, qz, qw = r.vector(7)
    return SimpleNamespace(position=SimpleNamespace(x=x, y=y, z=z),
                           orientation=SimpleNamespace(x=qx, y=qy, z=qz, w=qw))


def _pose_stamped(r: _Reader) -> Any:
    header = r.header()
    return SimpleNamespace(header=header, pose=_pose(r))


def _pose_array(r: _Reader) -> Any:
    header = r.header()
    return SimpleNamespace(header=header, poses=[_pose(r) for _ in range(r.count(56))])


DECODERS: dict[str, Callable[[_Reader], Any]] = {
    "std_msgs/msg/String": _string_msg,
    "sensor_msgs/msg/JointState": _joint_state,
    "tf2_msgs/msg/TFMessage": _tf_message,
    "sensor_msgs/msg/CameraInfo": _camera_info,
    "sensor_msgs/msg/CompressedImage": _compressed_image,
    "geometry_msgs/msg/PoseStamped": _pose_stamped,
    "geometry_msgs/msg/PoseArray": _pose_array,
}


def decoder_for(schema_name: str, schema_text: bytes) -> Callable[[bytes], Any] | None:
    """A decoder of `schema_name` if `schema_text` is its standard definition, else None."""
    read = DECODERS.get(schema_name)
    if read is None:
        return None
    from pipeline.io.logs import msgdef

    try:
        if schema_text.decode("utf-8") != msgdef(schema_name):
            return None
    except (UnicodeDecodeError, KeyError):
        return None

    def decode(data: bytes) -> Any:
        return read(_Reader(data))

    return decode
