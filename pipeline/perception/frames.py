"""Decoding and detecting camera frames, one at a time or ahead of the extraction in a process pool.

`frame_outcome` is what the extraction does with one frame: decode it to grey and find the markers
and part poses (`pipeline.perception.markers.ImageDetector`). `FramePool` does the same for the
frames of a message stream in worker processes, ahead of the extraction's loop: it passes the
messages through in their order and starts each frame's work as it goes by (with the camera
intrinsics valid at that point of the stream, as the loop will have them), at most `ahead` frames
before the loop asks for them (memory stays bounded); the loop takes each frame's outcome in order.
The outcomes are the same as one at a time: detection is deterministic.
"""
from __future__ import annotations

import multiprocessing as mp
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from typing import Any

import numpy as np

from pipeline.io import contracts as C
from pipeline.perception.images import ImageTooLarge, decode_gray, gray_from_message
from pipeline.perception.markers import FiducialLayout, FrameResult, ImageDetector

#: a frame as the work needs it: ("compressed", PNG/JPEG bytes) or ("gray", array) or ("bad", why)
Payload = tuple[str, Any]
#: ("ok", (FrameResult, each part's checked (t, q) or why it is invalid)), ("image", why the frame
#: cannot be used) or ("opencv", OpenCV's complaint)
Outcome = tuple[str, Any]


def payload_of(m: C.LogMessage) -> Payload:
    """What the work on a frame message needs (raw images are converted here, compressed ones in the work)."""
    if m.typename.endswith("CompressedImage"):
        try:
            return "compressed", bytes(m.message.data)
        except (AttributeError, TypeError):
            return "bad", "does not decode"
    try:
        gray = gray_from_message(m)
    except ImageTooLarge as exc:
        return "bad", str(exc)
    return ("gray", gray) if gray is not None else ("bad", "does not decode")


def frame_outcome(detector: ImageDetector, payload: Payload, k_matrix: np.ndarray, dist: np.ndarray | None) -> Outcome:
    import cv2

    kind, data = payload
    if kind == "bad":
        return "image", data
    gray = data
    if kind == "compressed":
        try:
            gray = decode_gray(data)
        except ImageTooLarge as exc:
            return "image", str(exc)
        if gray is None:
            return "image", "does not decode"
    try:
        found: FrameResult = detector.detect_frame(gray, k_matrix, dist)
    except cv2.error as exc:  # OpenCV on a frame or intrinsics it cannot use
        return "opencv", str(exc).strip()[-80:]
    from pipeline.perception.extraction import _NAN3, _NAN4, Invalid, checked_pose

    checked: list[tuple[tuple[float, ...], tuple[float, ...]] | str] = []
    for o in found.parts:  # checked here: in a worker process, this is work the extraction loop is spared
        if not np.all(np.isfinite(o.cam_from_part)):
            checked.append((_NAN3, _NAN4))  # not seen: counted as such by the loop
            continue
        try:
            checked.append(checked_pose(o.cam_from_part))
        except Invalid as exc:
            checked.append(str(exc))
    return "ok", (found, checked)


_WORKER_DETECTOR: ImageDetector | None = None


def _start_worker(layout: FiducialLayout) -> None:
    global _WORKER_DETECTOR
    _WORKER_DETECTOR = ImageDetector(layout)


def _work(payload: Payload, k_matrix: np.ndarray, dist: np.ndarray | None) -> Outcome:
    assert _WORKER_DETECTOR is not None
    return frame_outcome(_WORKER_DETECTOR, payload, k_matrix, dist)


class FramePool:
    """Frames of a stream decoded and detected in `jobs` worker processes, ahead of the loop."""

    def __init__(self, layout: FiducialLayout, *, jobs: int, frame_topic: str, camera_info_topic: str,
                 ahead: int | None = None) -> None:
        from pipeline.perception.extraction import Invalid, intrinsics_of

        self._invalid, self._intrinsics_of = Invalid, intrinsics_of
        self.frame_topic, self.camera_info_topic = frame_topic, camera_info_topic
        self.ahead = ahead or 4 * jobs
        self._pool = ProcessPoolExecutor(jobs, mp_context=mp.get_context("fork"), initializer=_start_worker,
                                         initargs=(layout,))
        self._futures: dict[int, Future[Outcome]] = {}

    def feed(self, messages: Iterable[C.LogMessage | C.LogGap]) -> Iterator[C.LogMessage | C.LogGap]:
        """`messages` in their order; each frame's work started as it goes by."""
        buffer: deque[C.LogMessage | C.LogGap] = deque()
        in_buffer = 0
        k_matrix: np.ndarray | None = None
        dist: np.ndarray | None = None
        for m in messages:
            if isinstance(m, C.LogMessage) and m.topic == self.camera_info_topic:
                try:
                    k_matrix, dist = self._intrinsics_of(m.message)
                except self._invalid:
                    pass  # the loop drops it too, and keeps the last valid intrinsics
            elif isinstance(m, C.LogMessage) and m.topic == self.frame_topic and k_matrix is not None:
                self._futures[id(m)] = self._pool.submit(_work, payload_of(m), k_matrix, dist)
                in_buffer += 1
            buffer.append(m)
            while in_buffer > self.ahead:
                out = buffer.popleft()
                in_buffer -= int(id(out) in self._futures)
                yield out
        while buffer:
            yield buffer.popleft()

    def take(self, m: C.LogMessage) -> Future[Outcome] | None:
        """The work on frame `m` (None if none was started: no valid intrinsics before it)."""
        return self._futures.pop(id(m), None)

    def close(self) -> None:
        for f in self._futures.values():
            f.cancel()
        self._futures.clear()
        self._pool.shutdown(wait=True, cancel_futures=True)
