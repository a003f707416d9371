"""``pipeline inspect LOG``: topics, message counts and recording metadata of a log."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import click

from pipeline.cli.common import emit_json, json_option, strict_option
from pipeline.io.topics import TOPIC_COMMAND


@click.command("inspect", help="Summarise a log: topics, message counts, recording metadata (--strict: read every "
                               "chunk and check its CRC, decode every message and every camera frame, and fail on "
                               "any damage, as extract --strict does).")
@click.argument("log", type=click.Path(path_type=Path))
@strict_option
@json_option
def inspect_command(log: Path, strict: bool, as_json: bool) -> None:
    from pipeline.errors import LogFormatError
    from pipeline.io.logs import open_log
    from pipeline.stages.extract import damage_doc, describe_damage

    reader = open_log(log)
    header = reader.header()
    header_damage = reader.damage
    invalid: dict[str, int] = {}
    reasons: list[str] = []
    if strict:  # every chunk read and checked, every message and frame decoded
        topics = strict_topics(reader, invalid, reasons)
    else:
        topics = reader.topics()
    damage = damage_doc(reader.damage if reader.damage.total or not header_damage.total else header_damage)
    if invalid:
        damage = damage.model_copy(update={"invalid": invalid, "reasons": [*damage.reasons, *reasons][:20]})
    summary = {"log": str(log), "truncated": reader.truncated, "recording": header.recording(),
               "attachments": sorted(header.attachments), "damaged_attachments": header.damaged,
               "damage": damage.model_dump(mode="json"),
               "topics": {t: {"type": typ, "messages": n} for t, (typ, n) in sorted(topics.items())}}
    problem = describe_damage(log, damage, reader.truncated, steps=False)
    if strict and problem:
        raise LogFormatError(f"--strict: {problem}")
    if as_json:
        emit_json(summary)
        return
    rec = header.recording()
    if rec:
        click.echo(f"{log}: arm {rec.get('arm')}, scenario {rec.get('scenario')}, {rec.get('steps')} steps, "
                   f"observe {rec.get('observe')}, seed {rec.get('seed')}")
    for t, (typ, n) in sorted(topics.items()):
        click.echo(f"  {t:28s} {typ:34s} {n:6d}")
    if not topics:
        click.echo(f"{log}: no complete messages" + (" (truncated before its first complete chunk)"
                                                    if reader.truncated else ""))
    commands = topics.get(TOPIC_COMMAND, ("", 0))[1]
    if rec and str(rec.get("steps", "")).isdigit() and 0 < commands < int(rec["steps"]):
        click.echo(f"  (only {commands} of the {rec['steps']} steps recorded are in the file: it ends early)")
    if reader.truncated:
        click.echo("  (the file is truncated: read up to its last complete chunk)")
    if damage.total:
        click.echo(f"  (damaged: {problem.split(': ', 1)[1]})")
    for name, why in sorted(header.damaged.items()):
        if name:
            click.echo(f"  (attachment {name} is {why})")
    if damage.summary_section.startswith("ignored"):
        click.echo(f"  (its summary section was {damage.summary_section}; the file was read through instead)")


def strict_topics(reader: Any, invalid: dict[str, int], reasons: list[str]) -> dict[str, tuple[str, int]]:
    """Topic -> (type, messages) from a pass that decodes every message (those that do not decode
    are the reader's damage) and every camera frame (a frame that does not decode, or declares more
    pixels than extract decodes, is counted in `invalid` as extract counts it: ``image``)."""
    from pipeline.io.contracts import LogMessage
    from pipeline.perception.images import ImageTooLarge, gray_from_message

    out: dict[str, tuple[str, int]] = {}
    for m in reader.stream():
        if not isinstance(m, LogMessage):
            continue
        typ, n = out.get(m.topic, (m.typename, 0))
        out[m.topic] = (typ, n + 1)
        if m.typename.endswith(("CompressedImage", "/Image")):
            try:
                ok, why = gray_from_message(m) is not None, "does not decode"
            except ImageTooLarge as exc:
                ok, why = False, str(exc)
            if not ok:
                invalid["image"] = invalid.get("image", 0) + 1
                if len(reasons) < 20:
                    reasons.append(f"the frame on {m.topic} at t={m.log_time_ns} {why}")
    return out
