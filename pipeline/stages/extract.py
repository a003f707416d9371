"""Stage `extract`: a log in, the observations and actions tables out (`pipeline.perception.extraction`)."""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any, Literal, cast

import yaml

from pipeline.errors import ConfigError, LogFormatError
from pipeline.io import contracts as C
from pipeline.io.extracted import ExtractResult, check_output_directory, write_extracted
from pipeline.io.files import file_digest, read_bytes, read_json
from pipeline.io.logs import LogDamage, open_log
from pipeline.perception.extraction import (
    DEFAULT_DICTIONARY,
    ExtractCounts,
    Extraction,
    ExtractParams,
    extract_messages,
    layout_part_order,
    plan_extraction,
)
from pipeline.perception.markers import (
    FiducialLayout,
    marker_names_from_yaml,
    marker_parts_layout,
    resolve_dictionary,
)

DataCrc = Literal["ok", "mismatch", "absent", "unchecked"]


def damage_doc(damage: LogDamage, counts: ExtractCounts | None = None) -> C.DamageDoc:
    """The reader's damage and the extraction's drops as the summary's ``damage`` block."""
    invalid = dict(sorted((counts.invalid if counts else {}).items()))
    return C.DamageDoc(
        total=damage.total, chunks_skipped=damage.chunks_skipped, records_skipped=damage.records_skipped,
        messages_skipped=damage.messages_skipped, bytes_skipped=damage.bytes_skipped,
        data_crc=cast(DataCrc, damage.data_crc),
        summary_section=damage.summary_section, topics=dict(sorted(damage.topics.items())),
        unknown_losses=damage.unknown_losses,
        steps_lost=None if counts is None or counts.steps_lost_unknown else counts.steps_lost,
        invalid=invalid, reasons=[*damage.reasons, *(counts.reasons if counts else [])][:20])


def describe_damage(log: Path | str, d: C.DamageDoc, truncated: bool, *, steps: bool = True) -> str:
    """One line saying what was skipped (for stderr and for --strict's error); `steps`: say how many
    steps were lost (an extraction's damage; a log read without extracting has no steps)."""
    parts = []
    if d.chunks_skipped:
        parts.append(f"{d.chunks_skipped} damaged chunk(s) skipped")
    if d.records_skipped:
        parts.append(f"{d.records_skipped} damaged record(s) skipped")
    if d.messages_skipped:
        parts.append(f"{d.messages_skipped} undecodable message(s) skipped")
    if d.data_crc == "mismatch":
        parts.append("the data section's CRC does not match")
    if truncated:
        parts.append("the file is cut off (read up to its last complete chunk)")
    if d.invalid:
        parts.append("dropped as invalid: " + ", ".join(f"{n} {k.replace('_', ' ')}" for k, n in d.invalid.items()))
    if not parts:
        return ""
    lost = ", ".join(f"{t} {n}" for t, n in list(d.topics.items())[:6])
    lost_steps = "" if not steps else "; an unknown number of steps lost (later steps renumbered)" \
        if d.steps_lost is None else f"; {d.steps_lost} step(s) lost"
    first = f"; first: {d.reasons[0]}" if d.reasons else ""
    return (f"{log}: {'; '.join(parts)}{lost_steps}" + (f" (messages lost: {lost})" if lost else "") + first)


def warn_damage(log: Path | str, s: C.ExtractSummary) -> list[str]:
    """The warnings an extraction's summary calls for (damage, invalid messages, an ignored summary
    section), one line each."""
    out = []
    d = s.damage
    if d.skipped or (s.truncated and d.total):
        out.append(describe_damage(log, d, s.truncated) + f"; kept {s.steps} steps (summary.json: damage); "
                   "pass --strict to fail instead")
    if d.summary_section.startswith("ignored"):
        out.append(f"{log}: its summary section was {d.summary_section}; the file was read through instead")
    return out


def marker_layout(params: ExtractParams) -> FiducialLayout:
    """Marker mode's layout: every id of the dictionary a part, named and sized by the names file."""
    dictionary = resolve_dictionary(params.dictionary or DEFAULT_DICTIONARY)
    names = None
    if params.marker_names_file:
        path = Path(params.marker_names_file)
        try:
            data = yaml.safe_load(read_bytes(path, what="marker names file").decode("utf-8"))
        except UnicodeDecodeError:
            raise ConfigError(f"{path} is not a text (YAML) file") from None
        except (yaml.YAMLError, RecursionError):
            raise ConfigError(f"{path} is not valid YAML (expected lines 'id: name')") from None
        names = marker_names_from_yaml(data, source=str(path))
    assert params.marker_size is not None
    return marker_parts_layout(dictionary, params.marker_size, names, source=params.marker_names_file or "")


