"""Stage `metrics`: the headline figures of one run, for `dvc metrics show` and `dvc plots show`.

From the selected body schema (a `pipeline select` directory), the extraction it was learned from,
the log's ground truth (evaluation only: nothing here feeds back into learning) and the detect
stage's outputs, `run_metrics` writes

- ``metrics.json``: ``structure`` (does the schema imply exactly the true joints between every
  pair of parts, `pipeline.evaluate.structure_mismatches`), ``prediction`` (the schema's median
  end-effector position error on the healthy steps it was not trained on, against ground truth,
  beside the median error of the end-effector's own observations), ``detection`` (per
  ground-truth event, named by its action and step as ``fault_100``, the detection delay and the
  recovery time, and the false detections), ``monitor`` (the replay's valid-tree fraction, its
  own median end-effector error and the most local models it held);
- ``plots/end_effector_error.csv`` (``step, end_effector_error_mm``: the monitor's prediction
  error per step, steps without a prediction left out) and ``plots/models_held.csv``
  (``step, models_held``), and the same curves drawn as ``end_effector_error.png`` and
  ``models_held.png`` (the figures `dvc plots show` shows: they need no network).

Lengths are in millimetres, steps are the log's steps; a figure that cannot be computed (a log
without ground truth, a fault never detected) is null.
"""
from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline.errors import InputFileError
from pipeline.io import contracts as C
from pipeline.io.extracted import read_extracted, step_times
from pipeline.io.files import (
    read_document,
    read_table,
    regular_file,
    replaced_directory,
    write_document,
    write_text,
)
from pipeline.io.logs import open_log
from pipeline.io.schemas import load_schema, read_fit_info
from pipeline.learn.evaluate import evaluation_rows, prediction_figures, structure_figures
from pipeline.stages.detect import EVENTS_FILE, TIMELINE_FILE
from pipeline.transforms import transform_from_ros

METRICS_FILE = "metrics.json"
PLOTS_DIR = "plots"
END_EFFECTOR_CSV = "end_effector_error.csv"
MODELS_HELD_CSV = "models_held.csv"
END_EFFECTOR_PNG = "end_effector_error.png"
MODELS_HELD_PNG = "models_held.png"


@dataclass(frozen=True)
class Curves:
    """The per-step curves of a replay: ``(n,)`` arrays."""

    steps: np.ndarray  # int64
    end_effector_error_mm: np.ndarray  # float64, NaN where the monitor made no prediction
    models_held: np.ndarray  # int64


def event_key(event: Mapping[str, Any]) -> str:
    """A ground-truth event's name among the metrics: its action and step, e.g. ``fault_100``."""
    return f"{event.get('action') or 'event'}_{int(event['step'])}"


def detection_figures(events_doc: Mapping[str, Any]) -> dict[str, Any]:
    """Per ground-truth event its detection delay and recovery time (steps; null: not detected, not
    recovered), and the false detections, from detect's events.json.

    Without ground-truth events (a fault-free log, or a log of a real robot) every detection
    counts as false."""
    truth = events_doc.get("ground_truth")
    if not truth:
        return {"false_detections": len(events_doc.get("events", []))}
    out: dict[str, Any] = {"false_detections": int(truth["false_detections"])}
    for m in truth["matched"]:
        out[event_key(m)] = {"delay": m["delay"], "recovery_time": m["recovery_time"]}
    return out


def curves_from_timeline(timeline: pa.Table) -> Curves:
    return Curves(steps=timeline.column("step").to_numpy().astype(np.int64),
                  end_effector_error_mm=timeline.column("end_effector_error_t").to_numpy(zero_copy_only=False)
                  .astype(np.float64) * 1e3,
                  models_held=timeline.column("n_models").to_numpy().astype(np.int64))


def monitor_figures(curves: Curves, valid: np.ndarray) -> dict[str, Any]:
    """The replay's valid-tree fraction ``valid (n,)``, its median end-effector error (mm) and the
    most local models it held at once."""
    ee = curves.end_effector_error_mm
    return {"valid_tree_fraction": round(float(np.mean(valid)), 3) if len(valid) else None,
            "end_effector_error_mm": round(float(np.nanmedian(ee)), 1) if np.isfinite(ee).any() else None,
            "models_held_max": int(curves.models_held.max()) if len(curves.models_held) else 0}


