"""Camera frames from log messages: ``sensor_msgs/CompressedImage`` (PNG, JPEG) and raw ``sensor_msgs/Image``."""
from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from pipeline.io.contracts import LogMessage

_RAW_CHANNELS = {"mono8": 1, "8UC1": 1, "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "8UC3": 3}


def decode_gray(data: bytes) -> np.ndarray | None:
    """``(h, w)`` uint8 grey image from compressed image bytes (PNG, JPEG); None if undecodable."""
    try:
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    except cv2.error:
        return None


def decode_bgr(data: bytes) -> np.ndarray | None:
    """``(h, w, 3)`` uint8 BGR image from compressed image bytes; None if undecodable."""
    try:
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error:
        return None


def gray_from_raw(msg: Any) -> np.ndarray | None:
    """Grey image from a raw ``sensor_msgs/Image`` with 8-bit channels; None if it cannot be read."""
    channels = _RAW_CHANNELS.get(msg.encoding)
    if channels is None:
        return None
    data = np.frombuffer(bytes(msg.data), np.uint8)
    if data.size < msg.step * msg.height or msg.step < msg.width * channels:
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
    if m.typename.endswith("CompressedImage"):
        return decode_gray(bytes(m.message.data))
    return gray_from_raw(m.message)


def bgr_from_message(m: LogMessage) -> np.ndarray | None:
    """The colour frame of an image message (a raw grey frame is expanded); None if undecodable."""
    if m.typename.endswith("CompressedImage"):
        return decode_bgr(bytes(m.message.data))
    gray = gray_from_raw(m.message)
    return None if gray is None else cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
