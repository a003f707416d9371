"""Stage `report`: one self-contained HTML page on a `detect` run.

Reads the run directory (``summary.json``, ``events.json``, ``timeline.parquet``, ``trees.json``),
the extraction and the log the run names (when they are still where the run found them) and,
optionally, benchmark results (`pipeline.report_benchmarks`), and writes one HTML file: no
scripts, no external resources, figures as inline SVG and camera frames as inline PNG. A reader
who was not there learns what the robot learned and when it changed:

- at the top, whether anything was wrong, and if so each detected change with its ground truth;
- the log at a glance (arm, scenario, observation mode and noise, visibility per part) and a few
  camera frames with the detected markers and part axes drawn (rendered logs only);
- the learned Bayesian network and how each event changed it (the paper's Figs. 6, 10, 12);
- a good and a poor local model against the observations (Figs. 8, 9);
- prediction errors and the models held over time (Figs. 16-21);
- benchmark tables and curves beside the paper's numbers (Fig. 15, Tables 1 and 2).

The faded candidates of the graph and the two local models come from fitting the candidates again
on the steps the monitor learned its first schema from (`pipeline.fit.fit_candidates`, about a
second); every other number is read from the run's files.
"""
from __future__ import annotations

import base64
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from . import logs as L
from . import tables as T
from .errors import BodySchemaError, InputFileError
from .report_benchmarks import PAPER, Benchmark, parse_benchmark
from .report_figures import (
    EdgeStyle,
    GraphEdge,
    LocalModelCurve,
    Timeline,
    TimeMark,
    curves_svg,
    local_model_svg,
    schema_graph_svg,
    timeline_svg,
)
from .report_html import (
    Safe,
    bar,
    code,
    definition_table,
    deg,
    figure,
    image_png,
    join,
    mm,
    p,
    page,
    percent,
    section,
    table,
    tag,
)
from .report_html import step as step_text

MAX_FRAMES = 4


# --- reading the run ---------------------------------------------------------------------------
@dataclass
class Run:
    """Everything the report reads, and what it could not find (`missing`, one sentence each)."""

    run_dir: Path
    summary: dict[str, Any]
    events: list[dict[str, Any]]
    ground_truth: dict[str, Any] | None
    timeline: dict[str, np.ndarray]
    edges: list[list[dict[str, Any]]]  # per step: the tree's edges (label, window_t, valid, ...)
    trees: dict[str, Any] | None
    log: Path | None
    extraction_dir: Path | None
    extraction_summary: dict[str, Any] = field(default_factory=dict)
    recording: dict[str, str] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)

    @property
    def params(self) -> dict[str, Any]:
        return self.summary.get("provenance", {}).get("params", {})

    @property
    def name(self) -> str:
        return self.log.name if self.log is not None else Path(str(self.summary["provenance"].get("input", "run"))).name

    def tree(self, tree_id: int) -> dict[str, Any] | None:
        for t in (self.trees or {}).get("trees", []):
            if t["id"] == tree_id:
                return t
        return None

    def tree_at(self, step: int) -> dict[str, Any] | None:
        rows = np.flatnonzero(self.timeline["step"] == step)
        return None if not rows.size else self.tree(int(self.timeline["tree_id"][rows[0]]))


