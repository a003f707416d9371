"""Stage `extract`: a log in, the observations and actions tables out (`pipeline.perception.extraction`)."""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
import pyarrow as pa
import yaml

from pipeline.errors import ConfigError, LogFormatError, printable
from pipeline.io import contracts as C
from pipeline.io.extracted import ExtractResult, check_output_directory, write_extracted
from pipeline.io.files import file_digest, read_bytes, read_json
from pipeline.io.logs import LogDamage, open_log
from pipeline.perception.bundles import (
    BundleResult,
    bundle_layout,
    fused_observations,
    learn_bundles,
    marker_poses,
    refine_on_corners,
)
from pipeline.perception.extraction import (
    DEFAULT_DICTIONARY,
    ExtractCounts,
    Extraction,
    ExtractParams,
    ExtractPlan,
    extract_messages,
    layout_part_order,
    plan_extraction,
    rare_parts,
)
from pipeline.perception.markers import (
    FiducialLayout,
    MarkerNames,
    layout_from_json,
    marker_names_from_yaml,
    marker_parts_layout,
    resolve_dictionary,
)
from pipeline.perception.timing import LatencyEstimate

DataCrc = Literal["ok", "mismatch", "absent", "unchecked"]


def damage_doc(damage: LogDamage, counts: ExtractCounts | None = None) -> C.DamageDoc:
    """The reader's damage and the extraction's drops as the summary's ``damage`` block."""
    invalid = dict(sorted((counts.invalid if counts else {}).items()))
    return C.DamageDoc(
        total=damage.total, chunks_skipped=damage.chunks_skipped, records_skipped=damage.records_skipped,
        messages_skipped=damage.messages_skipped, bytes_skipped=damage.bytes_skipped,
        data_crc=cast(DataCrc, damage.data_crc),
        summary_section=damage.summary_section, topics=dict(sorted(damage.topics.items())),
        unknown_losses=damage.unknown_losses, out_of_place=damage.out_of_place, unaccounted=damage.unaccounted,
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
    if d.unaccounted:
        parts.append("message counts disagree with the summary section's statistics")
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


def marker_names(params: ExtractParams) -> MarkerNames | None:
    """The names file of marker mode, if one is given."""
    if not params.marker_names_file:
        return None
    path = Path(params.marker_names_file)
    try:
        data = yaml.safe_load(read_bytes(path, what="marker names file").decode("utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(f"{path} is not a text (YAML) file") from None
    except (yaml.YAMLError, RecursionError):
        raise ConfigError(f"{path} is not valid YAML (expected lines 'id: name')") from None
    return marker_names_from_yaml(data, source=str(path))


def marker_layout(params: ExtractParams, *, named: bool = True) -> FiducialLayout:
    """Marker mode's layout: every id of the dictionary a part, sized by the names file and (`named`)
    named by it; unnamed, every marker keeps its own part for the bundles to be learned from."""
    dictionary = resolve_dictionary(params.dictionary or DEFAULT_DICTIONARY)
    names = marker_names(params)
    if names is not None and not named:
        names = MarkerNames(sizes=names.sizes)
    assert params.marker_size is not None
    return marker_parts_layout(dictionary, params.marker_size, names, source=params.marker_names_file or "")


@dataclass(frozen=True)
class LearnedBundles:
    """The bundles learned from a log's markers, as found (`result`), as the summary tells them and
    (camera frames) as a ``fiducials.json`` layout."""

    result: BundleResult
    key_of: dict[str, str]  # part name in the first pass (one per marker) -> marker key
    layout: dict[str, Any] | None

    def doc(self) -> dict[str, C.BundleDoc]:
        part_of = {key: part for part, key in self.key_of.items()}
        return {b.name: C.BundleDoc(
            markers=[part_of[m.key] for m in b.markers],
            residual_mm={part_of[m.key]: None if m.residual_m is None else round(m.residual_m * 1e3, 2)
                         for m in b.markers},
            residual_deg={part_of[m.key]: None if m.residual_deg is None else round(m.residual_deg, 2)
                          for m in b.markers}) for b in self.result.bundles if len(b.markers) > 1}


def marker_corners(markers: pa.Table, intrinsics: tuple[np.ndarray, np.ndarray | None]
                   ) -> dict[str, dict[int, np.ndarray]]:
    """Marker key (its id) -> step -> ``(4, 2)`` undistorted corner pixels, from a markers table."""
    from pipeline.perception.markers import undistort_points

    K, dist = intrinsics
    ids = markers.column("marker_id").to_pylist()
    steps = markers.column("step").to_pylist()
    px = np.asarray(markers.column("corners_px").to_pylist(), dtype=np.float64).reshape(-1, 4, 2)
    if len(px):
        px = undistort_points(px.reshape(-1, 2), K, dist).reshape(-1, 4, 2)
    out: dict[str, dict[int, np.ndarray]] = {}
    for i, s, c in zip(ids, steps, px):
        out.setdefault(str(i), {})[int(s)] = c
    return out


def learn_marker_bundles(ex: Extraction, params: ExtractParams, layout: FiducialLayout | None) -> LearnedBundles:
    """The bundles of an extraction in which every marker (or tag id) is a part of its own; `layout`,
    that extraction's one-marker-per-part layout (camera frames; None for tag detections)."""
    if layout is not None:
        key_of = {p.name: str(p.markers[0].marker_id) for p in layout.parts if p.name in ex.counts.per_part}
        names = marker_names(params)
        user = {str(i): n for i, n in (names.names.items() if names is not None else ())}
        poses = marker_poses(ex.observations, key_of=key_of)
        result = learn_bundles(poses, names=user, prefix_of={k: p for p, k in key_of.items()})
        spec = {str(p.markers[0].marker_id): p.markers[0] for p in layout.parts}
        if ex.markers is not None and ex.intrinsics is not None:
            corners = marker_corners(ex.markers, ex.intrinsics)
            result = replace(result, bundles=tuple(
                refine_on_corners(b, poses, corners, {k: spec[k].size for k in b.keys}, ex.intrinsics[0])
                for b in result.bundles))
        doc = bundle_layout(result, dictionary=layout.dictionary, size_of={k: spec[k].size for k in spec},
                            id_of={k: spec[k].marker_id for k in spec})
        return LearnedBundles(result, key_of, doc)
    key_of = {p: p for p in ex.counts.per_part}
    return LearnedBundles(learn_bundles(marker_poses(ex.observations, key_of=key_of)), key_of, None)


def fused_extraction(ex: Extraction, learned: LearnedBundles, params: ExtractParams, *, log: str) -> Extraction:
    """`ex` (tag detections, one part per tag) with each bundle's tags fused into one part, and the
    parts seen in fewer than ``params.min_visibility`` of the steps left out (`rare_parts`)."""
    obs = fused_observations(ex.observations, learned.result, key_of=learned.key_of)
    parts = obs.column("part").to_pylist()
    per_part: dict[str, int] = {}
    for p in parts:
        per_part[p] = per_part.get(p, 0) + 1
    left_out = rare_parts(per_part, ex.counts.steps, params.min_visibility, log=log)
    if left_out:
        obs = obs.filter(pa.array([p not in left_out for p in parts]))
    counts = replace(ex.counts, per_part={b.name: per_part[b.name] for b in learned.result.bundles
                                          if b.name in per_part and b.name not in left_out})
    return replace(ex, observations=obs, parts=list(counts.per_part), counts=counts, left_out=dict(
        sorted(left_out.items())))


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
    bundling = params.bundles and plan.discovers_parts
    if plan.use_images and params.marker_size is not None:
        layout = marker_layout(params, named=not bundling)
        part_order = list(layout.part_names)
    elif plan.use_images:
        layout = (read_json(Path(params.layout_file), missing=f"layout {params.layout_file}: no such file")
                  if params.layout_file else header.json_attachment(C.ATTACHMENT_FIDUCIALS))

    def run(reader: Any, plan: ExtractPlan, params: ExtractParams, layout: Any, part_order: list[str]) -> Extraction:
        try:
            return extract_messages(reader.stream(plan.topics), plan, params, log=str(log), layout=layout,
                                    part_order=part_order, progress=progress, jobs=jobs)
        except LogFormatError as exc:
            if reader.damage.total or reader.truncated:
                d = damage_doc(reader.damage)
                text = f"{exc} (the log is damaged: {describe_damage(log, d, reader.truncated, steps=False)})"
                # one line even for library callers: a damaged topic name may hold a line break
                raise LogFormatError(printable(text)) from None
            raise

    if not bundling:
        ex = run(reader, plan, params, layout, part_order)
        return extract_result(log, params, ex, reader.damage, reader.truncated, strict=strict)
    # every marker a part of its own first, however rarely seen; then the bundles they form
    ex = run(reader, plan, replace(params, min_visibility=0.0), layout, part_order)
    learned = learn_marker_bundles(ex, params, layout if plan.use_images else None)
    if plan.use_images:  # pose every bundle from all its markers' corners at once, as a layout does
        reader = open_log(log)
        bundled = layout_from_json(learned.layout, source=f"the bundles learned from {log}")
        ex = run(reader, plan, params, bundled, list(bundled.part_names))
    else:
        ex = fused_extraction(ex, learned, params, log=str(log))
    return extract_result(log, params, ex, reader.damage, reader.truncated, strict=strict, bundles=learned)


def latency_doc(latency: LatencyEstimate) -> C.LatencyDoc:
    """The summary's ``camera_latency`` block."""
    def mm(v: float | None) -> float | None:
        return None if v is None else round(v * 1e3, 3)

    return C.LatencyDoc(method=cast(Any, latency.method), note=latency.note, residual_mm=mm(latency.residual_m),
                        residual_at_zero_mm=mm(latency.residual_at_zero_m))


def extract_result(log: Path, params: ExtractParams, ex: Extraction, damage_read: LogDamage, truncated: bool, *,
                   strict: bool = False, bundles: LearnedBundles | None = None) -> ExtractResult:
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
        error_vs_ground_truth=ex.error_vs_ground_truth, ground_truth_events=ex.ground_truth_events,
        bundles=bundles.doc() if bundles is not None else {},
        bundle_warnings=list(bundles.result.warnings) if bundles is not None else [],
        blurred_poses_dropped=counts.blurred_poses, camera_latency_s=round(ex.latency.latency_s, 6), camera_latency=latency_doc(ex.latency),
        warnings=list(ex.warnings))
    return ExtractResult(ex.observations, ex.actions, summary, ex.markers,
                         bundles.layout if bundles is not None else None)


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

