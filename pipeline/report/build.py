"""The report of a `detect` run: one self-contained HTML page, rendered from what the run wrote.

Pure: `pipeline.stages.report` reads the run directory (``summary.json``, ``events.json``,
``timeline.parquet``, ``trees.json``, the first schema's candidates), the extraction and the log the
run names (for a few camera frames) and the benchmark results, and passes them here. The page has
no scripts and no external resources; figures are inline SVG and camera frames inline PNG. A reader
who was not there learns what the robot learned and when it changed:

- at the top, whether the run holds a body schema worth believing (`pipeline.report.verdict`; if
  not, why and what to do), whether anything was wrong, and if so each detected change with its
  ground truth;
- the log at a glance (arm, scenario, observation mode and noise, visibility per part) and a few
  camera frames with the detected markers and part axes drawn (rendered logs only);
- the learned Bayesian network and how each event changed it (the paper's Figs. 6, 10, 12);
- a good and a poor local model against the observations (Figs. 8, 9);
- prediction errors and the models held over time (Figs. 16-21);
- benchmark tables and curves beside the paper's numbers (Fig. 15, Tables 1 and 2).

The faded candidates of the graph and the two local models are the candidates the first schema was
chosen among (written by detect when it learned from scratch, or by fit beside a given schema).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import __version__
from pipeline.learn import gp
from pipeline.learn import kinematic as kin
from pipeline.learn.dataset import Dataset, pair_vectors, split_steps
from pipeline.learn.schema import LearnedModels
from pipeline.report.benchmarks import PAPER, Benchmark
from pipeline.report.figures import (
    DetectionPanel,
    EdgeStyle,
    GraphEdge,
    LocalModelCurve,
    Timeline,
    TimeMark,
    curves_svg,
    detections_svg,
    graph_is_wide,
    local_model_svg,
    schema_graph_svg,
    timeline_svg,
)
from pipeline.report.html import (
    Safe,
    bar,
    code,
    definition_table,
    deg,
    figure,
    join,
    mm,
    p,
    page,
    percent,
    section,
    table,
    tag,
)
from pipeline.report.html import step as step_text
from pipeline.report.verdict import judge_run
from pipeline.transforms import CAMERA_FRAME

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
    def start(self) -> str:
        return str(self.summary.get("start"))

    @property
    def name(self) -> str:
        return self.log.name if self.log is not None else Path(str(self.summary["inputs"].get("extraction", "run"))).name

    def tree(self, tree_id: int) -> dict[str, Any] | None:
        for t in (self.trees or {}).get("trees", []):
            if t["id"] == tree_id:
                return t
        return None

    def tree_at(self, step: int) -> dict[str, Any] | None:
        rows = np.flatnonzero(self.timeline["step"] == step)
        return None if not rows.size else self.tree(int(self.timeline["tree_id"][rows[0]]))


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


def run_verdict(run: Run) -> dict[str, Any]:
    """The run's verdict as detect wrote it into ``summary.json``, or judged here from the run's own
    files for a summary written before there were verdicts."""
    doc = run.summary.get("verdict")
    if doc is not None:
        return dict(doc)
    tl = run.timeline
    theta_t = float((run.trees or {}).get("theta_t", run.params.get("theta_t", math.nan)))
    return judge_run(learning=np.asarray(tl["learning"], dtype=bool), tree_valid=np.asarray(tl["tree_valid"], dtype=bool),
                     end_effector_error_t=np.asarray(tl["end_effector_error_t"], dtype=np.float64), theta_t=theta_t,
                     visibility=run.summary.get("visibility", {}), start=run.start,
                     learn_steps=int(run.params.get("learn_steps", 100)),
                     test_window=int(run.params.get("d_test", 0))).model_dump(mode="json")


def _with_code(text: str) -> Safe:
    """`text` with its `backquoted` spans as code."""
    return join(code(piece) if k % 2 else piece for k, piece in enumerate(text.split("`")))


# --- sections ----------------------------------------------------------------------------------
def verdict_section(run: Run) -> Safe:
    s = run.summary
    n = int(s["steps"])
    truth = (run.ground_truth or {}).get("matched", [])
    faults = [r for r in truth if r.get("action") == "fault"]
    facts = (f"{n} steps replayed, a valid tree held {percent(s.get('valid_tree_fraction'), 0)} of them; median "
             f"end-effector prediction error {mm(s.get('end_effector_error_median_m'))}.")
    verdict = run_verdict(run)
    out: list[Safe] = []
    if not verdict["reliable"]:
        reasons = "; ".join(verdict["reasons"])
        out.append(p(tag("strong", "No reliable body schema: "), reasons[:1].upper() + reasons[1:] + ". ", facts,
                     class_="verdict alert"))
        out.append(p(tag("strong", "What to do: "), _with_code(" ".join(verdict["advice"])), class_="note"))
        if not run.events:
            unseen = (f" The log's ground truth has {len(faults)} fault event(s) (first at step {faults[0]['step']}): "
                      "every one was missed." if faults else "")
            out.append(p("No change was detected, which says nothing about the body here: the monitor could not "
                         "tell a changed body from the one it learned." + unseen, class_="note"))
            return join(out)
    elif not run.events:
        if faults:
            return p(f"No change was detected, but the log's ground truth has {len(faults)} fault event(s) "
                     f"(first at step {faults[0]['step']}): every one was missed. ", facts, class_="verdict warn")
        return p("Nothing was wrong: no change of the body (or the camera) was detected. ", facts,
                 class_="verdict ok")
    head = (p(f"{len(run.events)} change(s) detected, by a monitor whose schema was not reliable (above).",
              class_="verdict warn") if out else p(f"{len(run.events)} change(s) detected. ", facts,
                                                   class_="verdict alert"))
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
    out += [head, table(["detected at step", "what", "mismatching edge(s)", "replaced by", "valid again from step",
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
        ("log", join([code(run.name), f" (sha256 {str(ex.get('provenance', {}).get('input_sha256') or '')[:12]})"])),
        ("arm", rec.get("arm", "not recorded")), ("scenario", rec.get("scenario", "not recorded")),
        ("seed", rec.get("seed", "not recorded")), ("steps", str(s["steps"])),
        ("observation", noise),
    ]
    if err:
        facts.append(("observations against ground truth",
                      f"translation median {err['translation_mm']['median']:.1f} mm (p95 "
                      f"{err['translation_mm']['p95']:.1f})" + (
                          "; positions only" if not err.get("rotation_deg") else
                          f", rotation median {err['rotation_deg']['median']:.2f} deg "
                          f"(p95 {err['rotation_deg']['p95']:.2f})")))
    if rec.get("motion"):
        facts.append(("motion", rec["motion"]))
    joints = ex.get("joints") or (run.trees or {}).get("joints") or []
    facts.append(("actions (commanded joints)", ", ".join(joints) or "unknown"))
    start = run.start
    facts.append(("monitor start", {"scratch": f"learned from scratch on the first {run.params.get('learn_steps')} steps",
                                    "initial": f"the given schema {s['inputs'].get('initial')}",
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
    root = CAMERA_FRAME
    parts = run.trees["parts"]
    first = run.trees["trees"][0]
    candidates = None if fitted is None else fitted.pair_counts()
    start = run.start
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
    thresholds = test_text(run.trees.get("test")) or \
        f"{mm(run.trees.get('theta_t'), 0)} / {run.trees.get('theta_r_deg', math.nan):.1f} deg"
    body = [figure(svg, caption, scroll=graph_is_wide(svg)),
            table(["edge (parent -> child)", "actions", "model", "trained on steps", "candidate's held-out error (t / r)"],
                  rows, caption=f"Local models of the first tree; the monitor judges them against {thresholds}")]
    if fitted is not None:
        body.append(p(f"Held-out errors: the candidate on the same parts and actions among those fitted on "
                      f"steps 0-{fitted.n_steps - 1}"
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
        event_svg = schema_graph_svg(f"event{k}", root, parts, tree, extra=extra)
        body.append(figure(event_svg, "".join(cap), scroll=graph_is_wide(event_svg)))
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
                   + _model_words(row.get("kind") or "gp") +
                   " Lines: the model's predicted translation of the relative pose; band: ±2 standard deviations of "
                   "a new observation (" + ("the component's leave-one-out noise, widened where the GP is uncertain: "
                                            "its 12 outputs share one variance" if (row.get("kind") or "gp") == "gp"
                                            else "the model's parameter uncertainty plus its residual noise") +
                   "); dots: training observations; circles: held-out ones."
                   + (f" {curve.held_fixed}" if curve.held_fixed else ""))
        body.append(figure(local_model_svg(f"local-{name}", curve, colour=colour), caption))
    body.append(p(f"Fitted on steps 0-{fitted.n_steps - 1} of the extraction (every "
                  f"{fitted.test_every}th held out): the candidates the first schema was chosen among.", class_="note"))
    return section("local-models", "Local models (Figs. 8 and 9)", *body)


def _model_words(kind: str) -> str:
    return {"gp": "A Gaussian process.", "kinematic": "A kinematic joint model (axis, position and scale learned).",
            "corrected": "A kinematic joint model with a Gaussian process on its residual."}.get(kind, kind)


def _edge_series(run: Run, label: str, key: str) -> np.ndarray:
    """Per timeline row the value `key` of the tree edge `label` (NaN where it is absent)."""
    values = np.full(len(run.edges), np.nan)
    for k, edges in enumerate(run.edges):
        for e in edges or []:
            if e["label"] == label and e.get(key) is not None:
                values[k] = e[key]
    return values


#: steps drawn before a detection in its evidence panel
EVIDENCE_STEPS = 40


def detection_panels(run: Run) -> list[DetectionPanel]:
    """Per detection and failing edge, what its test judged: the statistic of the edge's model over
    the steps before the detection (from the timeline) and at the detection (from the event's
    evidence, taken before the edge was replaced), with its threshold. A run written before the
    evidence was recorded draws the window means against the thresholds in trees.json."""
    steps = np.asarray(run.timeline["step"])
    trees = run.trees or {}
    test = str(((trees.get("test") or {}).get("test")) or "window")
    panels = []
    for e in run.events:
        evidence = {v["label"]: v for v in e.get("evidence", [])}
        for m in e["mismatching"][:4]:
            label = m["label"]
            at = int(evidence[label]["step"]) if label in evidence else int(e["detected_step"])
            before = (steps >= at - EVIDENCE_STEPS) & (steps < at)
            if label in evidence:
                v = evidence[label]
                kind, thr_t, thr_r, at_t, at_r = (v["test"], float(v["threshold_t"]), float(v["threshold_r"]),
                                                  float(v["statistic_t"]), float(v["statistic_r"]))
                key_t, key_r = "statistic_t", "statistic_r"
            else:  # an older run: the window means, the thresholds of trees.json
                kind, key_t, key_r = test, "window_t", "window_r"
                thr_t = float(trees.get("theta_t", math.nan))
                thr_r = math.radians(float(trees.get("theta_r_deg", math.nan)))
                row = np.flatnonzero(steps == at)
                at_t = float(_edge_series(run, label, key_t)[row[0]]) if row.size else math.nan
                at_r = float(_edge_series(run, label, key_r)[row[0]]) if row.size else math.nan
            if kind == "switch":  # the switch statistics are not in the timeline: the value at the switch
                before = np.zeros_like(before)
            st = np.append(_edge_series(run, label, key_t)[before], at_t)
            sr = np.append(_edge_series(run, label, key_r)[before], at_r)
            what = {"cusum": "CUSUM of the whitened residuals",
                    "switch": "a remembered model explained it better (switch test: CUSUM of the log-likelihood ratio)"}
            title = (f"event {e['index']} ({e['trigger']}, step {e['detected_step']}): {label}, "
                     + what.get(kind, "window mean of the errors"))
            joint = (evidence.get(label) or {}).get("statistic_joint")
            panels.append(DetectionPanel(title, kind, np.append(steps[before], at), st, sr, thr_t, thr_r, at,
                                         at_t, at_r, math.nan if joint is None else float(joint)))
    return panels


def detections_figure(run: Run) -> Safe:
    panels = detection_panels(run)
    if not panels:
        return Safe("")
    caption = ("Why each change was detected: for each detection and failing edge, the statistic its test "
               "judged (left translation, right rotation; the window mean of the errors for the window test, the "
               "CUSUM of the residuals whitened by the noise model for the sequential test) over the steps before "
               "it, and the value at the detection step (a triangle where it reached its threshold, dashed), "
               "taken before the edge was replaced.")
    return figure(detections_svg("detections", panels), caption)


def timeline_section(run: Run) -> Safe:
    tl = run.timeline
    labels = list(dict.fromkeys(m["label"] for e in run.events for m in e["mismatching"]))
    windows = {label: _edge_series(run, label, "window_t") for label in labels[:4]}
    windows_r = {label: _edge_series(run, label, "window_r") for label in labels[:4]}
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
                    np.asarray(tl["n_models"]), np.asarray(tl["n_training"]), windows, windows_r, theta_t, theta_r,
                    str(trees.get("end_effector") or ""), marks)
    svg = timeline_svg("timeline", data, window=d_test)
    ee = trees.get("end_effector") or "the end-effector"
    caption = (f"Top: the error of the whole schema's prediction of {ee} (before each step's update; faint: "
               f"each step, bold: mean of the last {d_test}), and the window means of the edges that failed. Middle: "
               "the same for rotation. Bottom: the local models held (tree, history and candidates; the paper's "
               "Figs. 17 and 20). Grey: learning the first schema; pink: no valid tree. Vertical lines: the log's "
               "ground-truth faults (red) and repairs (green); triangles: detections; circles: valid again.")
    return section("timeline", "Prediction error and models over time (Figs. 16-21)", figure(svg, caption),
                   detections_figure(run))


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


def test_text(test: dict[str, Any] | None) -> str:
    """The test and the thresholds in force, in words ('' for a run that did not record them)."""
    if not test:
        return ""
    if test["test"] == "cusum":
        return (f"a CUSUM of the whitened residuals per edge, threshold {test['cusum_threshold']:.2f} "
                f"(a mean of {test['false_alarm_steps']:.3g} steps between false alarms per edge; noise of one "
                f"observation at least {test['noise_t_mm']:.1f} mm / {test['noise_r_deg']:.2f} deg per axis)")
    return (f"the window mean of the last {test['d_test']} errors against {test['theta_t_m'] * 1e3:.1f} mm / "
            f"{test['theta_r_deg']:.2f} deg")


def provenance_section(run: Run, benchmarks: Sequence[Benchmark] | None) -> Safe:
    prov = run.summary["provenance"]
    files = ["summary.json", "events.json", "timeline.parquet"] + (["trees.json"] if run.trees is not None else [])
    rows: list[tuple[object, object]] = [
        ("run directory", code(run.run_dir.name)), ("files read", ", ".join(files)),
        ("log", code(prov.get("input"))),
        ("extraction", code(run.extraction_dir) if run.extraction_dir else "not found"),
        ("detect parameters", ", ".join(f"{k} {v}" for k, v in run.params.items())),
        ("test in force", test_text(run.summary.get("test")) or "not recorded (a run of an older version)"),
        ("pipeline version", f"detect {prov.get('version')}, report {__version__}"),
    ]
    if benchmarks:
        rows.append(("benchmark files", ", ".join(Path(b.source).name for b in benchmarks)))
    body = [definition_table(rows)]
    if run.missing:
        body.append(p("Left out: " + " ".join(run.missing), class_="note"))
    return section("provenance", "Where the numbers come from", *body)


# --- the candidates of the first schema (graph and Figs. 8, 9) ---------------------------------
@dataclass
class Fitted:
    """The candidates of the first schema (as detect or fit wrote them) and the steps they were fitted on."""

    ds: Dataset  # the steps the candidates were fitted on
    rows: list[dict[str, Any]]  # candidates.parquet
    fits: dict[str, LearnedModels]  # the models by file name (the rows' model_file)
    n_steps: int
    test_every: int

    def pair_counts(self) -> dict[tuple[str, str], tuple[int, int]]:
        out: dict[tuple[str, str], tuple[int, int]] = {}
        for r in self.rows:
            v, n = out.get((r["part_a"], r["part_b"]), (0, 0))
            out[(r["part_a"], r["part_b"])] = (v + int(r["valid"]), n + 1)
        return out

    def row_for(self, a: str, b: str, actions: Sequence[str]) -> dict[str, Any] | None:
        for r in self.rows:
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
        others = [r for r in self.rows if (r["part_a"], r["part_b"]) == (good["part_a"], good["part_b"])
                  and len(r["actions"]) == 1 and r["actions"] != good["actions"] and math.isfinite(r["error_t"])]
        poor = max(others, key=lambda r: r["error_t"]) if others else None
        return good, poor

    def curve(self, row: dict[str, Any]) -> LocalModelCurve:
        ds = self.ds
        fit = self.fits[row["model_file"]]
        k = int(row["model_index"])
        cols = [ds.joints.index(j) for j in row["actions"]]
        test = split_steps(len(ds.steps), self.test_every)
        a, b = ds.part_index(row["part_a"]), ds.part_index(row["part_b"])
        x_all = ds.actions[:, cols]
        lo, hi = x_all[:, 0].min(), x_all[:, 0].max()
        grid = np.tile(np.median(x_all, axis=0), (160, 1))
        grid[:, 0] = np.linspace(lo, hi, 160)
        if isinstance(fit, gp.BatchFit):
            # The GP shares one variance among its 12 outputs (rotation entries and metres): each
            # component's band is its own leave-one-out noise, widened where the model is uncertain.
            mean, latent = gp.predict(fit, grid, models=k)
            translation = mean[0, :, 9:12]
            noise = np.nanmean(gp.loo_residuals(fit)[k][:, 9:12] ** 2, axis=0)  # (3,) m^2
            widen = 1.0 + np.maximum(latent[0], 0.0) / max(float(fit.noise_variance[k]), 1e-300)
            sd = np.sqrt(widen[:, None] * noise[None, :])
        else:
            # a joint model: its parameter uncertainty (delta method) plus its residual noise, per axis
            base = fit.kinematic if isinstance(fit, kin.CorrectedFit) else fit
            pred = kin.predict_corrected(fit, grid, models=k) if isinstance(fit, kin.CorrectedFit) \
                else kin.predict(fit, grid, models=k)
            translation = pred[0, :, :3, 3]
            var = kin.translation_variance(base, grid, models=k, include_noise=True)[0]
            sd = np.repeat(np.sqrt(np.maximum(var, 0.0))[:, None], 3, axis=1)
        out = []
        for rows in (np.flatnonzero(~test), np.flatnonzero(test)):
            y, mask = pair_vectors(ds, [(a, b)], rows)
            out.append((x_all[rows][mask[0], 0], y[0][mask[0]][:, 9:12]))
        held = "" if len(cols) == 1 else (f"The other action ({', '.join(row['actions'][1:])}) is held at its median.")
        return LocalModelCurve(f"Z {row['part_a']} -> {row['part_b']} | {', '.join(row['actions'])}", row["actions"][0],
                               grid[:, 0], translation, sd, out[0][0], out[0][1],
                               out[1][0], out[1][1], held)


# --- camera frames -----------------------------------------------------------------------------
def frame_steps(run: Run) -> list[int]:
    """An early frame, then the frames at which the first changes were detected (or spread over the
    log when nothing was)."""
    n = int(run.summary["steps"])
    steps = [min(n - 1, 10)]
    steps += [int(e["detected_step"]) for e in run.events]
    if len(steps) == 1:
        steps += [n // 2, n - 1]
    return list(dict.fromkeys(s for s in steps if 0 <= s < n))[:MAX_FRAMES]


def _frame_caption(run: Run, s: int, n_markers: int, parts: Sequence[str]) -> str:
    """What is known about step `s`: the ground truth's word where the log has one, else only what
    the monitor said (it cannot know that a body is healthy, only that it detected no change)."""
    ex = run.extraction_summary
    if run.ground_truth is not None or ex.get("ground_truth_events") is not None or ex.get("error_vs_ground_truth"):
        matched = (run.ground_truth or {}).get("matched", [])
        phase = "ground truth: no fault yet" if matched else "ground truth: no fault in the log"
        for r in matched:
            if int(r["step"]) <= s:
                phase = f"ground truth: after the {_truth_text(r)}"
    else:
        before = [int(e["detected_step"]) for e in run.events if int(e["detected_step"]) <= s]
        phase = (f"change detected at step {before[-1]}" if before
                 else "no change detected yet" if run.events else "no change detected")
    detected = [e for e in run.events if int(e["detected_step"]) == s]
    what = f"; detected here: {', '.join(m['label'] for m in detected[0]['mismatching'])}" if detected else ""
    return f"Step {s} ({phase}{what}): {n_markers} markers, {len(parts)} parts posed."


# --- the page ----------------------------------------------------------------------------------
def build_report(run: Run, *, benchmarks: Sequence[Benchmark] | None = None, fitted: Fitted | None = None,
                 frames: Sequence[tuple[int, str, Safe]] = ()) -> str:
    """The report of a detect run as one HTML document (`pipeline.stages.report` gathers what it shows)."""
    rec = run.recording
    subtitle = " · ".join(x for x in (f"arm {rec['arm']}" if rec.get("arm") else "",
                                      f"scenario {rec['scenario']}" if rec.get("scenario") else "",
                                      f"{run.summary['steps']} steps", f"run {run.run_dir.name}") if x)
    nav = tag("nav", *(tag("a", label, href=f"#{anchor}") for anchor, label in (
        ("log", "log"), ("schema", "body schema"), ("local-models", "local models"), ("timeline", "over time"),
        ("benchmarks", "benchmarks"), ("provenance", "provenance"))))
    body = [tag("h1", f"Body schema report: {run.name}"), p(subtitle, class_="subtitle"), verdict_section(run), nav,
            log_section(run, frames), schema_section(run, fitted), local_models_section(run, fitted),
            timeline_section(run), benchmarks_section(benchmarks), provenance_section(run, benchmarks),
            tag("footer", "Made by ", code("pipeline report"), " (Sturm, Plagemann and Burgard, Body Schema Learning "
                          "for Robotic Manipulators from Visual Self-Perception). No scripts; opens offline.")]
    return page(f"Body schema report: {run.name}", *body)
