"""Stage `detect`: replay an extraction step by step with failure detection and life-long adaptation.

The input is an extraction directory (`pipeline extract`'s output, what the DVC pipeline passes) or
a log, which is extracted first by the same stage function into a cache keyed on its content. Every
step goes to a `pipeline.monitor.Monitor` (from scratch, from a given schema, or from a saved
state). The run directory gets ``events.json``, ``timeline.parquet``, ``trees.json`` (every tree
the monitor used, with its edges' actions and the thresholds it judged them by), ``summary.json``
and, when the monitor learned its first schema itself, ``candidates.parquet`` and ``models/`` (every
candidate it chose among): all the report needs, so the report only reads. Where the extraction
carries the log's ground-truth fault events, each detection is matched to its event (evaluation
only: the monitor never sees them).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import ExitStack
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline.errors import InputFileError, LogFormatError, OutputError
from pipeline.io import contracts as C
from pipeline.io.annotations import AnnotationWriter, TreeEdgeState
from pipeline.io.extracted import SUMMARY, read_extracted, read_summary, step_times
from pipeline.io.files import (
    check_run_directory,
    file_digest,
    replaced_directory,
    write_document,
    write_table,
)
from pipeline.io.schemas import CANDIDATES_FILE, MODELS_DIR, load_schema, write_candidates
from pipeline.io.state import has_state, load_monitor, save_monitor
from pipeline.learn.dataset import auto_min_motion, moved_steps, take_steps
from pipeline.monitor import Event, Monitor, MonitorParams, StepResult, dataset_steps
from pipeline.monitor.events import Replacement
from pipeline.perception.extraction import ExtractParams
from pipeline.report.verdict import describe_verdict, end_effector_spread, judge_run
from pipeline.stages.extract import run_extract
from pipeline.stages.fit import extraction_digest
from pipeline.transforms import CAMERA_FRAME

EVENTS_FILE = C.EventsDoc.FILE
TIMELINE_FILE = "timeline.parquet"
TREES_FILE = C.TreesDoc.FILE
SUMMARY_FILE = C.DetectSummary.FILE
REPORT_FILE = "report.html"
#: what a run directory holds: detect's files, then the report's and the metrics stage's
ANNOTATIONS_FILE = C.ANNOTATIONS_FILE
RUN_FILES = (EVENTS_FILE, TIMELINE_FILE, TREES_FILE, SUMMARY_FILE, CANDIDATES_FILE, MODELS_DIR, REPORT_FILE,
             "metrics.json", "plots", "monitor.json", "monitor.npz", ANNOTATIONS_FILE,
             "fleet.parquet")  # a fleet of one input writes its fleet.parquet into its run directory


@dataclass(frozen=True)
class Source:
    """What a detect run reads: an extraction, and the log it came from if that is still there."""

    extraction: Path
    log: Path | None
    reused: bool  # an extraction made earlier (given, or found in the cache)


def is_extraction(path: Path) -> bool:
    return Path(path).is_dir() and (Path(path) / SUMMARY).is_file() and not (Path(path) / "metadata.yaml").exists()


def resolve_source(source: Path, cache_root: Path, *, strict: bool = False,
                   extract_params: ExtractParams | None = None) -> Source:
    """An extraction directory as given, or a log's extraction from the cache (made if missing, with
    `extract_params`: the cache is keyed on them too); with `strict`, one made from a damaged or cut
    log is refused."""
    source = Path(source)
    if not source.exists():
        raise InputFileError(f"{source}: no such file or directory; give a log or an extraction directory")
    if is_extraction(source):
        summary = read_summary(source)
        if strict:
            _refuse_damaged(source, summary)
        log = Path(summary.provenance.input)
        if not log.is_absolute() and not log.exists():
            log = source / ".." / log
        return Source(source, log if log.exists() else None, True)
    digest = file_digest(source)
    out = cache_directory(source, cache_root, digest, extract_params)
    try:
        cached: C.ExtractSummary | None = read_summary(out)
    except InputFileError:
        cached = None
    if cached is not None and cached.provenance.input_sha256 == digest:
        if strict:
            _refuse_damaged(source, cached)
        return Source(out, source, True)
    run_extract(source, out, extract_params, force=True, strict=strict)
    return Source(out, source, False)


def cache_directory(log: Path, cache_root: Path, digest: str, extract_params: ExtractParams | None = None) -> Path:
    """Where the extraction of `log` (whose content has sha256 `digest`) is kept for reuse; an
    extraction with settings other than extract's defaults has its own (their digest appended)."""
    name = f"{log.stem if log.is_file() else log.name}-{digest[:12]}"
    changed = _changed_settings(extract_params)
    if changed:
        name += "-" + hashlib.sha256(json.dumps(changed, sort_keys=True).encode()).hexdigest()[:8]
    return Path(cache_root) / name