def load_run(run_dir: Path) -> Run:
    """Read a `pipeline detect` output directory; `InputFileError` in one line if it is not one."""
    from .detect import TIMELINE

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputFileError(f"{run_dir}: no such directory; make one with `pipeline detect LOG -o {run_dir}`")
    summary = T.read_json(run_dir / "summary.json", missing=f"{run_dir} has no summary.json: not a `pipeline detect` "
                                                            f"output directory (run `pipeline detect LOG -o {run_dir}`)")
    if not isinstance(summary, dict) or summary.get("provenance", {}).get("stage") != "detect":
        stage = summary.get("provenance", {}).get("stage") if isinstance(summary, dict) else None
        raise InputFileError(f"{run_dir / 'summary.json'} is not the summary of a detect run (stage {stage!r}); "
                             "give the output directory of `pipeline detect`")
    events_doc = T.read_json(run_dir / "events.json", missing=f"{run_dir} has no events.json; rerun `pipeline detect`")
    table_ = T.read_table(run_dir / "timeline.parquet", TIMELINE)
    timeline = {name: table_.column(name).to_numpy(zero_copy_only=False) for name in table_.schema.names
                if name != "edges"}
    for key in ("end_effector_error_t", "end_effector_error_r"):
        timeline[key] = np.asarray(timeline[key], dtype=np.float64)
    edges = table_.column("edges").to_pylist()
    trees_path = run_dir / "trees.json"
    trees = T.read_json(trees_path, missing="") if trees_path.is_file() else None
    try:
        events = list(events_doc["events"])
        for key in ("provenance", "steps"):
            summary[key]  # noqa: B018 - presence check
    except (KeyError, TypeError) as exc:
        raise InputFileError(f"{run_dir}: events.json or summary.json lacks {exc}; rerun `pipeline detect`") from None
    run = Run(run_dir, summary, events, summary.get("ground_truth"), timeline, edges, trees, None, None)
    if trees is None:
        run.missing.append("trees.json is missing (runs of an older `pipeline detect`): the Bayesian network "
                           "cannot be drawn; rerun `pipeline detect`.")
    log = _locate(summary["provenance"].get("input"), summary["provenance"].get("input_from_run"), run_dir)
    if log.exists():
        run.log = log
        try:
            run.recording = dict(L.open_log(log).header().recording())
        except BodySchemaError as exc:
            run.missing.append(f"the log could not be read ({exc}).")
    else:
        run.missing.append(f"the log {log} is no longer there: no camera frames or recording metadata.")
    ex = summary.get("extraction", {})
    ex_dir = _locate(ex.get("dir"), ex.get("dir_from_run"), run_dir)
    if (ex_dir / "summary.json").is_file():
        run.extraction_dir = ex_dir
        run.extraction_summary = T.read_json(ex_dir / "summary.json", missing="")
    else:
        run.missing.append(f"the extraction {ex_dir} is no longer there: no local models or candidates "
                           "(`pipeline detect` makes it again).")
    return run


def _locate(given: Any, from_run: Any, run_dir: Path) -> Path:
    """A path `detect` recorded: as given (relative to where it ran), else relative to the run
    directory (a report built from elsewhere, or a moved checkout)."""
    path = Path(str(given or ""))
    if path.exists() or not from_run:
        return path
    other = run_dir / str(from_run)
    return other if other.exists() else path


def load_benchmarks(directory: Path) -> list[Benchmark]:
    """Every ``*.json`` in `directory`, by file name."""
    if not directory.is_dir():
        raise InputFileError(f"--benchmarks {directory}: no such directory")
    return [parse_benchmark(T.read_json(f, missing=f"{f}: no such file"), str(f)) for f in sorted(directory.glob("*.json"))]


# --- derived from the run ----------------------------------------------------------------------
def _truth_for(run: Run, event: dict[str, Any]) -> dict[str, Any] | None:
    for row in (run.ground_truth or {}).get("matched", []):
        if row.get("detected") and row.get("detected_step") == event["detected_step"]:
            return row
    return None


def _truth_text(row: dict[str, Any]) -> str:
    return f"{row.get('action')} {row.get('kind')} at step {row['step']}" + (" (repeat)" if row.get("repeat") else "")


def _edge_text(edge: dict[str, Any]) -> str:
    acts = ", ".join(edge.get("actions", [])) or "rigid"
    return f"{edge['label']} [{acts}]"


def _replacement_text(r: dict[str, Any]) -> str:
    how = "a new model" if r["source"] == "new" else "a remembered model" if r["source"] == "history" else r["source"]
    tried = f", {r['candidates_tried']} candidate(s) tried" if r["source"] == "new" else ""
    return f"{_edge_text(r['edge'])}: {how} (#{r['edge']['model_id']}{tried}) at step {r['step']}"


