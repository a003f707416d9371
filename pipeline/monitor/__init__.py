"""Life-long adaptation (paper section 4): watch the body schema's local models step by step, detect
when the body changes and repair only the local models that stopped explaining the data.

`Monitor.update(step, actions, observations)` is called once per step with the requested angles
(rad, by joint name) and the observed ``cam_from_part`` transforms ``(4, 4)`` of the parts seen at
that step (a part not seen is absent). It returns the events created or changed at that step.

Semantics, in the order `update` applies them:

- **Held models.** Every local model the monitor holds (the tree's edges, the history, a candidate
  in training) has a training interval (first and last step of its training samples), a training
  set and a sliding window of its last ``d_test`` out-of-sample errors (translation m, geodesic
  rotation rad, of the relative transform ``Z_a->b = Y_a^-1 Y_b`` in the direction it was fitted).
- **Predict first, then update.** For each held model whose two parts are both observed at this
  step, the error of its prediction is computed *before* the sample is added to anything, and
  appended to its window. A model in training (fewer than ``d_train`` samples) then adds the sample
  to its training set and is refitted (one small GP fit, `pipeline.learn.gp.fit_batch`, on at most
  ``d_train`` rows); at ``d_train`` samples it stops learning for good. Nothing else is ever refitted,
  unless ``refine_to`` > ``d_train`` (off by default, the paper's protocol): then a model the
  monitor made itself goes on adding samples while it is a valid tree edge and the sample's own
  error is below the thresholds, refitted every ``refine_every`` samples, up to ``refine_to``.
- **Tests.** ``test = "cusum"`` (the default) judges each tree edge by a sequential test of its
  residuals whitened by the noise model (`pipeline.monitor.sequential`): an edge is invalid from the
  step its CUSUM reaches ``ln(2 false_alarm_steps)``, and a replacement (new or remembered) is valid
  once its latest ``recall_window`` held-out residuals are consistent with the noise. The rule then
  fires at the alarm (no ``d_test`` wait) and the event's kind follows the edges that failed in it.
  At the alarm the CUSUM's change point (the first step of the run that crossed) is where the new
  regime began: a new candidate for the edge is trained at once on the recent steps since then (up to
  ``d_test`` back), not only on the steps after it was instantiated.
- **Switch test (cusum, ``switch``).** Every remembered model of a tree edge's pair of parts keeps a
  CUSUM of the log-likelihood ratio of its whitened residuals against the edge's (per step
  ``(q_edge - q_model) / 2`` plus the log ratio of their noise models, translation and rotation
  apart). When one reaches the test's threshold ``ln(2 false_alarm_steps)`` and the model's residual
  at this step is consistent with the noise, the model replaces the edge at once, before the edge's
  own alarm: a repaired joint or a fault seen before is recalled from its first informative step.
  Such a switch opens an event with trigger ``recalled`` whose evidence has test ``switch``. A
  fault-free log has no remembered model besides the tree's own, so the switch test cannot alarm on it.
  ``test = "window"`` is the paper's window test, as below.
- **Verdicts (window test).** Only the current tree's edges are monitored. A model is invalid when its window
  holds at least ``min_test`` errors and the mean translational error is >= ``theta_t`` or the mean
  rotational error >= ``theta_r``; valid when it holds ``min_test`` and both means are below. With
  fewer errors it keeps its prior verdict (valid for the initial schema, which was validated on
  held-out data when it was learned). With ``theta_auto`` the thresholds are one observation's
  3 sigma, widened by sqrt(2) for an edge between two observed parts (its relative pose carries both
  observations' noise; an edge at the camera carries one). The window only moves when both parts are seen, so an edge
  whose parts were not seen recently keeps its last verdict: an occluded part is not a failure.
  The tree is valid when all its edges are valid.
- **History.** Every model that was once valid in the tree is kept for good and keeps being tested
  every step. Whenever a tree edge is invalid and a history model reconnects the two halves of the
  tree left without that edge and is valid on its latest ``recall_window`` errors, the tree switches
  to it (the most structurally proximate first: Jaccard overlap of ``{parts} | {actions}`` with the
  failing edge), and from then on its window holds only those latest errors. The tree edge's
  invalid verdict is the evidence that the regime changed, so the remembered model is judged on
  the samples since then, not on a window still full of the regime it did not fit: this is what
  makes re-use after a repair or a repeated fault nearly instant (the paper's Table 1;
  ``recall_window = d_test`` judges it on the whole window). If no event is open, such a switch
  opens an event with trigger ``recalled``.
- **Detection rule.** When no valid tree holds for ``d_test`` consecutive steps (one with the sequential
  test), the rule fires: an
  event with trigger ``no-valid-tree``, ``detected_step`` = this step and the mismatching edges
  (the tree's invalid edges, e.g. ``hand -> tool``).
- **Repair.** While the rule holds (the tree has been invalid for ``d_test`` steps), each invalid
  edge without a history replacement gets new candidates for its pair of parts, one at a time:
  action subsets of the excited joints up to ``max_complexity``, ordered by Jaccard proximity to
  the failing edge, then lower complexity (then joints commanded next to the failing edge's
  first). A candidate is trained only on samples recorded after it was instantiated (with the
  sequential test: after the change point its alarm estimated); it joins the
  tree (and the history) once it has ``min_test`` out-of-sample errors with a valid mean, or, while
  it is still training, once its latest ``recall_window`` errors have a valid mean (its window then
  keeps only those: the errors before were made from its first few samples); with a
  full window (``d_test`` errors) and an invalid mean it is dropped and the next one instantiated,
  unless it is still learning and the mean of its latest ``recall_window`` errors is valid (its
  early errors, made from two or three training samples, must not condemn a model that converges).
  With ``speculate`` candidates start training as soon as an edge turns invalid, but are still only
  swapped in once the tree has been invalid for ``d_test`` steps.
- **Recovery.** ``recovered_step`` is the first step, not before ``detected_step``, from which a
  valid tree holds for ``recovered_hold`` consecutive steps; it is set once that is known. One event
  is open at a time: edges failing while it is open are added to its mismatching edges.
- **Camera moved.** When every current edge at ``camera_optical`` fails at once while every edge not
  touching the camera stays valid, the event's kind is ``camera-moved`` (else ``body-change``); the
  repair above then re-anchors the camera: only the camera's edges are replaced, first by a re-fit
  with the same action set (rigid for a rigid edge), and the arm's edges are kept. A re-fit of a
  joint model at the camera starts as the failing model moved rigidly at the camera's end
  (`pipeline.learn.kinematic.reanchor`, from one sample on) and fits on its own once it has twice
  the rows its kind needs. (A camera with a
  single edge to a part moved by a joint cannot be told from a fault of that joint; the rule says
  camera-moved.)

The monitor starts from a given `BodySchema` (learned by ``pipeline select``, or analytic edges),
or from scratch: it buffers the first ``learn_steps`` steps and learns the initial schema from them
with `pipeline.learn.candidates.fit_candidates` and `pipeline.learn.structure.select_tree` (retrying
every ``d_test`` steps while no valid tree exists). Its whole state can be saved and restored
(`pipeline.monitor.state`; on disk `pipeline.io.state.save_monitor` / `load_monitor`), so a robot's
next log starts from what the last one learned.

Modules: `params` (MonitorParams), `held` (the held local models), `windows` (window verdicts),
`sequential` (the sequential test's statistics and verdicts), `repair`
(the repair policy), `events` (events and step status), `core` (the Monitor), `state` (persistence).
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

from pipeline.monitor.params import MonitorParams

if TYPE_CHECKING:
    from pipeline.monitor.core import InitialLearning, Monitor, dataset_steps
    from pipeline.monitor.events import (
        EdgeRef,
        EdgeStatus,
        Event,
        EventKind,
        EventTrigger,
        Replacement,
        ReplacementSource,
        StepResult,
        StepStatus,
    )

#: name -> the module it is imported from on first use (`import pipeline.monitor.params` for a command's
#: --help does not load the monitor and what it needs)
_LAZY = {**{name: "pipeline.monitor.core" for name in ("InitialLearning", "Monitor", "dataset_steps")},
         **{name: "pipeline.monitor.events" for name in ("EdgeRef", "EdgeStatus", "Event", "EventKind", "EventTrigger",
                                                          "Replacement", "ReplacementSource", "StepResult",
                                                          "StepStatus")}}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(module), name)


__all__ = ["EdgeRef", "EdgeStatus", "Event", "EventKind", "EventTrigger", "InitialLearning", "Monitor",
           "MonitorParams", "Replacement", "ReplacementSource", "StepResult", "StepStatus", "dataset_steps"]