def _changed_settings(params: ExtractParams | None) -> dict[str, Any]:
    """The settings of `params` that differ from extract's defaults."""
    if params is None:
        return {}
    default = ExtractParams()
    return {f.name: getattr(params, f.name) for f in dataclasses.fields(params)
            if getattr(params, f.name) != getattr(default, f.name)}


def _refuse_damaged(source: Path, summary: C.ExtractSummary) -> None:
    from pipeline.stages.extract import describe_damage

    if summary.damage.skipped or summary.truncated:
        raise LogFormatError(f"--strict: {describe_damage(source, summary.damage, summary.truncated)}")


def dataset_uncertainty(ds: Any) -> Iterator[dict[str, tuple[float, float]]]:
    """Per step (in `dataset_steps`' order) extract's 1-sigma position (m) and orientation (rad)
    uncertainty of each part seen, where it has one (an empty dict where it has none)."""
    sigma = getattr(ds, "sigma", None)
    for k in np.argsort(ds.steps, kind="stable"):
        if sigma is None:
            yield {}
            continue
        yield {p: (float(sigma[i, k, 0]), float(sigma[i, k, 1])) for i, p in enumerate(ds.parts)
               if i > 0 and ds.seen[i, k] and np.isfinite(sigma[i, k, 0])}


def match_events(detections: list[Event], truth: list[dict[str, Any]], last_step: int) -> C.GroundTruthEval:
    """Each ground-truth event with the first detection in its interval, the delay and the recovery time.

    Recovery time: ``recovered_step`` (the first step of a valid tree that held) minus the ground-truth
    step when a detection in the interval recovered, never less than its delay; 0 when nothing was
    detected in the interval (the tree stayed valid: nothing needed replacing); None when a detection
    did not recover.

    A change can come while a detection of an earlier one (or a false alarm) is still open: the monitor
    then acts on it inside that event (a model recalled or trained in its interval). Such a ground-truth
    event is detected at the first replacement in its interval (``carried_by`` names the event) and
    recovers when that event does.
    """
    rows = []
    used: set[int] = set()
    for k, g in enumerate(truth):
        start = int(g["step"])
        stop = int(truth[k + 1]["step"]) if k + 1 < len(truth) else last_step + 1
        inside = [d for d in detections if start <= d.detected_step < stop]
        first = inside[0] if inside else None
        detected_step, localised, carried = None, [], None
        if first is not None:
            used.update(d.index for d in inside)
            detected_step, localised = first.detected_step, [e.label for e in first.mismatching]
            recovered = next((d.recovered_step for d in inside if d.recovered_step is not None), None)
        else:
            carried, rep_step, localised = _carrying(detections, start, stop, g)
            recovered = None
            if carried is not None:
                detected_step = rep_step
                if carried.recovered_step is not None:  # a valid tree that held, with the change acted on
                    recovered = max(carried.recovered_step, rep_step)
        found = detected_step is not None
        rows.append(C.MatchedEvent(
            step=start, action=g.get("action"), kind=g.get("kind"), fault=g.get("fault"),
            repeat=bool(g.get("repeat", False)), detected=found, detected_step=detected_step,
            delay=None if detected_step is None else detected_step - start, localised=localised,
            recovered_step=recovered,
            recovery_time=(recovered - start) if recovered is not None else (None if found else 0),
            carried_by=None if carried is None else carried.index))
    false = [d for d in detections if d.index not in used and (not truth or d.detected_step < int(truth[0]["step"]))]
    return C.GroundTruthEval(matched=rows, false_detections=len(false),
                             false_detection_steps=[d.detected_step for d in false])


