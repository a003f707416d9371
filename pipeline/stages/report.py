"""Stage `report`: read a detect run directory (and the extraction, log and benchmark results it
names) and write its HTML report (`pipeline.report.build`). Nothing is detected or fitted again:
camera frames are decoded to be drawn on, with the markers and poses extract found in them."""
from __future__ import annotations

import base64
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.errors import BodySchemaError, InputFileError
from pipeline.io import contracts as C
from pipeline.io.extracted import read_extracted, read_markers, read_summary
from pipeline.io.files import atomic_write, check_writable, read_document, read_table
from pipeline.io.logs import open_log
from pipeline.io.schemas import load_candidate_fits, read_candidate_rows
from pipeline.learn.candidates import FitParams
from pipeline.learn.dataset import first_steps
from pipeline.perception.extraction import Invalid, intrinsics_of
from pipeline.perception.images import ImageTooLarge, bgr_from_message
from pipeline.report.benchmarks import Benchmark, benchmark_from_document
from pipeline.report.build import Fitted, Run, _frame_caption, build_report, frame_steps
from pipeline.report.frames import annotate_frame
from pipeline.report.html import Safe, image_png
from pipeline.stages.detect import EVENTS_FILE, SUMMARY_FILE, TIMELINE_FILE, TREES_FILE


def _locate(given: str | None, from_run: str | None, run_dir: Path) -> Path | None:
    """A path detect recorded: as given (relative to where it ran), else relative to the run
    directory (a report built from elsewhere, or a moved checkout); None if neither exists."""
    for candidate in (given, None if from_run is None else str(run_dir / from_run)):
        if candidate and Path(candidate).exists():
            return Path(candidate)
    return None


