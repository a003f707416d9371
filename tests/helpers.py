from __future__ import annotations

import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from recorder.arms import ArmModel, load_arm
from recorder.babble import ObserveMode, RecordSettings, RecordSummary, record
from recorder.scenarios import load_scenario


def record_log(path: Path, *, arm: str = "sturm6", scenario: str = "babble", steps: int = 30, seed: int = 0,
               observe: ObserveMode = ObserveMode.SYNTHETIC, **settings: object) -> RecordSummary:
    """Record a log with the recorder's library API (as ``recorder record`` does)."""
    with tempfile.TemporaryDirectory() as tmp:
        model = load_arm(arm, fiducials=None, workdir=Path(tmp))
        scen = load_scenario(scenario, model)
        return record(model, scen, RecordSettings(steps=steps, seed=seed, observe=observe, **settings), path)  # type: ignore[arg-type]


@pytest.fixture
def arm_workdir() -> Iterator[Path]:
    with tempfile.TemporaryDirectory() as tmp:
        yield Path(tmp)


def load(name: str, workdir: Path) -> ArmModel:
    return load_arm(name, fiducials=None, workdir=workdir)


def strip_ground_truth(src: Path, dst: Path) -> None:
    """Copy a log without its ground-truth topics, attachments and recording metadata (raw
    records, no re-encoding)."""
    from mcap.records import Attachment, Channel, Message, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import Writer

    from pipeline.io import contracts as C

    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        writer = Writer(f_out)
        writer.start(profile="ros2", library="test")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        schemas: dict[int, Schema] = {}
        for rec in StreamReader(f_in).records:
            if isinstance(rec, Attachment) and rec.name not in C.GROUND_TRUTH_ATTACHMENTS:
                writer.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
            elif isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel) and rec.topic not in C.GROUND_TRUTH_TOPICS:
                s = schemas[rec.schema_id]
                if s.id not in schema_ids:
                    schema_ids[s.id] = writer.register_schema(s.name, s.encoding, s.data)
                channel_ids[rec.id] = writer.register_channel(rec.topic, rec.message_encoding,
                                                                 schema_ids[s.id])
            elif isinstance(rec, Message) and rec.channel_id in channel_ids:
                writer.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data, rec.publish_time)
        writer.finish()


def copy_log(src: Path, dst: Path, *, drop_attachments: tuple[str, ...] = ()) -> None:
    """Copy a log record by record (no re-encoding), without the attachments named."""
    from mcap.records import Attachment, Channel, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import Writer

    with open(src, "rb") as f_in, open(dst, "wb") as f_out:
        writer = Writer(f_out)
        writer.start(profile="ros2", library="test")
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        schemas: dict[int, Schema] = {}
        for rec in StreamReader(f_in).records:
            if isinstance(rec, Attachment) and rec.name not in drop_attachments:
                writer.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
            elif isinstance(rec, Metadata):
                writer.add_metadata(rec.name, rec.metadata)
            elif isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                s = schemas[rec.schema_id]
                if s.id not in schema_ids:
                    schema_ids[s.id] = writer.register_schema(s.name, s.encoding, s.data)
                channel_ids[rec.id] = writer.register_channel(rec.topic, rec.message_encoding, schema_ids[s.id])
            elif isinstance(rec, Message) and rec.channel_id in channel_ids:
                writer.add_message(channel_ids[rec.channel_id], rec.log_time, rec.data, rec.publish_time)
        writer.finish()


def run_main(args: list[str], *, program: str = "pipeline") -> Any:
    """Run a program's entry point (`pipeline.cli.main.main` or `recorder.cli.main`: our errors become
    one line on stderr and exit code 1) under CliRunner's captured streams; returns its Result."""
    import sys

    import click
    from click.testing import CliRunner

    @click.command(context_settings={"ignore_unknown_options": True})
    @click.argument("argv", nargs=-1, type=click.UNPROCESSED)
    def entry(argv: tuple[str, ...]) -> None:
        if program == "pipeline":
            from pipeline.cli.main import main
        else:
            from recorder.cli import main
        saved = sys.argv
        sys.argv = [program, *argv]
        try:
            main()
        finally:
            sys.argv = saved

    return CliRunner().invoke(entry, args)