# --- sections ----------------------------------------------------------------------------------
def verdict_section(run: Run) -> Safe:
    s = run.summary
    n = int(s["steps"])
    truth = (run.ground_truth or {}).get("matched", [])
    faults = [r for r in truth if r.get("action") == "fault"]
    facts = (f"{n} steps replayed, a valid tree held {percent(s.get('valid_tree_fraction'), 0)} of them; median "
             f"end-effector prediction error {mm(s.get('end_effector_error_median_m'))}.")
    if not run.events:
        if faults:
            return p(f"No change was detected, but the log's ground truth has {len(faults)} fault event(s) "
                     f"(first at step {faults[0]['step']}): every one was missed. ", facts, class_="verdict warn")
        return p("Nothing was wrong: no change of the body (or the camera) was detected. ", facts,
                 class_="verdict ok")
    head = p(f"{len(run.events)} change(s) detected. ", facts, class_="verdict alert")
    rows = []
    for e in run.events:
        gt = _truth_for(run, e)
        trigger = ("no valid tree for d_test steps" if e["trigger"] == "no-valid-tree"
                   else "a remembered model fitted better" if e["trigger"] == "recalled" else e["trigger"])
        rows.append([
            str(e["detected_step"]), f"{e['kind']} ({trigger})",
            join((_edge_text(m) for m in e["mismatching"]), "; "),
            join((_replacement_text(r) for r in e["replacements"]), "; ") if e["replacements"] else "nothing yet",
            step_text(e["recovered_step"]),
            _truth_text(gt) if gt else ("no ground truth in the log" if run.ground_truth is None else "none (false detection?)"),
            "" if gt is None else str(gt["delay"]),
            "" if gt is None or gt.get("recovery_time") is None else str(gt["recovery_time"]),
        ])
    out = [head, table(["detected at step", "what", "mismatching edge(s)", "replaced by", "valid again from step",
                        "ground truth", "delay (steps)", "recovery time (steps)"], rows)]
    if run.ground_truth is not None:
        missed = [r for r in truth if not r.get("detected")]
        notes = [f"False detections before the first fault: {run.ground_truth.get('false_detections', 0)}."]
        if missed:
            notes.append("Ground-truth events without a detection: " + "; ".join(
                f"{_truth_text(r)} (recovery time {step_text(r.get('recovery_time'))})" for r in missed) + ".")
        out.append(p(" ".join(notes), class_="note"))
    return join(out)


def log_section(run: Run, frames: Sequence[tuple[int, str, Any]]) -> Safe:
    rec = run.recording
    ex = run.extraction_summary
    s = run.summary
    observe = rec.get("observe") or ("camera" if ex.get("source") == "images" else "poses" if ex else "unknown")
    if observe == "synthetic":
        noise = (f"fast mode: ground-truth poses with Gaussian noise {float(rec.get('noise_mm', 'nan')):.1f} mm and "
                 f"{float(rec.get('noise_deg', 'nan')):.2f} deg per axis, dropout "
                 f"{float(rec.get('dropout', 'nan')) * 100:.0f} %")
    elif observe == "camera":
        noise = f"rendered camera ({rec.get('image_format') or 'compressed'} frames); poses by the project's perception"
    else:
        noise = f"poses as logged ({observe})"
    err = ex.get("error_vs_ground_truth")
    facts: list[tuple[object, object]] = [
        ("log", join([code(run.name), f" (sha256 {str(s['provenance'].get('input_sha256') or '')[:12]})"])),
        ("arm", rec.get("arm", "not recorded")), ("scenario", rec.get("scenario", "not recorded")),
        ("seed", rec.get("seed", "not recorded")), ("steps", str(s["steps"])),
        ("observation", noise),
    ]
    if err:
        facts.append(("observations against ground truth",
                      f"translation median {err['translation_mm']['median']:.1f} mm (p95 "
                      f"{err['translation_mm']['p95']:.1f}), rotation median {err['rotation_deg']['median']:.2f} deg "
                      f"(p95 {err['rotation_deg']['p95']:.2f})"))
    if rec.get("motion"):
        facts.append(("motion", rec["motion"]))
    joints = ex.get("joints") or (run.trees or {}).get("joints") or []
    facts.append(("actions (commanded joints)", ", ".join(joints) or "unknown"))
    start = s["provenance"].get("start")
    facts.append(("monitor start", {"scratch": f"learned from scratch on the first {run.params.get('learn_steps')} steps",
                                    "initial": f"the given schema {s['provenance'].get('initial')}",
                                    "state": "a restored monitor state"}.get(str(start), str(start))))
    vis = s.get("visibility", {})
    mean_vis = float(np.mean(list(vis.values()))) if vis else math.nan
    vis_rows = [[part, join([bar(v), percent(v)])] for part, v in vis.items()]
    body = [definition_table(facts),
            table(["body part", "seen in (of the steps)"], vis_rows,
                  caption=f"Visibility per body part (mean {percent(mean_vis)}; the paper: 86.8-91.9 %)")]
    if frames:
        body.append(tag("h3", "Camera frames with what perception found"))
        body.append(tag("div", *(figure(img, cap) for _, cap, img in frames), class_="frames"))
        body.append(p("Each frame is cropped to the arm and enlarged. Detected markers are outlined in yellow; every "
                      "posed body part gets its axes (x red, y green, z blue, 6 cm) and its name.", class_="note"))
    elif observe == "camera":
        body.append(p("No camera frames: the log is not where the run found it.", class_="note"))
    return section("log", "The log at a glance", *body)


