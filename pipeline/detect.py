"""Stage `detect`: replay a log step by step with failure detection and life-long adaptation.

Runs `extract` itself (reusing an extraction of the same log content), then feeds every step to a
`pipeline.monitor.Monitor` (from scratch, from a given schema, or from a saved state), and writes
``events.json``, ``timeline.parquet``, ``trees.json`` (every tree the monitor used, with its edges'
actions, and the thresholds it judged them by: what the report draws) and ``summary.json``, and by
default ``report.html`` (`pipeline.report`). Where the log carries ground-truth fault events, each
detection is matched to its event (evaluation only: the monitor never sees them).
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from . import __version__
from . import logs as L
from . import tables as T
from .errors import InputFileError
from .extract import extract, file_digest, write_outputs
from .fit import read_extracted
from .monitor import Event, Monitor, MonitorParams, dataset_steps
from .schema import BodySchema

EDGE = pa.struct([("label", pa.string()), ("error_t", pa.float64()), ("error_r", pa.float64()),
                  ("window_t", pa.float64()), ("window_r", pa.float64()), ("valid", pa.bool_())])
TIMELINE = pa.schema([
    ("step", pa.int64()), ("learning", pa.bool_()), ("tree_valid", pa.bool_()), ("tree_id", pa.int32()),
    ("invalid_run", pa.int32()), ("n_models", pa.int32()), ("n_training", pa.int32()),
    ("end_effector_error_t", pa.float64()), ("end_effector_error_r", pa.float64()), ("edges", pa.list_(EDGE)),
])


def cached_extraction(log: Path, cache_root: Path) -> tuple[Path, bool]:
    """The extraction of `log`, keyed on its content hash; made if missing. Returns (dir, reused)."""
    digest = file_digest(log)
    out = cache_root / f"{log.stem if log.is_file() else log.name}-{digest[:12]}"
    summary = out / "summary.json"
    if summary.is_file():
        try:
            if json.loads(summary.read_text())["provenance"]["input_sha256"] == digest:
                return out, True
        except (json.JSONDecodeError, KeyError):
            pass
    write_outputs(extract(log), out)
    return out, False


def ground_truth_events(log: Path) -> list[dict[str, Any]]:
    """The scenario's fault events, if the log carries them (MCAP logs of our recorder)."""
    reader = L.open_log(log)
    if L.TOPIC_EVENTS not in reader.topics():
        return []
    return [json.loads(m.message.data) for m in reader.messages([L.TOPIC_EVENTS])]


def match_events(detections: list[Event], truth: list[dict[str, Any]], last_step: int) -> dict[str, Any]:
    """Each ground-truth event with the first detection in its interval, the delay and the recovery time.

    Recovery time: ``recovered_step`` minus the ground-truth step, or 0 if the tree never went
    invalid in the interval (a remembered model took over at once, or nothing needed replacing).
    """
    rows = []
    used: set[int] = set()
    for k, g in enumerate(truth):
        start = int(g["step"])
        stop = int(truth[k + 1]["step"]) if k + 1 < len(truth) else last_step + 1
        inside = [d for d in detections if start <= d.detected_step < stop]
        first = inside[0] if inside else None
        invalid = any(d.first_invalid_step is not None for d in inside)
        if first is not None:
            used.update(d.index for d in inside)
        recovered = next((d.recovered_step for d in inside if d.recovered_step is not None), None)
        rows.append({
            "step": start, "action": g.get("action"), "kind": g.get("kind"), "fault": g.get("fault"),
            "repeat": g.get("repeat", False), "detected": first is not None,
            "detected_step": None if first is None else first.detected_step,
            "delay": None if first is None else first.detected_step - start,
            "localised": [] if first is None else [e.label for e in first.mismatching],
            "recovered_step": recovered,
            "recovery_time": (recovered - start) if (invalid and recovered is not None) else (0 if not invalid else None),
        })
    false = [d.to_dict() for d in detections if d.index not in used and (not truth or d.detected_step < int(truth[0]["step"]))]
    return {"matched": rows, "false_detections": len(false), "false_detection_steps": [f["detected_step"] for f in false]}