def load_run(run_dir: Path) -> Run:
    """Read a `pipeline detect` output directory; `InputFileError` in one line if it is not one."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputFileError(f"{run_dir}: no such directory; make one with `pipeline detect LOG -o {run_dir}`")
    summary = read_document(run_dir / SUMMARY_FILE, C.DetectSummary,
                            missing=f"{run_dir} has no {SUMMARY_FILE}: not a `pipeline detect` output directory "
                                    f"(run `pipeline detect LOG -o {run_dir}`)")
    events = read_document(run_dir / EVENTS_FILE, C.EventsDoc,
                           missing=f"{run_dir} has no {EVENTS_FILE}; rerun `pipeline detect`")
    table_ = read_table(run_dir / TIMELINE_FILE, C.TIMELINE)
    timeline = {name: table_.column(name).to_numpy(zero_copy_only=False) for name in table_.schema.names
                if name != "edges"}
    for key in ("end_effector_error_t", "end_effector_error_r"):
        timeline[key] = np.asarray(timeline[key], dtype=np.float64)
    edges = table_.column("edges").to_pylist()
    trees_path = run_dir / TREES_FILE
    trees = read_document(trees_path, C.TreesDoc).model_dump(mode="json") if trees_path.is_file() else None
    run = Run(run_dir, summary.model_dump(mode="json"), [e.model_dump(mode="json") for e in events.events],
              None if events.ground_truth is None else events.ground_truth.model_dump(mode="json"),
              timeline, edges, trees, None, None)
    if trees is None:
        run.missing.append("trees.json is missing: the Bayesian network cannot be drawn; rerun `pipeline detect`.")
    log = _locate(summary.inputs.log, summary.inputs.log_from_run, run_dir)
    if log is not None:
        run.log = log
        try:
            run.recording = dict(open_log(log).header().recording())
        except BodySchemaError as exc:
            run.missing.append(f"the log could not be read ({exc}).")
    elif summary.inputs.log:
        run.missing.append(f"the log {summary.inputs.log} is no longer there: no camera frames or recording metadata.")
    ex_dir = _locate(summary.inputs.extraction, summary.inputs.extraction_from_run, run_dir)
    if ex_dir is not None:
        try:
            run.extraction_summary = read_summary(ex_dir).model_dump(mode="json")
            run.extraction_dir = ex_dir
        except InputFileError as exc:
            run.missing.append(f"the extraction could not be read ({exc}).")
    else:
        run.missing.append(f"the extraction {summary.inputs.extraction} is no longer there: no local models or "
                           "camera frames (`pipeline detect` makes it again).")
    return run


def load_fitted(run: Run) -> Fitted | None:
    """The candidates the first schema was chosen among, on the steps they were fitted on."""
    inputs = run.summary["inputs"]
    if run.extraction_dir is None or not inputs.get("candidates"):
        if run.extraction_dir is not None:
            run.missing.append("no candidates beside the first schema (a restored monitor state, or a schema "
                               "given without them): no candidate graph or local-model figures.")
        return None
    cand_dir = (run.run_dir / inputs["candidates"]).parent
    try:
        rows = read_candidate_rows(cand_dir)
        fits = load_candidate_fits(cand_dir, rows)
        ds, _ = read_extracted(run.extraction_dir)
    except BodySchemaError as exc:
        run.missing.append(f"the candidates could not be read ({exc}).")
        return None
    span = run.summary.get("learned_on_steps")
    n = (int(np.searchsorted(ds.steps, span[1])) + 1) if span else int(run.params.get("learn_steps", 100))
    n = min(n, len(ds.steps))
    return Fitted(first_steps(ds, n), rows, fits, n, FitParams().test_every)


def camera_frames(run: Run) -> list[tuple[int, str, Safe]]:
    """The chosen frames, decoded from the log and drawn with what extract found in them."""
    if run.log is None or run.extraction_dir is None or run.extraction_summary.get("source") != "images":
        return []
    markers = read_markers(run.extraction_dir)
    if markers is None:
        run.missing.append("the extraction has no markers.parquet (an older extract): no camera frames.")
        return []
    ds, _ = read_extracted(run.extraction_dir)
    actions = read_table(run.extraction_dir / "actions.parquet", C.ACTIONS_HEAD)
    t_of_step = dict(zip(actions.column("step").to_pylist(), actions.column("t_ns").to_pylist()))
    wanted = {int(t_of_step[s]): s for s in frame_steps(run) if s in t_of_step}
    params = run.extraction_summary.get("provenance", {}).get("params", {})
    image_topic = params.get("image_topic", C.TOPIC_IMAGE)
    info_topic = params.get("camera_info_topic", C.TOPIC_CAMERA_INFO)
    by_step: dict[int, list[np.ndarray]] = {}
    for s, corners in zip(markers.column("step").to_pylist(), markers.column("corners_px").to_pylist()):
        if s in wanted.values():
            by_step.setdefault(s, []).append(np.asarray(corners, dtype=np.float64).reshape(4, 2))
    row_of = {int(s): k for k, s in enumerate(ds.steps)}
    K = dist = None
    found: dict[int, tuple[int, str, Safe]] = {}
    for m in open_log(run.log).messages([image_topic, info_topic]):
        if m.topic == info_topic:
            try:
                K, dist = intrinsics_of(m.message)
            except Invalid:  # counted by extract; the frames drawn use the last valid intrinsics
                pass
            continue
        s = wanted.get(m.log_time_ns)
        if s is None or K is None:
            continue
        try:
            bgr = bgr_from_message(m)
        except ImageTooLarge:  # extract dropped it too
            bgr = None
        if bgr is None:
            continue
        k = row_of[s]
        poses = [(p, ds.poses[i, k]) for i, p in enumerate(ds.parts) if i > 0 and ds.seen[i, k]]
        frame = annotate_frame(bgr, K, dist, by_step.get(s, []), poses)
        found[s] = (s, _frame_caption(run, s, frame.markers, frame.parts),
                    image_png(base64.b64encode(frame.png).decode("ascii"), f"camera frame at step {s}",
                              width=frame.width, height=frame.height))
        if len(found) == len(wanted):
            break
    return [found[s] for s in sorted(found)]


def load_benchmarks(directory: Path) -> list[Benchmark]:
    """Every ``*.json`` in `directory`, by file name."""
    if not directory.is_dir():
        raise InputFileError(f"--benchmarks {directory}: no such directory")
    return [benchmark_from_document(read_document(f, C.BenchmarkResult), str(f))
            for f in sorted(directory.glob("*.json"))]


@dataclass(frozen=True)
class ReportInfo:
    path: Path
    bytes: int
    seconds: float


def write_report(run_dir: Path, out: Path, *, benchmarks: Path | None = None) -> ReportInfo:
    """Build the report of a run directory and write it atomically to `out`."""
    t0 = time.perf_counter()
    run = load_run(Path(run_dir))  # first: a missing run directory is not made by the check below
    check_writable(Path(out))
    results: Sequence[Benchmark] | None = None if benchmarks is None else load_benchmarks(Path(benchmarks))
    text = build_report(run, benchmarks=results, fitted=load_fitted(run), frames=camera_frames(run))
    data = text.encode("utf-8")
    atomic_write(Path(out), lambda tmp: Path(tmp).write_bytes(data))
    return ReportInfo(Path(out), len(data), time.perf_counter() - t0)