def _graph_edges(tree: dict[str, Any]) -> list[GraphEdge]:
    return [GraphEdge(e["parent"], e["child"], tuple(e["actions"])) for e in tree["edges"]]


def schema_section(run: Run, fitted: Fitted | None) -> Safe:
    if run.trees is None or not run.trees.get("trees"):
        return section("schema", "The learned body schema",
                       p("No tree to draw: " + (run.missing[0] if run.trees is None else
                                                "the monitor never held a valid schema (it was learning all along).")))
    root = L.CAMERA_FRAME
    parts = run.trees["parts"]
    first = run.trees["trees"][0]
    candidates = None if fitted is None else fitted.pair_counts()
    start = run.summary["provenance"].get("start")
    svg = schema_graph_svg("schema", root, parts, _graph_edges(first), candidates=candidates)
    how = (f"learned from scratch from steps 0-{first['first_step']}" if start == "scratch"
           else "given at the start" if start == "initial" else "restored from a saved state")
    caption = (f"The body schema in use from step {first['first_step']} ({how}): body parts (boxes), the camera "
               f"{root} as the root, local models (green dots) and the actions they depend on. ")
    if fitted is not None:
        n_valid = sum(1 for r in fitted.rows if r["valid"])
        caption += (f"Grey arcs are the other pairs of parts among the {len(fitted.rows)} candidate local models "
                    f"fitted on steps 0-{fitted.n_steps - 1} ({n_valid} valid); dotted, faded arcs are pairs whose "
                    "candidates are all invalid (the paper's Fig. 10).")
    rows = []
    for e in first["edges"]:
        cand = None if fitted is None else fitted.row_for(e["parent"], e["child"], e["actions"])
        rows.append([e["label"], ", ".join(e["actions"]) or "none (rigid)", f"{e['origin']} ({e['kind']})",
                     "" if not e.get("interval") else f"{e['interval'][0]}-{e['interval'][1]}",
                     "" if cand is None else f"{mm(cand['error_t'])} / {deg(cand['error_r'])}"])
    thresholds = f"{mm(run.trees.get('theta_t'), 0)} / {run.trees.get('theta_r_deg', math.nan):.1f} deg"
    body = [figure(svg, caption),
            table(["edge (parent -> child)", "actions", "model", "trained on steps", "candidate's held-out error (t / r)"],
                  rows, caption=f"Local models of the first tree; the monitor judges them against {thresholds}")]
    if fitted is not None:
        body.append(p(f"Held-out errors: the candidate on the same parts and actions among those fitted for this "
                      f"report on steps 0-{fitted.n_steps - 1}"
                      + ("." if start == "scratch" else "; the tree's own models were given, so these are learned "
                         "models for comparison, not the ones the monitor used."), class_="note"))
    body.append(p("In words: " + "; ".join(f"{e['child']} moves with {', '.join(e['actions'])} relative to "
                                          f"{e['parent']}" if e["actions"] else
                                          f"{e['child']} is rigidly attached to {e['parent']}"
                                          for e in first["edges"]) + "."))
    if run.events:
        body.append(tag("h3", "How it changed at each event"))
    for k, e in enumerate(run.events):
        before = run.tree_at(int(e["detected_step"]) - 1) or first
        failing = {m["label"] for m in e["mismatching"]}
        tree = [GraphEdge(g.parent, g.child, g.actions, EdgeStyle.FAILED if f"{g.parent} -> {g.child}" in failing
                          else EdgeStyle.TREE) for g in _graph_edges(before)]
        extra = [GraphEdge(r["edge"]["parent"], r["edge"]["child"], tuple(r["edge"]["actions"]),
                           EdgeStyle.NEW if r["source"] == "new" else EdgeStyle.RECALLED,
                           f"#{r['edge']['model_id']} at {r['step']}") for r in e["replacements"]]
        gt = _truth_for(run, e)
        cap = [f"Event {k + 1}, detected at step {e['detected_step']}"
               + (f" ({_truth_text(gt)}, {gt['delay']} steps earlier)" if gt else "") + ": "
               + "; ".join(f"{_edge_text(m)} (model #{m['model_id']}) stopped explaining the data"
                           for m in e["mismatching"]) + ". "]
        cap.append(("Replaced by " + "; ".join(_replacement_text(r) for r in e["replacements"]) + ". ")
                   if e["replacements"] else "No replacement yet. ")
        cap.append(f"Valid again from step {step_text(e['recovered_step'])}.")
        body.append(figure(schema_graph_svg(f"event{k}", root, parts, tree, extra=extra), "".join(cap)))
    return section("schema", "The learned body schema (Bayesian network)", *body)