def _carrying(detections: list[Event], start: int, stop: int, change: Mapping[str, Any]
              ) -> tuple[Event | None, int, list[str]]:
    """The detection opened before `start` with a replacement in ``[start, stop)`` of an edge the
    change acts on (moved by its joint, or at its link; any edge when it names neither), that step,
    and the edges it replaced then that the change acts on."""
    joint, link = change.get("joint"), change.get("link")

    def acts_on(r: Replacement) -> bool:
        if joint is None and link is None:
            return True
        return (joint is not None and joint in r.edge.actions) or (link is not None and link in (r.edge.parent,
                                                                                                 r.edge.child))
    for d in detections:
        if d.detected_step < start:
            acting = [r for r in d.replacements if start <= r.step < stop and acts_on(r)]
            if acting:
                first = min(r.step for r in acting)
                return d, first, [r.replaced for r in acting if r.step == first]
    return None, -1, []


def run_detect(source: Path, out_dir: Path, params: MonitorParams, *, cache_root: Path,
               initial: Path | None = None, state: Path | None = None, force: bool = False,
               on_event: Callable[[Event], None] | None = None,
               progress: Callable[[int, int, int], None] | None = None, strict: bool = False,
               annotations: bool = False, extract_params: ExtractParams | None = None,
               min_motion: float | None = None) -> C.DetectSummary:
    """Replay `source` (an extraction or a log) into `out_dir`; returns the run's summary.

    `min_motion`: a step is replayed once the commands moved this fraction of some joint's span since
    the last step replayed (`pipeline.learn.dataset.moved_steps`); None: `MIN_MOTION` for a log that
    moves continuously, every step of a stop-and-go one (`auto_min_motion`).

    `progress(steps done, steps in all, events so far)` is called after every step; `annotations`
    also writes ``annotations.mcap`` (`pipeline.io.annotations`), time-aligned with the log. With
    `strict`, a log that is damaged or cut (or an extraction made from one) is refused;
    `extract_params`: how a log is extracted (extract's options; default its defaults)."""
    out_dir = Path(out_dir)
    src = resolve_source(Path(source), Path(cache_root), strict=strict, extract_params=extract_params)
    ds, ex_summary = read_extracted(src.extraction)
    frames = len(ds.steps)
    frame_times = dict(zip(np.asarray(ds.steps).tolist(), step_times(src.extraction).tolist())) if annotations else {}
    fraction = auto_min_motion(ds) if min_motion is None else float(min_motion)
    kept = moved_steps(ds, fraction)
    if len(kept) < frames:  # a continuous log: its frames are samples once the arm moved enough
        ds = take_steps(ds, kept)
    if ds.position_only is not None:
        raise InputFileError(f"{source}: {', '.join(ds.position_only_parts[:4])} "
                             f"{'is' if len(ds.position_only_parts) == 1 else 'are'} seen as positions only; detect "
                             "monitors 6D observations (fit and select learn from positions, detect does not yet)")
    digest = extraction_digest(ex_summary) or ex_summary.provenance.input_sha256
    check_run_directory(out_dir, own=RUN_FILES, document=SUMMARY_FILE, cls=C.DetectSummary, input_sha256=digest,
                        force=force, what="a detect run")
    try:  # before the replay: an unwritable place fails at once, not after the work
        out_dir.mkdir(parents=True, exist_ok=True)
        if not os.access(out_dir, os.W_OK):
            raise PermissionError(13, "Permission denied")
    except OSError as exc:
        raise OutputError(f"cannot write {out_dir}: {exc.strerror or exc}") from None
    restored = state is not None and has_state(state)
    need = params.d_test + params.recovered_hold + (0 if initial or restored else params.learn_steps)
    if len(ds.steps) < need:
        kept_note = (f" (of its {frames} frames, those where the commands moved {fraction:.0%} of a joint's span; "
                     "--min-motion sets that)" if len(ds.steps) < frames else "")
        raise InputFileError(f"{source}: {len(ds.steps)} steps{kept_note} are too short for the windows; need at "
                             f"least {need} "
                             f"(d_test {params.d_test} + recovered_hold {params.recovered_hold}"
                             + ("" if initial or restored else f" + learn_steps {params.learn_steps}") + ")")
    if restored:
        assert state is not None
        monitor = load_monitor(state)
        start = "state"
    elif initial is not None:
        monitor = Monitor(load_schema(initial), params=params)
        start = "initial"
    else:
        monitor = Monitor(params=params, parts=list(ds.parts))
        start = "scratch"
    rows: dict[str, list[Any]] = {f.name: [] for f in C.TIMELINE}
    # a restored monitor lives on: this log's steps continue its clock, and are reported in the log's own
    offset = 0 if monitor.last_step is None else monitor.last_step + 1 - int(ds.steps.min())
    known = len(monitor.events)
    trees: dict[int, C.TreeDoc] = {}
    out_dir.mkdir(parents=True, exist_ok=True)
    staged = ExitStack()  # the run's files go into a directory that replaces the old set whole at the end
    staging = staged.enter_context(replaced_directory(out_dir))
    notes = None
    if annotations:
        notes = AnnotationWriter(staging / ANNOTATIONS_FILE)
    n_steps = len(ds.steps)
    t0 = time.perf_counter()
    try:
        for done, ((step, actions, observations), sigma) in enumerate(zip(dataset_steps(ds),
                                                                            dataset_uncertainty(ds)), start=1):
            result = monitor.update(step + offset, actions, observations, uncertainty=sigma)
            s = result.status
            if on_event is not None:
                for e in result.events:
                    on_event(shifted(e, -offset))
            if notes is not None:
                _annotate(notes, monitor, int(frame_times[step]), step, actions, result, offset)
            if s.tree_id is not None and s.tree_id not in trees:
                trees[s.tree_id] = _tree_doc(monitor, s.tree_id, s.step, offset)
            for name, value in (("step", s.step - offset), ("learning", s.learning), ("tree_valid", s.tree_valid),
                                ("tree_id", -1 if s.tree_id is None else s.tree_id), ("invalid_run", s.invalid_run),
                                ("n_models", s.n_models), ("n_training", s.n_training),
                                ("end_effector_error_t", s.end_effector_error_t),
                                ("end_effector_error_r", s.end_effector_error_r)):
                rows[name].append(value)
            rows["edges"].append([{"label": e.edge.label, "error_t": e.error_t, "error_r": e.error_r,
                                   "window_t": e.window_t, "window_r": e.window_r, "valid": e.valid,
                                   "statistic_t": e.statistic_t, "statistic_r": e.statistic_r,
                                   "threshold_t": e.threshold_t, "threshold_r": e.threshold_r}
                                  for e in s.edges])
            if progress is not None:
                progress(done, n_steps, len(monitor.events) - known)
    except BaseException:
        if notes is not None:
            notes.abort()
        staged.__exit__(*sys.exc_info())  # the old set stays
        raise
    if notes is not None:
        notes.close()
    else:
        (staging / ANNOTATIONS_FILE).unlink(missing_ok=True)  # not this run's
    seconds = time.perf_counter() - t0
    timeline = pa.table({f.name: pa.array(rows[f.name], type=f.type) for f in C.TIMELINE}, schema=C.TIMELINE)
    events = [shifted(e, -offset) for e in monitor.events[known:]]
    event_docs = [C.EventDoc.model_validate(e.to_dict()) for e in events]
    truth = ex_summary.ground_truth_events
    if truth is None and ex_summary.error_vs_ground_truth is not None:
        truth = []  # a recorded log with ground truth and no scenario events: fault-free
    # a log with ground truth is evaluated, a fault-free one too: its every detection is then false
    evaluation = match_events(events, truth, int(ds.steps[-1])) if truth is not None else None
    ee = np.array(rows["end_effector_error_t"], dtype=float)
    valid = np.array(rows["tree_valid"])
    learned = monitor.initial_learning
    test = monitor.test_doc()
    # the thresholds in force (estimated while learning with theta_auto), not the parameters' defaults
    used = {**asdict(params), "theta_t": test.theta_t_m, "theta_r_deg": test.theta_r_deg}
    if fraction > 0:  # a continuous log: how its frames became steps
        used.update(min_motion=fraction, frames=frames, steps_replayed=len(ds.steps))
    provenance = C.Provenance(stage="detect", input=str(src.extraction), input_sha256=digest, params=used,
                              upstream=[ex_summary.provenance])
    candidates = None
    if learned is not None:
        candidates = CANDIDATES_FILE
    elif initial is not None and (Path(initial) / CANDIDATES_FILE).is_file():
        candidates = os.path.relpath((Path(initial) / CANDIDATES_FILE).resolve(), out_dir.resolve())
    visibility = {p: float(ds.seen[i].mean()) for i, p in enumerate(ds.parts) if i > 0}
    theta_t, theta_r = monitor.thresholds
    ee_index = ds.parts.index(monitor.end_effector) if monitor.end_effector in ds.parts else None
    spread = None if ee_index is None else end_effector_spread(ds.poses[ee_index][ds.seen[ee_index]][:, :3, 3])
    verdict = judge_run(learning=np.array(rows["learning"], dtype=bool), tree_valid=valid, end_effector_error_t=ee,
                        theta_t=theta_t, visibility=visibility, start=start, learn_steps=params.learn_steps,
                        end_effector_spread_m=spread, test_window=params.d_test,
                        learning_obstacle=monitor.learning_obstacle)
    inputs = C.RunInputs(
        log=None if src.log is None else str(src.log),
        log_from_run=None if src.log is None else os.path.relpath(src.log.resolve(), out_dir.resolve()),
        extraction=str(src.extraction),
        extraction_from_run=os.path.relpath(src.extraction.resolve(), out_dir.resolve()),
        extraction_reused=src.reused, initial=None if initial is None else str(initial), candidates=candidates)
    summary = C.DetectSummary(
        provenance=provenance, start=start, inputs=inputs,  # type: ignore[arg-type]
        steps=len(ds.steps), replay_seconds=seconds, steps_per_second=len(ds.steps) / max(seconds, 1e-9),
        n_events=len(events), events=event_docs, valid_tree_fraction=float(valid.mean()),
        end_effector_error_median_m=float(np.nanmedian(ee)) if np.isfinite(ee).any() else None,
        visibility=visibility, ground_truth=evaluation,
        learned_on_steps=None if learned is None else (int(learned.dataset.steps[0]) - offset,
                                                       int(learned.dataset.steps[-1]) - offset), verdict=verdict,
        test=test)
    run_dir, out_dir = out_dir, staging
    if learned is not None:
        write_candidates(out_dir, learned.candidates)
    write_document(out_dir / EVENTS_FILE, C.EventsDoc(events=event_docs, ground_truth=evaluation,
                                                      provenance=provenance))
    write_table(out_dir / TIMELINE_FILE, timeline, C.TIMELINE)
    write_document(out_dir / TREES_FILE, C.TreesDoc(
        end_effector=monitor.end_effector, parts=list(monitor.parts), joints=list(monitor.joints),
        theta_t=theta_t, theta_r_deg=float(np.degrees(theta_r)),
        trees=[trees[k] for k in sorted(trees, key=lambda k: trees[k].first_step)], test=test))
    write_document(out_dir / SUMMARY_FILE, summary.model_copy(update={"replay_seconds": None,
                                                                      "steps_per_second": None}))  # no timings
    staged.close()  # the new set replaces the old
    out_dir = run_dir
    if state is not None:
        save_monitor(monitor, state)
    return summary


