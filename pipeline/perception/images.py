"""Camera frames from log messages: ``sensor_msgs/CompressedImage`` (PNG, JPEG) and raw ``sensor_msgs/Image``."""
from __future__ import annotations

import struct
import zlib
from typing import Any

import cv2
import numpy as np

from pipeline.errors import InputFileError
from pipeline.io.contracts import LogMessage

_RAW_CHANNELS = {"mono8": 1, "8UC1": 1, "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "8UC3": 3}

#: a frame with more pixels than this is not decoded (a decompression bomb fits in a few kB)
MAX_IMAGE_PIXELS = 64 * 1024 * 1024
MIN_IMAGE_SIDE = 8


class ImageTooLarge(InputFileError):
    """A compressed frame whose header declares more than `MAX_IMAGE_PIXELS`."""


def compressed_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` from a PNG's or JPEG's header, without decoding it; None if it is
    neither (or its header is damaged)."""
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24 and data[12:16] == b"IHDR":
        w, h = struct.unpack(">II", data[16:24])
        return int(w), int(h)
    if data[:2] == b"\xff\xd8":
        pos = 2
        while pos + 4 <= len(data):
            if data[pos] != 0xFF:
                return None
            marker = data[pos + 1]
            if marker == 0xFF:  # fill byte
                pos += 1
                continue
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                pos += 2
                continue
            (length,) = struct.unpack(">H", data[pos + 2:pos + 4])
            if length < 2:
                return None
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):  # start of frame
                if pos + 9 > len(data):
                    return None
                h, w = struct.unpack(">HH", data[pos + 5:pos + 9])
                return int(w), int(h)
            pos += 2 + length
    return None


def _png_intact(data: bytes) -> bool:
    """Whether every chunk of a PNG has its length within the file and a matching CRC (libpng would
    otherwise print its complaint on stderr before failing)."""
    pos = 8
    while pos + 12 <= len(data):
        (n,) = struct.unpack_from(">I", data, pos)
        if n > len(data) - pos - 12:
            return False
        if zlib.crc32(data[pos + 4:pos + 8 + n]) != struct.unpack_from(">I", data, pos + 8 + n)[0]:
            return False
        if data[pos + 4:pos + 8] == b"IEND":
            return True
        pos += 12 + n
    return False


def _checked(data: bytes) -> np.ndarray | None:
    if data[:8] == b"\x89PNG\r\n\x1a\n" and not _png_intact(data):
        return None
    size = compressed_size(data)
    if size is None:
        return None
    w, h = size
    if w * h > MAX_IMAGE_PIXELS:
        raise ImageTooLarge(f"declares {w}x{h} pixels, more than the cap of {MAX_IMAGE_PIXELS >> 20} M")
    if min(w, h) < MIN_IMAGE_SIDE:
        return None
    return np.frombuffer(data, np.uint8)


def decode_gray(data: bytes) -> np.ndarray | None:
    """``(h, w)`` uint8 grey image from compressed image bytes (PNG, JPEG); None if undecodable;
    `ImageTooLarge` if its header declares more than `MAX_IMAGE_PIXELS` (checked before decoding)."""
    buf = _checked(data)
    if buf is None:
        return None
    try:
        img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)
    except cv2.error:
        return None
    return img if img is not None and img.size else None


def decode_bgr(data: bytes) -> np.ndarray | None:
    """``(h, w, 3)`` uint8 BGR image from compressed image bytes; None if undecodable (see `decode_gray`)."""
    buf = _checked(data)
    if buf is None:
        return None
    try:
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    except cv2.error:
        return None
    return img if img is not None and img.size else None


def gray_from_raw(msg: Any) -> np.ndarray | None:
    """Grey image from a raw ``sensor_msgs/Image`` with 8-bit channels; None if it cannot be read."""
    channels = _RAW_CHANNELS.get(msg.encoding)
    if channels is None:
        return None
    w, h, step = int(msg.width), int(msg.height), int(msg.step)
    if w * h > MAX_IMAGE_PIXELS or min(w, h) < MIN_IMAGE_SIDE:
        return None
    data = np.frombuffer(bytes(msg.data), np.uint8)
    if data.size < step * h or step < w * channels:
        return None
    img = data[: msg.step * msg.height].reshape(msg.height, msg.step)[:, : msg.width * channels]
    img = img.reshape(msg.height, msg.width, channels)
    if channels == 1:
        return np.ascontiguousarray(img[:, :, 0])
    code = {("rgb8", 3): cv2.COLOR_RGB2GRAY, ("rgba8", 4): cv2.COLOR_RGBA2GRAY,
            ("bgra8", 4): cv2.COLOR_BGRA2GRAY}.get((msg.encoding, channels), cv2.COLOR_BGR2GRAY)
    return cv2.cvtColor(np.ascontiguousarray(img), code)


def gray_from_message(m: LogMessage) -> np.ndarray | None:
    """The grey frame of an image message (compressed or raw); None if it cannot be decoded."""
    try:
        if m.typename.endswith("CompressedImage"):
            return decode_gray(bytes(m.message.data))
        return gray_from_raw(m.message)
    except (AttributeError, TypeError, ValueError):  # a message without an image's fields
        return None


def bgr_from_message(m: LogMessage) -> np.ndarray | None:
    """The colour frame of an image message (a raw grey frame is expanded); None if undecodable."""
    try:
        if m.typename.endswith("CompressedImage"):
            return decode_bgr(bytes(m.message.data))
        gray = gray_from_raw(m.message)
    except (AttributeError, TypeError, ValueError):
        return None
    return None if gray is None else cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