def local_models_section(run: Run, fitted: Fitted | None) -> Safe:
    if fitted is None:
        return section("local-models", "Local models", p("No local models: " + next(
            (m for m in run.missing if "extraction" in m), "the extraction could not be read.")))
    if not (run.trees or {}).get("trees"):
        return section("local-models", "Local models", p("No local models: the run holds no tree to take them "
                                                         "from (trees.json is missing or empty)."))
    pair = fitted.good_and_poor(run)
    if pair is None:
        return section("local-models", "Local models", p("No tree edge depends on an action: nothing to plot."))
    good, poor = pair
    body = []
    for name, row, colour, what in (("good", good, "#1f77b4", "An accurate local model (the paper's Fig. 8)"),
                                    ("poor", poor, "#d62728", "A less accurate one for the same parts (Fig. 9)")):
        if row is None:
            continue
        curve = fitted.curve(row)
        verdict = "valid" if row["valid"] else "invalid"
        caption = (f"{what}: Z {row['part_a']} -> {row['part_b']} as a function of {', '.join(row['actions'])}, "
                   f"held-out error {mm(row['error_t'])} / {deg(row['error_r'])} ({verdict}); "
                   f"{row['n_train']} training and {row['n_test']} held-out samples. "
                   "Lines: the GP's predicted translation of the relative pose; band: ±2 standard deviations of a "
                   "new observation (the component's leave-one-out noise, widened where the GP is uncertain: its "
                   "12 outputs share one variance); dots: training observations; circles: held-out ones."
                   + (f" {curve.held_fixed}" if curve.held_fixed else ""))
        body.append(figure(local_model_svg(f"local-{name}", curve, colour=colour), caption))
    body.append(p(f"Fitted for this report on steps 0-{fitted.n_steps - 1} of the extraction (every "
                  f"{fitted.test_every}th held out), as the monitor fits its candidates.", class_="note"))
    return section("local-models", "Local models (Figs. 8 and 9)", *body)


def timeline_section(run: Run) -> Safe:
    tl = run.timeline
    labels = list(dict.fromkeys(m["label"] for e in run.events for m in e["mismatching"]))
    windows = {}
    for label in labels[:4]:
        values = np.full(len(run.edges), np.nan)
        for k, edges in enumerate(run.edges):
            for e in edges or []:
                if e["label"] == label and e["window_t"] is not None:
                    values[k] = e["window_t"]
        windows[label] = values
    marks: list[TimeMark] = []
    for r in (run.ground_truth or {}).get("matched", []):
        marks.append(TimeMark(int(r["step"]), "repair" if r.get("action") == "repair" else "fault",
                              f"{r.get('action')} {r.get('kind')}"))
    for e in run.events:
        marks.append(TimeMark(int(e["detected_step"]), "detected", ", ".join(m["label"] for m in e["mismatching"])))
        if e["recovered_step"] is not None:
            marks.append(TimeMark(int(e["recovered_step"]), "recovered"))
    trees = run.trees or {}
    theta_t = float(trees.get("theta_t", run.params.get("theta_t", math.nan)))
    theta_r = math.radians(float(trees.get("theta_r_deg", run.params.get("theta_r_deg", math.nan))))
    d_test = int(run.params.get("d_test", 15))
    data = Timeline(np.asarray(tl["step"]), tl["end_effector_error_t"], tl["end_effector_error_r"],
                    np.asarray(tl["tree_valid"], dtype=bool), np.asarray(tl["learning"], dtype=bool),
                    np.asarray(tl["n_models"]), np.asarray(tl["n_training"]), windows, theta_t, theta_r,
                    str(trees.get("end_effector") or ""), marks)
    svg = timeline_svg("timeline", data, window=d_test)
    ee = trees.get("end_effector") or "the end-effector"
    caption = (f"Top: the error of the whole schema's prediction of {ee} (before each step's update; faint: "
               f"each step, bold: mean of the last {d_test}), and the window means of the edges that failed. Middle: "
               "the same for rotation. Bottom: the local models held (tree, history and candidates; the paper's "
               "Figs. 17 and 20). Grey: learning the first schema; pink: no valid tree. Vertical lines: the log's "
               "ground-truth faults (red) and repairs (green); triangles: detections; circles: valid again.")
    return section("timeline", "Prediction error and models over time (Figs. 16-21)", figure(svg, caption))