def _annotate(notes: AnnotationWriter, monitor: Monitor, t_ns: int, step: int, actions: dict[str, float],
              result: StepResult, offset: int) -> None:
    """One step of ``annotations.mcap``: the tree's prediction of every part from the step's actions,
    its edges' verdicts, the status and the events that changed (in this log's steps)."""
    s = result.status
    predicted: dict[str, np.ndarray] = {}
    if not s.learning:
        predicted = {p: m for p, m in monitor.current_schema().predict(actions).items() if p != CAMERA_FRAME}
    edges = [TreeEdgeState(e.edge.label, e.edge.parent, e.edge.child, e.valid) for e in s.edges]
    notes.step(t_ns, step, predicted, edges, {
        "learning": s.learning, "tree_valid": s.tree_valid, "tree_id": s.tree_id, "invalid_run": s.invalid_run,
        "end_effector": s.end_effector, "end_effector_error_t": s.end_effector_error_t,
        "end_effector_error_r": s.end_effector_error_r, "n_models": s.n_models})
    for e in result.events:
        doc = C.EventDoc.model_validate(shifted(e, -offset).to_dict())
        notes.event(t_ns, doc, describe_event(doc))


def _tree_doc(monitor: Monitor, tree_id: int, step: int, offset: int) -> C.TreeDoc:
    """The tree in use at `step` (monitor clock): its edges with the actions, origin and training
    interval of their models, in this log's steps (`offset`: see `shifted`)."""
    edges = []
    for e in monitor.tree_edges():
        info = monitor.model_info(e.model_id)
        interval = info["interval"]
        edges.append(C.TreeEdgeDoc(
            label=e.label, parent=e.parent, child=e.child, actions=list(e.actions), model_id=e.model_id,
            origin=info["origin"], kind=info["kind"],
            created_step=info["created_step"] - offset if info["created_step"] >= 0 else None,
            interval=None if interval is None else (interval[0] - offset, interval[1] - offset)))
    return C.TreeDoc(id=tree_id, first_step=step - offset, edges=edges)