def csv_text(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return buf.getvalue()


def plot_tables(curves: Curves) -> dict[str, str]:
    """File name -> CSV text of the curves (the error curve without the steps that have no error)."""
    ee = curves.end_effector_error_mm
    keep = np.isfinite(ee)
    return {
        END_EFFECTOR_CSV: csv_text(["step", "end_effector_error_mm"],
                                   [(int(s), round(float(e), 3)) for s, e in zip(curves.steps[keep], ee[keep])]),
        MODELS_HELD_CSV: csv_text(["step", "models_held"],
                                  [(int(s), int(n)) for s, n in zip(curves.steps, curves.models_held)]),
    }


def plot_images(curves: Curves, run_name: str) -> dict[str, bytes]:
    """File name -> PNG of each curve (what `dvc plots show` draws: an image needs no script from the
    network, where DVC's own template loads Vega from a CDN and draws a blank page offline). The bytes
    are the same on every run of the same curves (no timestamp in the file)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ee = curves.end_effector_error_mm
    keep = np.isfinite(ee)
    out = {}
    for name, x, y, label in ((END_EFFECTOR_PNG, curves.steps[keep], ee[keep], "end-effector prediction error (mm)"),
                              (MODELS_HELD_PNG, curves.steps, curves.models_held, "local models held")):
        fig = Figure(figsize=(7.0, 3.0), dpi=100)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        ax.plot(x, y, linewidth=1.0)
        ax.set_xlabel("step")
        ax.set_ylabel(label)
        ax.set_title(f"{run_name}: {label} of the monitor", fontsize=10)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        buf = io.BytesIO()
        fig.savefig(buf, format="png", metadata={"Software": None})
        out[name] = buf.getvalue()
    return out


# -- files -----------------------------------------------------------------------------------------

def ground_truth_of(log: Path) -> dict[str, Any] | None:
    """The log's ground_truth.json attachment (None for logs without one)."""
    return open_log(log).header().json_attachment(C.ATTACHMENT_GROUND_TRUTH)


def ground_truth_poses(log: Path, part: str, t_ns: np.ndarray) -> np.ndarray | None:
    """``(n, 4, 4)`` ground-truth cam_from_part of `part` at the log times `t_ns` ``(n,)`` (NaN where
    the log has none); None if the log has no ground-truth topic."""
    reader = open_log(log)
    if C.TOPIC_GROUND_TRUTH not in reader.topics():
        return None
    at = {int(t): k for k, t in enumerate(t_ns)}
    out = np.full((len(t_ns), 4, 4), np.nan)
    for m in reader.messages([C.TOPIC_GROUND_TRUTH]):
        k = at.get(int(m.log_time_ns))
        if k is None:
            continue
        for tf in m.message.transforms:
            if tf.child_frame_id == part:
                try:
                    out[k] = transform_from_ros(tf.transform)
                except ValueError:  # a zero or non-finite quaternion: no ground truth at this step
                    pass
    return out


def run_metrics(run_dir: Path, *, log: Path, model_dir: Path, extract_dir: Path, output: Path | None = None,
                plots_dir: Path | None = None) -> dict[str, Any]:
    """Write metrics.json (default ``RUN_DIR/metrics.json``) and the plot CSVs (default
    ``RUN_DIR/plots/``); returns the metrics."""
    events = read_document(run_dir / EVENTS_FILE, C.EventsDoc,
                           missing=f"{run_dir} holds no {EVENTS_FILE}; run `pipeline detect LOG -o {run_dir}` first")
    events_doc = events.model_dump(mode="json")
    timeline = read_table(run_dir / TIMELINE_FILE, C.TIMELINE)
    schema = load_schema(model_dir)
    fit_params = read_fit_info(model_dir).provenance.params
    ds, _ = read_extracted(extract_dir)
    t_ns = step_times(extract_dir)
    if not Path(log).exists():
        raise InputFileError(f"{log}: no such log")
    regular_file(log, "log")
    truth = ground_truth_of(log)
    gt_events = (events_doc.get("ground_truth") or {}).get("matched", [])
    fault_steps = [int(m["step"]) for m in gt_events]
    healthy_until = int(np.searchsorted(ds.steps, min(fault_steps))) if fault_steps else None
    rows = evaluation_rows(len(ds.steps), learn_steps=fit_params.get("learn_steps", fit_params.get("first_steps")),
                           test_every=int(fit_params.get("test_every", 5)), healthy_until=healthy_until)
    if truth is not None:
        unknown = [p for p in schema.parts if p != schema.root and p not in truth.get("parts", {})]
        if unknown:
            raise InputFileError(f"{log} has no ground truth of body part {unknown[0]} of the schema in {model_dir}: "
                                 "the log and the model do not belong together")
    poses = ground_truth_poses(log, schema.end_effector, t_ns) if truth is not None else None
    curves = curves_from_timeline(timeline)
    metrics = C.MetricsDoc.model_validate({
        "structure": structure_figures(schema, truth),
        "prediction": prediction_figures(schema, ds, rows, poses),
        "detection": detection_figures(events_doc),
        "monitor": monitor_figures(curves, timeline.column("tree_valid").to_numpy(zero_copy_only=False)),
    })
    target = Path(output or run_dir / METRICS_FILE)
    plots = Path(plots_dir or run_dir / PLOTS_DIR)
    tables: dict[str, str | bytes] = {**plot_tables(curves), **plot_images(curves, Path(run_dir).resolve().name)}
    if target.parent == plots.parent == Path(run_dir):  # one step: the document and its plots (a killed run leaves the old pair)
        with replaced_directory(target.parent, update=(target.name, plots.name)) as tmp:
            _write_metrics(tmp / target.name, tmp / plots.name, metrics, tables)
    else:  # the plots replaced whole, then the document
        with replaced_directory(plots) as tmp:
            _write_metrics(None, tmp, metrics, tables)
        write_document(target, metrics)
    return metrics.model_dump(mode="json")


def _write_metrics(document: Path | None, plots: Path, metrics: C.MetricsDoc,
                   tables: Mapping[str, str | bytes]) -> None:
    plots.mkdir(exist_ok=True)
    for name, content in tables.items():
        if isinstance(content, bytes):
            (plots / name).write_bytes(content)  # plots is a staging directory, renamed when complete
        else:
            write_text(plots / name, content)
    if document is not None:
        write_document(document, metrics)


def skipped_benchmark(name: str, *, title: str, command: str, flag: str) -> dict[str, Any]:
    """A benchmark result (contracts.BenchmarkResult) saying it was not run."""
    return C.BenchmarkResult(name=name, title=title, command=command, columns=[], rows=[],
                             notes=[f"not run: {flag} is false in params.yaml; set it to true and run `dvc repro`"]
                             ).model_dump(mode="json", exclude_defaults=True)