def benchmarks_section(benchmarks: Sequence[Benchmark] | None) -> Safe:
    title = "Benchmarks beside the paper (Fig. 15, Tables 1 and 2)"
    if benchmarks is None:
        return section("benchmarks", title, p(
            "No benchmark results were given. Run the benchmark scripts that write result files (e.g. ",
            code("python benchmarks/table1_detect.py"), ") into a directory and build the report with ",
            code("pipeline report RUN_DIR --benchmarks DIR"), "; the file format is in the README, section Reports."))
    if not benchmarks:
        return section("benchmarks", title, p("The benchmark directory holds no result files (*.json)."))
    body = []
    for k, b in enumerate(benchmarks):
        ours = [table(b.columns, b.rows, caption="Measured by this project")]
        if b.curves:
            ours.append(figure(curves_svg(f"bench{k}", b.curves), f"The curves of {Path(b.source).name}."))
        paper = PAPER.get(b.name) or PAPER.get(b.name.split("-")[0])  # e.g. table2-camera
        parts = [tag("div", *ours)]
        if paper is not None:
            parts.append(tag("div", table(paper.columns, paper.rows, caption=paper.title),
                             *(p(n, class_="note") for n in paper.notes)))
        body.append(tag("h3", b.title))
        body.append(tag("div", *parts, class_="side"))
        body.append(p("Produced by ", code(b.command), f" ({Path(b.source).name}).", class_="note"))
        body.extend(p(n, class_="note") for n in b.notes)
    return section("benchmarks", title, *body)


def provenance_section(run: Run, benchmarks: Sequence[Benchmark] | None) -> Safe:
    prov = run.summary["provenance"]
    files = ["summary.json", "events.json", "timeline.parquet"] + (["trees.json"] if run.trees is not None else [])
    rows: list[tuple[object, object]] = [
        ("run directory", code(run.run_dir.name)), ("files read", ", ".join(files)),
        ("log", code(prov.get("input"))),
        ("extraction", code(run.extraction_dir) if run.extraction_dir else "not found"),
        ("detect parameters", ", ".join(f"{k} {v}" for k, v in run.params.items())),
        ("pipeline version", f"detect {prov.get('version')}, report {__version__}"),
    ]
    if benchmarks:
        rows.append(("benchmark files", ", ".join(Path(b.source).name for b in benchmarks)))
    body = [definition_table(rows)]
    if run.missing:
        body.append(p("Left out: " + " ".join(run.missing), class_="note"))
    return section("provenance", "Where the numbers come from", *body)