def shifted(event: Event, by: int) -> Event:
    """An event in another step numbering (a restored monitor's clock versus this log's steps)."""
    if by == 0:
        return event
    doc = event.to_dict()
    for key in ("detected_step", "first_invalid_step", "recovered_step"):
        if doc[key] is not None:
            doc[key] += by
    for r in doc["replacements"]:
        r["step"] += by
    return Event.from_dict(doc)


def describe_event(e: C.EventDoc) -> str:
    where = ", ".join(m.label for m in e.mismatching)
    reps = "; ".join(f"{r.replaced} <- {r.source} [{', '.join(r.edge.actions)}] at {r.step}" for r in e.replacements)
    rec = e.recovered_step if e.recovered_step is not None else "not yet"
    return (f"{e.kind} ({e.trigger}) detected at step {e.detected_step}: {where}; replaced {reps or 'nothing yet'}; "
            f"valid again from step {rec}")


def extraction_warnings(summary: C.DetectSummary) -> list[str]:
    """The warnings of the extraction a run replayed (a damaged or cut log), as extract gives them."""
    from pipeline.stages.extract import warn_damage

    try:
        ex = read_summary(Path(summary.inputs.extraction))
    except InputFileError:
        return []
    out = warn_damage(summary.inputs.log or summary.inputs.extraction, ex)
    if ex.truncated and not ex.damage.total:
        out.insert(0, f"{summary.inputs.log or summary.inputs.extraction} is truncated; its {ex.steps} complete steps "
                      "were replayed")
    return out