def extract(log: Path, params: ExtractParams | None = None,
            progress: Callable[[int], None] | None = None, *, strict: bool = False, jobs: int = 1) -> ExtractResult:
    """The tables of a log (MCAP, ROS 1 bag or ROS 2 bag directory), not yet written.

    A damaged log gives the tables of what could be read, and the summary's ``damage`` block says
    what was skipped; with `strict`, any damage, a cut file or an invalid message is a
    `LogFormatError` instead. `jobs`: worker processes decoding and detecting the frames of an
    image log (the same tables whatever the number)."""
    log = Path(log)
    params = params or ExtractParams()
    reader = open_log(log)
    header = reader.header()
    topics = reader.topics()
    if not topics:
        if reader.damage.total:
            raise LogFormatError(f"no message of {log} can be read: " + describe_damage(
                log, damage_doc(reader.damage), reader.truncated, steps=False).split(": ", 1)[1])
        raise LogFormatError(f"{log} holds no complete messages" + (" (it is truncated before its first complete "
                                                                    "chunk)" if reader.truncated else ""))
    plan = plan_extraction(topics, params, log=str(log))
    layout: Any = None
    part_order = layout_part_order(header)
    if plan.use_images and params.marker_size is not None:
        layout = marker_layout(params)
        part_order = list(layout.part_names)
    elif plan.use_images:
        layout = (read_json(Path(params.layout_file), missing=f"layout {params.layout_file}: no such file")
                  if params.layout_file else header.json_attachment(C.ATTACHMENT_FIDUCIALS))
    try:
        ex = extract_messages(reader.stream(plan.topics), plan, params, log=str(log), layout=layout,
                              part_order=part_order, progress=progress, jobs=jobs)
    except LogFormatError as exc:
        if reader.damage.total or reader.truncated:
            d = damage_doc(reader.damage)
            raise LogFormatError(f"{exc} (the log is damaged: {describe_damage(log, d, reader.truncated, steps=False)})"
                                 ) from None
        raise
    return extract_result(log, params, ex, reader.damage, reader.truncated, strict=strict)


def extract_result(log: Path, params: ExtractParams, ex: Extraction, damage_read: LogDamage, truncated: bool, *,
                   strict: bool = False) -> ExtractResult:
    """The `ExtractResult` of an extraction of `log`, with its summary (what the reader lost in
    `damage_read`; with `strict` any damage or a cut file is a `LogFormatError`)."""
    counts = ex.counts
    damage = damage_doc(damage_read, counts)
    if strict and (damage.skipped or truncated):
        raise LogFormatError(f"--strict: {describe_damage(log, damage, truncated)}")
    summary = C.ExtractSummary(
        provenance=C.Provenance(stage="extract", input=str(log), input_sha256=file_digest(log), params=asdict(params)),
        source=ex.source, frames_read=counts.frames, steps=counts.steps, truncated=truncated,
        frames_without_command=counts.frames_without_command, undecodable_images=counts.undecodable_images,
        non_finite_poses_dropped=counts.non_finite_poses, damage=damage, joints=ex.joints, parts=ex.parts,
        detection_rate={p: counts.per_part.get(p, 0) / counts.steps for p in ex.parts}, parts_left_out=ex.left_out,
        error_vs_ground_truth=ex.error_vs_ground_truth, ground_truth_events=ex.ground_truth_events)
    return ExtractResult(ex.observations, ex.actions, summary, ex.markers)


def run_extract(log: Path, out_dir: Path, params: ExtractParams | None = None, *, force: bool = False,
                progress: Callable[[int], None] | None = None, strict: bool = False, jobs: int = 1) -> ExtractResult:
    """Extract `log` into `out_dir` (see `pipeline.io.extracted.check_output_directory` for when it
    may be replaced)."""
    log = Path(log)
    if not log.exists():
        raise LogFormatError(f"{log}: no such file")
    check_output_directory(Path(out_dir), input_sha256=file_digest(log), force=force)
    result = extract(log, params, progress, strict=strict, jobs=jobs)
    write_extracted(result, Path(out_dir))
    return result