# --- refitting the candidates (graph and Figs. 8, 9) -------------------------------------------
@dataclass
class Fitted:
    """The candidates fitted on the steps the monitor learned from."""

    ds: Any  # pipeline.fit.Dataset
    cs: Any  # pipeline.fit.CandidateSet
    n_steps: int
    test_every: int

    @property
    def rows(self) -> list[dict[str, Any]]:
        return list(self.cs.rows)

    def pair_counts(self) -> dict[tuple[str, str], tuple[int, int]]:
        out: dict[tuple[str, str], tuple[int, int]] = {}
        for r in self.cs.rows:
            v, n = out.get((r["part_a"], r["part_b"]), (0, 0))
            out[(r["part_a"], r["part_b"])] = (v + int(r["valid"]), n + 1)
        return out

    def row_for(self, a: str, b: str, actions: Sequence[str]) -> dict[str, Any] | None:
        for r in self.cs.rows:
            if {r["part_a"], r["part_b"]} == {a, b} and tuple(r["actions"]) == tuple(actions):
                return r
        return None

    def good_and_poor(self, run: Run) -> tuple[dict[str, Any], dict[str, Any] | None] | None:
        """A tree edge driven by one action, nearest the end-effector; and the worst single-action
        candidate for the same parts."""
        trees = run.trees or {}
        first = (trees.get("trees") or [{"edges": []}])[0]
        by_child = {e["child"]: e for e in first["edges"]}
        path = []
        part = trees.get("end_effector")
        while part in by_child:
            path.append(by_child[part])
            part = by_child[part]["parent"]
        ordered = path + [e for e in first["edges"] if e not in path]
        good = None
        for e in sorted(ordered, key=lambda e: len(e["actions"]) != 1):
            if e["actions"]:
                good = self.row_for(e["parent"], e["child"], e["actions"])
                if good is not None:
                    break
        if good is None:
            return None
        others = [r for r in self.cs.rows if (r["part_a"], r["part_b"]) == (good["part_a"], good["part_b"])
                  and len(r["actions"]) == 1 and r["actions"] != good["actions"] and math.isfinite(r["error_t"])]
        poor = max(others, key=lambda r: r["error_t"]) if others else None
        return good, poor

    def curve(self, row: dict[str, Any]) -> LocalModelCurve:
        from .fit import pair_vectors, split_steps
        from .gp import loo_residuals, predict

        ds = self.ds
        fit, _ = self.cs.fits[tuple(row["actions"])]
        k = int(row["model_index"])
        cols = [ds.joints.index(j) for j in row["actions"]]
        test = split_steps(len(ds.steps), self.test_every)
        a, b = ds.part_index(row["part_a"]), ds.part_index(row["part_b"])
        x_all = ds.actions[:, cols]
        lo, hi = x_all[:, 0].min(), x_all[:, 0].max()
        grid = np.tile(np.median(x_all, axis=0), (160, 1))
        grid[:, 0] = np.linspace(lo, hi, 160)
        # The GP shares one variance among its 12 outputs (rotation entries and metres): each
        # component's band is its own leave-one-out noise, widened where the model is uncertain.
        mean, latent = predict(fit, grid, models=k)
        noise = np.nanmean(loo_residuals(fit)[k][:, 9:12] ** 2, axis=0)  # (3,) m^2
        widen = 1.0 + np.maximum(latent[0], 0.0) / max(float(fit.noise_variance[k]), 1e-300)
        sd = np.sqrt(widen[:, None] * noise[None, :])
        out = []
        for rows in (np.flatnonzero(~test), np.flatnonzero(test)):
            y, mask = pair_vectors(ds, [(a, b)], rows)
            out.append((x_all[rows][mask[0], 0], y[0][mask[0]][:, 9:12]))
        held = "" if len(cols) == 1 else (f"The other action ({', '.join(row['actions'][1:])}) is held at its median.")
        return LocalModelCurve(f"Z {row['part_a']} -> {row['part_b']} | {', '.join(row['actions'])}", row["actions"][0],
                               grid[:, 0], mean[0, :, 9:12], sd, out[0][0], out[0][1],
                               out[1][0], out[1][1], held)


def refit(run: Run) -> Fitted | None:
    """The candidates on the steps the monitor learned its first schema from (the first
    ``learn_steps`` when it started from a given schema or state)."""
    if run.extraction_dir is None:
        return None
    from .fit import FitParams, first_steps, fit_candidates, read_extracted

    try:
        ds, _ = read_extracted(run.extraction_dir)
    except BodySchemaError as exc:
        run.missing.append(f"the extraction could not be read ({exc}).")
        return None
    params = run.params
    first = ((run.trees or {}).get("trees") or [None])[0]
    n = int(first["first_step"]) + 1 if first and run.summary["provenance"].get("start") == "scratch" \
        else int(params.get("learn_steps", 100))
    n = min(n, len(ds.steps))
    fp = FitParams(max_complexity=int(params.get("max_complexity", 2)), theta_t=float(params.get("theta_t", 0.15)),
                   theta_r_deg=float(params.get("theta_r_deg", 45.0)), theta_auto=bool(params.get("theta_auto", False)))
    try:
        cs = fit_candidates(first_steps(ds, n), fp)
    except BodySchemaError as exc:
        run.missing.append(f"the candidates could not be fitted ({exc}).")
        return None
    return Fitted(first_steps(ds, n), cs, n, fp.test_every)