def describe(summary: C.DetectSummary) -> list[str]:
    """The one-screen summary."""
    source = summary.inputs.log or summary.inputs.extraction
    speed = "" if summary.steps_per_second is None else f" at {summary.steps_per_second:.0f} steps/s"
    out = [f"{source}: {summary.steps} steps replayed{speed} (start: "
           f"{summary.start}), {summary.n_events} change(s) detected, valid tree {summary.valid_tree_fraction:.0%} of "
           "the steps"]
    used = summary.provenance.params
    if "frames" in used:  # a continuous log decimated by motion (`run_detect`'s min_motion)
        out.append(f"  continuous motion: {used['steps_replayed']} of its {used['frames']} frames replayed, one each "
                   f"time the commands moved {used['min_motion']:.0%} of a joint's span (--min-motion)")
    if summary.verdict is not None and not summary.verdict.reliable:
        out.append(f"  {describe_verdict(summary.verdict)}")
    out += [f"  {describe_event(e)}" for e in summary.events]
    gt = summary.ground_truth
    if gt:
        for r in gt.matched:
            what = f"{r.action} {r.kind}" + (" (repeat)" if r.repeat else "")
            if r.detected:
                opened = [e.detected_step for e in summary.events if e.index == r.carried_by]
                inside = f" (inside the detection at step {opened[0]})" if opened else ""
                out.append(f"  truth: {what} at step {r.step}: detected after {r.delay} steps{inside}, "
                           f"recovery time {r.recovery_time}")
            else:
                out.append(f"  truth: {what} at step {r.step}: no detection, recovery time {r.recovery_time}")
        out.append(f"  false detections before the first fault: {gt.false_detections}")
    if summary.end_effector_error_median_m is not None:
        out.append(f"  end-effector prediction error, median over the log: "
                   f"{summary.end_effector_error_median_m * 1e3:.1f} mm")
    return out