def run_detect(log: Path, out_dir: Path, params: MonitorParams, *, cache_root: Path, initial: Path | None = None,
               state: Path | None = None, report: bool = False) -> dict[str, Any]:
    if not log.exists():
        raise InputFileError(f"{log}: no such file")
    ex_dir, reused = cached_extraction(log, cache_root)
    ds, ex_summary = read_extracted(ex_dir)
    need = params.d_test + params.recovered_hold + (0 if initial or (state and (state / "monitor.json").is_file())
                                                    else params.learn_steps)
    if len(ds.steps) < need:
        raise InputFileError(f"{log}: {len(ds.steps)} steps are too short for the windows; need at least {need} "
                             f"(d_test {params.d_test} + recovered_hold {params.recovered_hold}"
                             + ("" if initial or state else f" + learn_steps {params.learn_steps}") + ")")
    if state is not None and (state / "monitor.json").is_file():
        monitor = Monitor.load(state)
        start = "state"
    elif initial is not None:
        monitor = Monitor(BodySchema.load(initial), params=params)
        start = "initial"
    else:
        monitor = Monitor(params=params, parts=list(ds.parts))
        start = "scratch"
    rows: dict[str, list[Any]] = {f.name: [] for f in TIMELINE}
    # a restored monitor lives on: this log's steps continue its clock, and are reported in the log's own
    offset = 0 if monitor.last_step is None else monitor.last_step + 1 - int(ds.steps.min())
    known = len(monitor.events)
    trees: dict[int, dict[str, Any]] = {}
    t0 = time.perf_counter()
    for step, actions, observations in dataset_steps(ds):
        monitor.update(step + offset, actions, observations)
        s = monitor.last_status
        assert s is not None  # set by every update
        if s.tree_id is not None and s.tree_id not in trees:
            trees[s.tree_id] = _tree_doc(monitor, s.tree_id, s.step, offset)
        for name, value in (("step", s.step - offset), ("learning", s.learning), ("tree_valid", s.tree_valid),
                            ("tree_id", -1 if s.tree_id is None else s.tree_id), ("invalid_run", s.invalid_run),
                            ("n_models", s.n_models), ("n_training", s.n_training),
                            ("end_effector_error_t", s.end_effector_error_t),
                            ("end_effector_error_r", s.end_effector_error_r)):
            rows[name].append(value)
        rows["edges"].append([{"label": e.edge.label, "error_t": e.error_t, "error_r": e.error_r,
                               "window_t": e.window_t, "window_r": e.window_r, "valid": e.valid} for e in s.edges])
    seconds = time.perf_counter() - t0
    timeline = pa.table({f.name: pa.array(rows[f.name], type=f.type) for f in TIMELINE}, schema=TIMELINE)
    events = [_shifted(e, -offset) for e in monitor.events[known:]]
    truth = ground_truth_events(log)
    evaluation = match_events(events, truth, int(ds.steps[-1])) if truth else None
    ee = np.array(rows["end_effector_error_t"], dtype=float)
    valid = np.array(rows["tree_valid"])
    summary: dict[str, Any] = {
        "provenance": {"version": __version__, "stage": "detect", "input": str(log),
                       "input_from_run": os.path.relpath(log.resolve(), out_dir.resolve()),
                       "input_sha256": ex_summary.get("provenance", {}).get("input_sha256"),
                       "params": asdict(params), "start": start,
                       "initial": None if initial is None else str(initial)},
        "extraction": {"dir": str(ex_dir), "reused": reused,
                       "dir_from_run": os.path.relpath(ex_dir.resolve(), out_dir.resolve())},
        "steps": len(ds.steps), "replay_seconds": seconds, "steps_per_second": len(ds.steps) / max(seconds, 1e-9),
        "n_events": len(events), "events": [e.to_dict() for e in events],
        "valid_tree_fraction": float(valid.mean()),
        "end_effector_error_median_m": float(np.nanmedian(ee)) if np.isfinite(ee).any() else None,
        "visibility": {p: float(ds.seen[i].mean()) for i, p in enumerate(ds.parts) if i > 0},
        "ground_truth": evaluation,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    T.write_json(out_dir / "events.json", {"events": [e.to_dict() for e in events], "ground_truth": evaluation,
                                           "provenance": summary["provenance"]})
    T.write_table(out_dir / "timeline.parquet", timeline, TIMELINE)
    T.write_json(out_dir / "trees.json", {
        "end_effector": monitor.end_effector, "parts": list(monitor.parts), "joints": list(monitor.joints),
        "theta_t": monitor.params.theta_t, "theta_r_deg": monitor.params.theta_r_deg,
        "trees": [trees[k] for k in sorted(trees, key=lambda k: trees[k]["first_step"])]})
    T.write_json(out_dir / "summary.json", summary)
    if state is not None:
        monitor.save(state)
    if report:
        from .report import write_report

        write_report(out_dir, out_dir / "report.html")
    return summary


def _tree_doc(monitor: Monitor, tree_id: int, step: int, offset: int) -> dict[str, Any]:
    """The tree in use at `step` (monitor clock): its edges with the actions, origin and training
    interval of their models, in this log's steps (`offset`: see `_shifted`)."""
    edges = []
    for e in monitor.tree_edges():
        info = monitor.model_info(e.model_id)
        interval = info["interval"]
        edges.append({"label": e.label, "parent": e.parent, "child": e.child, "actions": list(e.actions),
                      "model_id": e.model_id, "origin": info["origin"], "kind": info["kind"],
                      "created_step": info["created_step"] - offset if info["created_step"] >= 0 else None,
                      "interval": None if interval is None else [interval[0] - offset, interval[1] - offset]})
    return {"id": tree_id, "first_step": step - offset, "edges": edges}


def _shifted(event: Event, by: int) -> Event:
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


def describe(summary: dict[str, Any]) -> list[str]:
    """The one-screen summary."""
    out = [f"{summary['provenance']['input']}: {summary['steps']} steps replayed at "
           f"{summary['steps_per_second']:.0f} steps/s (start: {summary['provenance']['start']}), "
           f"{summary['n_events']} change(s) detected, valid tree {summary['valid_tree_fraction']:.0%} of the steps"]
    for e in summary["events"]:
        where = ", ".join(m["label"] for m in e["mismatching"])
        reps = "; ".join(f"{r['replaced']} <- {r['source']} [{', '.join(r['edge']['actions'])}] at {r['step']}"
                         for r in e["replacements"])
        rec = e["recovered_step"] if e["recovered_step"] is not None else "not yet"
        out.append(f"  {e['kind']} ({e['trigger']}) detected at step {e['detected_step']}: {where}; "
                   f"replaced {reps or 'nothing yet'}; valid again from step {rec}")
    gt = summary.get("ground_truth")
    if gt:
        for r in gt["matched"]:
            what = f"{r['action']} {r['kind']}" + (" (repeat)" if r["repeat"] else "")
            if r["detected"]:
                out.append(f"  truth: {what} at step {r['step']}: detected after {r['delay']} steps, "
                           f"recovery time {r['recovery_time']}")
            else:
                out.append(f"  truth: {what} at step {r['step']}: no detection, recovery time {r['recovery_time']}")
        out.append(f"  false detections before the first fault: {gt['false_detections']}")
    if summary["end_effector_error_median_m"] is not None:
        out.append(f"  end-effector prediction error, median over the log: {summary['end_effector_error_median_m'] * 1e3:.1f} mm")
    return out