# --- camera frames -----------------------------------------------------------------------------
def frame_steps(run: Run) -> list[int]:
    """A healthy frame, then the frames at which the first changes were detected (or spread over
    the log when nothing was)."""
    n = int(run.summary["steps"])
    steps = [min(n - 1, 10)]
    steps += [int(e["detected_step"]) for e in run.events]
    if len(steps) == 1:
        steps += [n // 2, n - 1]
    return list(dict.fromkeys(s for s in steps if 0 <= s < n))[:MAX_FRAMES]


def camera_frames(run: Run) -> list[tuple[int, str, Safe]]:
    """The chosen frames with what perception found, as (step, caption, img)."""
    if run.log is None or run.extraction_dir is None or run.extraction_summary.get("source") != "images":
        return []
    import cv2

    from .extract import gray_from_raw
    from .perception import layout_from_json
    from .report_frames import annotate_frame

    ex_params = run.extraction_summary.get("provenance", {}).get("params", {})
    image_topic = ex_params.get("image_topic", L.TOPIC_IMAGE)
    info_topic = ex_params.get("camera_info_topic", L.TOPIC_CAMERA_INFO)
    actions = T.read_table(run.extraction_dir / "actions.parquet", T.actions_schema([]))
    t_of_step = dict(zip(actions.column("step").to_pylist(), actions.column("t_ns").to_pylist()))
    wanted = {int(t_of_step[s]): s for s in frame_steps(run) if s in t_of_step}
    reader = L.open_log(run.log)
    header = reader.header()
    layout_doc = header.json_attachment(L.ATTACHMENT_FIDUCIALS)
    if layout_doc is None and ex_params.get("layout_file"):
        layout_doc = json.loads(Path(ex_params["layout_file"]).read_text())
    if layout_doc is None:
        run.missing.append("the log has no marker layout: no camera frames.")
        return []
    layout = layout_from_json(layout_doc)
    K = dist = None
    found: dict[int, tuple[int, str, Safe]] = {}
    for m in reader.messages([image_topic, info_topic]):
        if m.topic == info_topic:
            K = np.array(m.message.k, dtype=np.float64).reshape(3, 3)
            d = np.array(m.message.d, dtype=np.float64)
            dist = d if d.size and np.any(d != 0) else None
            continue
        s = wanted.get(m.log_time_ns)
        if s is None or K is None:
            continue
        if m.typename.endswith("CompressedImage"):
            bgr = cv2.imdecode(np.frombuffer(bytes(m.message.data), np.uint8), cv2.IMREAD_COLOR)
        else:
            gray = gray_from_raw(m.message)
            bgr = None if gray is None else cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
        if bgr is None:
            continue
        frame = annotate_frame(bgr, K, dist, layout)
        found[s] = (s, _frame_caption(run, s, frame.markers, frame.parts),
                    image_png(base64.b64encode(frame.png).decode("ascii"), f"camera frame at step {s}",
                              width=frame.width, height=frame.height))
        if len(found) == len(wanted):
            break
    return [found[s] for s in sorted(found)]


def _frame_caption(run: Run, s: int, n_markers: int, parts: Sequence[str]) -> str:
    phase = "healthy"
    for r in (run.ground_truth or {}).get("matched", []):
        if int(r["step"]) <= s:
            phase = f"after the {_truth_text(r)}"
    detected = [e for e in run.events if int(e["detected_step"]) == s]
    what = f"; detected here: {', '.join(m['label'] for m in detected[0]['mismatching'])}" if detected else ""
    return f"Step {s} ({phase}{what}): {n_markers} markers, {len(parts)} parts posed."


# --- the stage ---------------------------------------------------------------------------------
def build_report(run_dir: Path, *, benchmarks: Path | None = None) -> str:
    """The report of a detect run as one HTML document."""
    run = load_run(Path(run_dir))
    results = None if benchmarks is None else load_benchmarks(Path(benchmarks))
    fitted = refit(run)
    frames = camera_frames(run)
    rec = run.recording
    subtitle = " · ".join(x for x in (f"arm {rec['arm']}" if rec.get("arm") else "",
                                      f"scenario {rec['scenario']}" if rec.get("scenario") else "",
                                      f"{run.summary['steps']} steps", f"run {run.run_dir.name}") if x)
    nav = tag("nav", *(tag("a", label, href=f"#{anchor}") for anchor, label in (
        ("log", "log"), ("schema", "body schema"), ("local-models", "local models"), ("timeline", "over time"),
        ("benchmarks", "benchmarks"), ("provenance", "provenance"))))
    body = [tag("h1", f"Body schema report: {run.name}"), p(subtitle, class_="subtitle"), verdict_section(run), nav,
            log_section(run, frames), schema_section(run, fitted), local_models_section(run, fitted),
            timeline_section(run), benchmarks_section(results), provenance_section(run, results),
            tag("footer", "Made by ", code("pipeline report"), " (Sturm, Plagemann and Burgard, Body Schema Learning "
                          "for Robotic Manipulators from Visual Self-Perception). No scripts; opens offline.")]
    return page(f"Body schema report: {run.name}", *body)


@dataclass(frozen=True)
class ReportInfo:
    path: Path
    bytes: int
    seconds: float


def write_report(run_dir: Path, out: Path, *, benchmarks: Path | None = None) -> ReportInfo:
    """Build the report and write it atomically to `out`."""
    t0 = time.perf_counter()
    text = build_report(run_dir, benchmarks=benchmarks)
    data = text.encode("utf-8")
    T.atomic_write(Path(out), lambda tmp: Path(tmp).write_bytes(data))
    return ReportInfo(Path(out), len(data), time.perf_counter() - t0)
