"""A fleet of logs through `detect`: one task per log on an `Engine`, and ``fleet.parquet``.

Each task is `run_detect_task` on a `DetectTask`: it replays one log into its own run directory and
returns a `TaskOutcome`, also when the log is bad (a missing, truncated or malformed file is the
outcome's ``error``, one line, and the other logs go on). At the end the outcomes become
``fleet.parquet`` (`contracts.FLEET`), one row per input in the order given.
"""
from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import pyarrow as pa

from pipeline.errors import BodySchemaError, InputFileError
from pipeline.io import contracts as C
from pipeline.io.files import write_table
from pipeline.monitor import MonitorParams
from pipeline.perception.extraction import ExtractParams
from pipeline.stages.engine import peak_rss_mb, worker_name

FLEET_FILE = "fleet.parquet"


@dataclass(frozen=True)
class DetectTask:
    """One log of a fleet and everything its run needs (picklable: it travels to a worker)."""

    source: Path
    out_dir: Path
    params: MonitorParams
    cache_root: Path
    initial: Path | None = None
    force: bool = False
    report: bool = True
    annotations: bool = False
    strict: bool = False
    extract_params: ExtractParams | None = None  # how a log is extracted (default: extract's defaults)
    min_motion: float | None = None  # run_detect's (None: from the log's motion)

    def absolute(self) -> DetectTask:
        """The task with absolute paths (a Dask worker started in another directory reads them too)."""
        return replace(self, source=self.source.absolute(), out_dir=self.out_dir.absolute(),
                       cache_root=self.cache_root.absolute(),
                       initial=None if self.initial is None else self.initial.absolute())


@dataclass(frozen=True)
class TaskOutcome:
    """What one task gave: the run's summary, or the error that stopped it."""

    source: Path
    out_dir: Path
    summary: C.DetectSummary | None
    error: str | None
    arm: str | None
    seconds: float
    peak_rss_mb: float
    worker: str

    @property
    def ok(self) -> bool:
        return self.error is None


def run_detect_task(task: DetectTask) -> TaskOutcome:
    """Run one log; a bad input (any project error) is returned as the outcome's error, not raised.

    Other exceptions are bugs of ours: they are returned as well (type and message), so that one
    log does not stop a fleet, and the CLI exits 1."""
    from pipeline.stages.detect import run_detect

    t0 = time.perf_counter()
    summary = None
    error = None
    try:
        if not task.source.exists() and worker_name().startswith(("tcp://", "tls://", "inproc://")):
            raise InputFileError(f"{task.source}: no such file or directory on Dask worker {worker_name()}; "
                                 "workers read the inputs under the paths given here: put the logs on a file "
                                 "system every worker mounts at the same path")
        summary = run_detect(task.source, task.out_dir, task.params, cache_root=task.cache_root,
                             initial=task.initial, force=task.force, annotations=task.annotations,
                             strict=task.strict, extract_params=task.extract_params, min_motion=task.min_motion)
        if task.report:
            from pipeline.stages.report import write_report

            write_report(task.out_dir, task.out_dir / "report.html")
    except BodySchemaError as exc:
        error = str(exc)
    except Exception as exc:  # noqa: BLE001 - a bug on one log must not stop the fleet; the row says what
        error = f"internal error ({type(exc).__name__}): {exc}"
    return TaskOutcome(task.source, task.out_dir, summary, error, arm_of(task.source), time.perf_counter() - t0,
                       peak_rss_mb(), worker_name())


def arm_of(source: Path) -> str | None:
    """The arm a log's recording metadata names (None: not a log of ours, or unreadable)."""
    from pipeline.io.logs import LogReader

    path = Path(source)
    if path.is_dir():  # an extraction: the arm of the log it came from, if that is still there
        from pipeline.stages.detect import is_extraction, resolve_source

        if not is_extraction(path):
            return None
        try:
            log = resolve_source(path, path.parent).log
        except BodySchemaError:
            return None
        if log is None or not log.is_file():
            return None
        path = log
    try:
        return LogReader(path).header().recording().get("arm") or None
    except (BodySchemaError, OSError, ValueError):
        return None


def fleet_table(outcomes: Sequence[TaskOutcome]) -> pa.Table:
    """`contracts.FLEET`: one row per outcome."""
    rows: dict[str, list[object]] = {f.name: [] for f in C.FLEET}
    for o in outcomes:
        s = o.summary
        gt = s.ground_truth if s is not None else None
        row = {"input": str(o.source), "output": str(o.out_dir), "arm": o.arm, "status": "ok" if o.ok else "failed",
               "error": o.error, "steps": None if s is None else s.steps,
               "detections": None if s is None else s.n_events,
               "detected_steps": None if s is None else [e.detected_step for e in s.events],
               "delays": None if gt is None else [m.delay for m in gt.matched if m.delay is not None],
               # without ground truth (a real robot's log) every detection counts as false, as in the metrics
               "false_detections": None if s is None else s.n_events if gt is None else gt.false_detections,
               "valid_tree_fraction": None if s is None else s.valid_tree_fraction,
               "end_effector_error_median_m": None if s is None else s.end_effector_error_median_m,
               "seconds": o.seconds, "peak_rss_mb": o.peak_rss_mb, "worker": o.worker}
        for name, value in row.items():
            rows[name].append(value)
    return pa.table({f.name: pa.array(rows[f.name], type=f.type) for f in C.FLEET}, schema=C.FLEET)


def write_fleet(path: Path, outcomes: Sequence[TaskOutcome]) -> pa.Table:
    table = fleet_table(outcomes)
    write_table(Path(path), table, C.FLEET)
    return table


def memory_per_worker(outcomes: Sequence[TaskOutcome]) -> dict[str, float]:
    """Peak resident memory (MB) of each worker process that ran a task."""
    out: dict[str, float] = {}
    for o in outcomes:
        out[o.worker] = max(out.get(o.worker, 0.0), o.peak_rss_mb)
    return dict(sorted(out.items()))
