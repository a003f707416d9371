"""Stage `extract`: a log in, the observations and actions tables out (`pipeline.perception.extraction`)."""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

from pipeline.errors import LogFormatError
from pipeline.io import contracts as C
from pipeline.io.extracted import ExtractResult, check_output_directory, write_extracted
from pipeline.io.files import file_digest, read_json
from pipeline.io.logs import open_log
from pipeline.perception.extraction import ExtractParams, extract_messages, layout_part_order, plan_extraction


def extract(log: Path, params: ExtractParams | None = None,
            progress: Callable[[int], None] | None = None) -> ExtractResult:
    """The tables of a log (MCAP, ROS 1 bag or ROS 2 bag directory), not yet written."""
    log = Path(log)
    params = params or ExtractParams()
    reader = open_log(log)
    header = reader.header()
    topics = reader.topics()
    if not topics:
        raise LogFormatError(f"{log} holds no complete messages" + (" (it is truncated before its first complete "
                                                                    "chunk)" if reader.truncated else ""))
    plan = plan_extraction(topics, params, log=str(log))
    layout = None
    if plan.use_images:
        layout = (read_json(Path(params.layout_file), missing=f"layout {params.layout_file}: no such file")
                  if params.layout_file else header.json_attachment(C.ATTACHMENT_FIDUCIALS))
    ex = extract_messages(reader.messages(plan.topics), plan, params, log=str(log), layout=layout,
                          part_order=layout_part_order(header), progress=progress)
    counts = ex.counts
    summary = C.ExtractSummary(
        provenance=C.Provenance(stage="extract", input=str(log), input_sha256=file_digest(log), params=asdict(params)),
        source=ex.source, frames_read=counts.frames, steps=counts.steps, truncated=reader.truncated,
        frames_without_command=counts.frames_without_command, undecodable_images=counts.undecodable_images,
        non_finite_poses_dropped=counts.non_finite_poses, joints=ex.joints, parts=ex.parts,
        detection_rate={p: counts.per_part.get(p, 0) / counts.steps for p in ex.parts},
        error_vs_ground_truth=ex.error_vs_ground_truth, ground_truth_events=ex.ground_truth_events)
    return ExtractResult(ex.observations, ex.actions, summary, ex.markers)


def run_extract(log: Path, out_dir: Path, params: ExtractParams | None = None, *, force: bool = False,
                progress: Callable[[int], None] | None = None) -> ExtractResult:
    """Extract `log` into `out_dir` (see `pipeline.io.extracted.check_output_directory` for when it
    may be replaced)."""
    log = Path(log)
    if not log.exists():
        raise LogFormatError(f"{log}: no such file")
    check_output_directory(Path(out_dir), input_sha256=file_digest(log), force=force)
    result = extract(log, params, progress)
    write_extracted(result, Path(out_dir))
    return result
