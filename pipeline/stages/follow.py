"""``pipeline detect LOG --follow``: watch a log while it is written.

The log is read as its writer completes chunks (`pipeline.io.follow.GrowingLog`), each step is
extracted as soon as it is paired (the same `extract_messages` as `pipeline extract`), and goes to
a `Monitor` at once; every event is handed to `on_event` when it opens or changes, with the step at
which it was seen. When the log is finished (or the writer has been idle for `idle_timeout_s`), the
extraction is stored where `detect` keeps the extractions of logs, and the run directory is written
by `run_detect` from it: the same files as a run on the finished log, and the same events.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from itertools import chain
from pathlib import Path

from pipeline.errors import LogFormatError
from pipeline.io import contracts as C
from pipeline.io.extracted import write_extracted
from pipeline.io.files import file_digest
from pipeline.io.follow import GrowingLog
from pipeline.io.logs import LogDamage
from pipeline.io.schemas import load_schema
from pipeline.monitor import Event, Monitor, MonitorParams
from pipeline.perception.extraction import (
    ExtractParams,
    StepSeen,
    extract_messages,
    layout_part_order,
    plan_extraction,
)
from pipeline.stages.detect import cache_directory, run_detect
from pipeline.stages.extract import extract_result
from pipeline.transforms import matrix_from_pose


@dataclass(frozen=True)
class LiveEvent:
    """An event as it was seen while following: the step the monitor had reached, and the wall
    clock seconds since following started."""

    step: int
    seconds: float
    event: Event


@dataclass(frozen=True)
class FollowResult:
    summary: C.DetectSummary
    finished: bool  # the writer ended the log (else it went idle)
    live: list[LiveEvent]
    steps_live: int


def run_follow(log: Path, out_dir: Path, params: MonitorParams, *, cache_root: Path, initial: Path | None = None,
               force: bool = False, idle_timeout_s: float = 30.0, poll_s: float = 0.05,
               on_event: Callable[[LiveEvent], None] | None = None,
               on_step: Callable[[int], None] | None = None,
               extract_params: ExtractParams | None = None) -> FollowResult:
    """Follow `log` while it is written (see the module's docstring); `on_step(step)` after each step."""
    log = Path(log)
    t0 = time.monotonic()
    growing = GrowingLog(log, idle_timeout_s=idle_timeout_s, poll_s=poll_s)
    ex_params = extract_params or ExtractParams()
    messages = growing.messages()
    first = next(messages, None)  # the header and the first chunk's channels are known from here on
    if first is None:
        raise LogFormatError(f"{log}: no message was written" + (f" for {idle_timeout_s:g} s" if growing.idle else ""))
    plan = plan_extraction(growing.topics, ex_params, log=str(log))
    layout = growing.header.json_attachment(C.ATTACHMENT_FIDUCIALS) if plan.use_images else None
    monitor = Monitor(load_schema(initial), params=params) if initial is not None else Monitor(params=params)
    live: list[LiveEvent] = []

    def step(seen: StepSeen) -> None:
        observations = {p: matrix_from_pose(t, q) for p, (t, q) in seen.poses.items()}
        result = monitor.update(seen.step, seen.actions, observations)
        for e in result.events:
            ev = LiveEvent(seen.step, time.monotonic() - t0, e)
            live.append(ev)
            if on_event is not None:
                on_event(ev)
        if on_step is not None:
            on_step(seen.step)

    def wanted() -> Iterator[C.LogMessage]:
        for m in chain([first], messages):
            if m.topic in plan.topics:
                yield m

    ex = extract_messages(wanted(), plan, ex_params, log=str(log), layout=layout,
                          part_order=layout_part_order(growing.header), on_step=step)
    result = extract_result(log, ex_params, ex, LogDamage(), truncated=not growing.finished)
    cache = cache_directory(log, Path(cache_root), file_digest(log), ex_params)
    write_extracted(result, cache)
    summary = run_detect(log, out_dir, params, cache_root=cache_root, initial=initial, force=force,
                         extract_params=ex_params)
    return FollowResult(summary, growing.finished, live, result.summary.steps)
