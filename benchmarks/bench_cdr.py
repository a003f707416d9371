"""Decoding a log's messages: our strict CDR decoders (`pipeline.io.cdr`) against mcap_ros2's
generic decoder, same messages, same process, and a check that both give the same values.

    python benchmarks/bench_cdr.py [--steps 100]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory

from pipeline.io import cdr
from pipeline.io import mcap_records as R
from recorder.arms import load_arm
from recorder.babble import ObserveMode, RecordSettings, record
from recorder.scenarios import load_scenario


def plain(x: Any) -> Any:
    if isinstance(x, (list, tuple)):
        return [plain(v) for v in x]
    if getattr(type(x), "__slots__", None) and not isinstance(x, (bytes, str)):  # mcap_ros2's classes
        return {k: plain(getattr(x, k)) for k in type(x).__slots__}
    if isinstance(x, SimpleNamespace):
        return {k: plain(v) for k, v in vars(x).items()}
    return x


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=100)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "log.mcap"
        arm = load_arm("sturm6", fiducials=None, workdir=Path(tmp))
        record(arm, load_scenario("babble", arm), RecordSettings(steps=args.steps, observe=ObserveMode.SYNTHETIC,
                                                                 noise_mm=5.0, teleport=True), log)
        schemas: dict[int, R.SchemaRecord] = {}
        channels: dict[int, R.ChannelRecord] = {}
        messages: list[tuple[R.SchemaRecord, bytes]] = []
        with open(log, "rb") as f:
            for rec in R.Scan(f).records():
                if isinstance(rec, R.SchemaRecord):
                    schemas[rec.id] = rec
                elif isinstance(rec, R.ChannelRecord):
                    channels[rec.id] = rec
                elif isinstance(rec, R.MessageRecord):
                    messages.append((schemas[channels[rec.channel_id].schema_id], rec.data))
    factory = DecoderFactory()
    ours = {s.id: cdr.decoder_for(s.name, s.data) for s in schemas.values()}
    theirs = {s.id: factory.decoder_for("cdr", Schema(id=s.id, name=s.name, encoding=s.encoding, data=s.data))
              for s in schemas.values()}
    assert all(d is not None for d in ours.values()), "a standard type without a fast decoder"
    for s, data in messages:
        assert plain(ours[s.id](data)) == plain(theirs[s.id](data)), s.name  # type: ignore[misc]
    timings = {}
    for name, decoders in (("mcap_ros2", theirs), ("pipeline.io.cdr", ours)):
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            for s, data in messages:
                decoders[s.id](data)  # type: ignore[misc]
            best = min(best, time.perf_counter() - t0)
        timings[name] = best
    n = len(messages)
    print(f"{n} messages of {len(schemas)} types ({args.steps} steps, sturm6, fast mode), equal values")
    for name, t in timings.items():
        print(f"  {name:16s} {t * 1e3:8.1f} ms  {t / n * 1e6:6.1f} us/message")
    print(f"  ratio: ours is {timings['mcap_ros2'] / timings['pipeline.io.cdr']:.1f}x faster")


if __name__ == "__main__":
    main()
