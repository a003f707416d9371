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
  to its training set and is refitted (one small GP fit, `pipeline.gp.fit_batch`, on at most
  ``d_train`` rows); at ``d_train`` samples it stops learning for good. Nothing else is ever refitted,
  unless ``refine_to`` > ``d_train`` (off by default, the paper's protocol): then a model the
  monitor made itself goes on adding samples while it is a valid tree edge and the sample's own
  error is below the thresholds, refitted every ``refine_every`` samples, up to ``refine_to``.
- **Verdicts.** Only the current tree's edges are monitored. A model is invalid when its window
  holds at least ``min_test`` errors and the mean translational error is >= ``theta_t`` or the mean
  rotational error >= ``theta_r``; valid when it holds ``min_test`` and both means are below. With
  fewer errors it keeps its prior verdict (valid for the initial schema, which was validated on
  held-out data when it was learned). The window only moves when both parts are seen, so an edge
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
- **Detection rule.** When no valid tree holds for ``d_test`` consecutive steps, the rule fires: an
  event with trigger ``no-valid-tree``, ``detected_step`` = this step and the mismatching edges
  (the tree's invalid edges, e.g. ``hand -> tool``).
- **Repair.** While the rule holds (the tree has been invalid for ``d_test`` steps), each invalid
  edge without a history replacement gets new candidates for its pair of parts, one at a time:
  action subsets of the excited joints up to ``max_complexity``, ordered by Jaccard proximity to
  the failing edge, then lower complexity (then joints commanded next to the failing edge's
  first). A candidate is trained only on samples recorded after it was instantiated; it joins the
  tree (and the history) once it has ``min_test`` out-of-sample errors with a valid mean; with a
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
  with the same action set (rigid for a rigid edge), and the arm's edges are kept. (A camera with a
  single edge to a part moved by a joint cannot be told from a fault of that joint; the rule says
  camera-moved.)

The monitor starts from a given `BodySchema` (learned by ``pipeline select``, or analytic edges),
or from scratch: it buffers the first ``learn_steps`` steps and learns the initial schema from them
with `pipeline.fit.fit_candidates` and `pipeline.structure.select_tree` (retrying every ``d_test``
steps while no valid tree exists). `Monitor.save` / `Monitor.load` keep the whole state in a JSON
file and an ``.npz`` of arrays (never pickle), so a robot's next log starts from what the last one
learned.
"""
from __future__ import annotations

import enum
import itertools
import math
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from . import gp
from .errors import BodySchemaError, ConfigError, InputFileError
from .fit import CAMERA, Dataset, FitParams, fit_candidates
from .schema import AnalyticModel, BodySchema, ModelKind, SchemaEdge
from .structure import NoValidTreeError, candidates_from_rows, select_tree
from .tables import atomic_write, read_json, write_json
from .transforms import invert

FORMAT = "pipeline-monitor"
FORMAT_VERSION = 1
STATE_JSON = "monitor.json"
STATE_ARRAYS = "monitor.npz"


@dataclass(frozen=True)
class MonitorParams:
    """Windows, thresholds and limits of the monitor (the paper's Scenario 1/2 protocol by default)."""

    d_train: int = 30  # training samples of a new local model
    d_test: int = 15  # out-of-sample errors in a model's window; steps without a valid tree before the rule fires
    min_test: int = 5  # errors a window needs before its verdict counts
    theta_t: float = 0.150  # metres, mean translational error of a valid model
    theta_r_deg: float = 45.0  # degrees, mean rotational error of a valid model
    max_complexity: int = 2  # actions of a new candidate (and of the schema learned from scratch)
    recovered_hold: int = 5  # consecutive valid steps that make a recovery
    learn_steps: int = 100  # from scratch: steps buffered before the initial schema is learned
    speculate: bool = False  # train replacement candidates as soon as an edge turns invalid
    recall_window: int = 5  # latest errors a history model is judged on to be recalled (d_test: the whole window)
    theta_auto: bool = False  # from scratch: thresholds = 3 sigma estimated while learning (as `fit --theta auto`)
    trim: float = 0.0  # fraction of a window's largest errors left out of its mean (0: the paper's mean)
    refine_to: int = 0  # > d_train: a new model keeps learning while valid in the tree, up to this many samples
    refine_every: int = 5  # refit a refining model every this many added samples

    def __post_init__(self) -> None:
        for name in ("d_train", "d_test", "min_test", "recovered_hold"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"monitor parameter {name} must be >= 1, got {getattr(self, name)}")
        if self.d_train < 2:
            raise ConfigError(f"monitor parameter d_train must be >= 2 (a GP needs two rows), got {self.d_train}")
        if self.min_test > self.d_test:
            raise ConfigError(f"min_test ({self.min_test}) must not exceed d_test ({self.d_test})")
        if not (math.isfinite(self.theta_t) and self.theta_t > 0 and math.isfinite(self.theta_r_deg)
                and self.theta_r_deg > 0):
            raise ConfigError("monitor thresholds theta_t and theta_r_deg must be positive")
        if not 0.0 <= self.trim < 0.5:
            raise ConfigError(f"trim must be a fraction in [0, 0.5), got {self.trim}")
        if not 1 <= self.recall_window <= self.d_test:
            raise ConfigError(f"recall_window must be between 1 and d_test ({self.d_test}), got {self.recall_window}")
        if self.max_complexity < 0:
            raise ConfigError(f"max_complexity must be >= 0, got {self.max_complexity}")
        if self.refine_to and self.refine_to <= self.d_train:
            raise ConfigError(f"refine_to must be 0 (off) or above d_train ({self.d_train}), got {self.refine_to}")
        if self.refine_every < 1:
            raise ConfigError(f"refine_every must be >= 1, got {self.refine_every}")
        if self.learn_steps < 10:
            raise ConfigError(f"learn_steps must be >= 10 to learn a schema, got {self.learn_steps}")

    @property
    def theta_r(self) -> float:
        """Rotational threshold in radians."""
        return math.radians(self.theta_r_deg)


class EventKind(str, enum.Enum):
    BODY_CHANGE = "body-change"  # some edges of the arm stopped explaining the data
    CAMERA_MOVED = "camera-moved"  # every edge at the camera failed at once, the arm's edges did not


class EventTrigger(str, enum.Enum):
    NO_VALID_TREE = "no-valid-tree"  # the detection rule: no valid tree for d_test consecutive steps
    RECALLED = "recalled"  # an invalid edge was replaced by a remembered model before the rule fired


class ReplacementSource(str, enum.Enum):
    HISTORY = "history"  # a model that was once valid in the tree
    NEW = "new"  # a candidate instantiated for the failing pair and trained after that


@dataclass(frozen=True)
class EdgeRef:
    """A tree edge: ``parent -> child`` predicted by held model `model_id` on `actions`."""

    label: str
    parent: str
    child: str
    actions: tuple[str, ...]
    model_id: int


@dataclass(frozen=True)
class Replacement:
    replaced: str  # label of the failing edge
    source: ReplacementSource
    edge: EdgeRef  # the edge that took its place
    step: int  # the step it joined the tree
    candidates_tried: int  # new candidates instantiated for the failing edge (this one included)


@dataclass(frozen=True)
class Event:
    """A detected change of the body (or the camera). Updated snapshots are returned by `Monitor.update`."""

    index: int
    kind: EventKind
    trigger: EventTrigger
    detected_step: int
    first_invalid_step: int | None  # first step of the run without a valid tree (None: the tree never was invalid)
    mismatching: tuple[EdgeRef, ...]
    replacements: tuple[Replacement, ...] = ()
    recovered_step: int | None = None

    def to_dict(self) -> dict[str, Any]:
        doc = asdict(self)
        doc["kind"], doc["trigger"] = self.kind.value, self.trigger.value
        for r in doc["replacements"]:
            r["source"] = r["source"].value
        return doc

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> Event:
        def edge(d: Mapping[str, Any]) -> EdgeRef:
            return EdgeRef(d["label"], d["parent"], d["child"], tuple(d["actions"]), int(d["model_id"]))

        reps = tuple(Replacement(r["replaced"], ReplacementSource(r["source"]), edge(r["edge"]), int(r["step"]),
                                 int(r["candidates_tried"])) for r in doc["replacements"])
        return cls(int(doc["index"]), EventKind(doc["kind"]), EventTrigger(doc["trigger"]), int(doc["detected_step"]),
                   doc["first_invalid_step"], tuple(edge(e) for e in doc["mismatching"]), reps, doc["recovered_step"])


@dataclass(frozen=True)
class EdgeStatus:
    edge: EdgeRef
    error_t: float  # this step's error (m), NaN if a part was not seen
    error_r: float  # rad, NaN if a part was not seen
    window_t: float  # mean of the window (m), NaN if empty
    window_r: float  # rad
    n_window: int
    valid: bool


@dataclass(frozen=True)
class StepStatus:
    """What the monitor knew after one step (a row of the timeline)."""

    step: int
    learning: bool  # still buffering steps to learn the initial schema
    tree_id: int | None  # the same set of models always gets the same id; the initial tree is 0
    tree_valid: bool  # a valid tree holds after this step's update
    invalid_run: int  # consecutive steps without a valid tree
    n_models: int  # local models held (tree, history, candidates)
    n_training: int  # of which still learning
    end_effector: str | None
    end_effector_error_t: float  # m, prediction of the tree in use at the start of the step; NaN if unseen
    end_effector_error_r: float  # rad
    edges: tuple[EdgeStatus, ...]  # the tree's edges after the update, breadth-first from the camera


@dataclass(eq=False)
class _Model:
    """A held local model predicting ``Z_a->b`` (a_from_b) from the actions `actions`."""

    id: int
    a: str
    b: str
    actions: tuple[str, ...]
    origin: str  # "initial" or "new"
    created_step: int
    cols: np.ndarray  # columns of the actions in the monitor's joint order
    window: deque[tuple[int, float, float]]
    fit: gp.BatchFit | None = None  # a single model (m = 1)
    analytic: AnalyticModel | None = None
    training: bool = False
    prior_valid: bool = False
    in_history: bool = False
    interval: tuple[int, int] | None = None
    train_steps: list[int] = field(default_factory=list)
    train_x: list[np.ndarray] = field(default_factory=list)
    train_y: list[np.ndarray] = field(default_factory=list)

    @property
    def kind(self) -> ModelKind:
        return ModelKind.ANALYTIC if self.analytic is not None else ModelKind.GP

    @property
    def can_predict(self) -> bool:
        return self.analytic is not None or self.fit is not None

    def predict(self, x: np.ndarray) -> np.ndarray:
        """a_from_b ``(4, 4)`` at the full action vector ``x (J,)``."""
        inputs = x[self.cols][None, :]
        if self.analytic is not None:
            return self.analytic.predict(inputs)[0]
        assert self.fit is not None
        return gp.transform_from_vector(gp.predict_mean(self.fit, inputs)[0, 0])

    def tokens(self) -> frozenset[str]:
        return _tokens(self.a, self.b, self.actions)

    def add_sample(self, step: int, x: np.ndarray, a_from_b: np.ndarray) -> None:
        """One training sample: the step, this model's inputs from the full action vector ``x (J,)``."""
        self.train_steps.append(step)
        self.train_x.append(x[self.cols])
        self.train_y.append(gp.vector_from_transform(a_from_b))
        self.interval = (self.train_steps[0], step)

    def refit(self) -> None:
        """Fit the GP again on every training sample."""
        inputs = np.array(self.train_x).reshape(len(self.train_x), len(self.actions))
        self.fit = gp.fit_batch(inputs, np.array(self.train_y)[None])


@dataclass
class _Repair:
    """New candidates for one failing tree edge, tried one at a time."""

    failing: int  # model id of the failing edge
    a: str
    b: str
    queue: list[tuple[str, ...]]  # action subsets in the order they are tried
    position: int = 0  # next subset to instantiate
    candidate: int | None = None  # model id in training
    tried: int = 0


def _tokens(a: str, b: str, actions: Sequence[str]) -> frozenset[str]:
    return frozenset([f"part:{a}", f"part:{b}", *(f"action:{x}" for x in actions)])


def _jaccard(x: frozenset[str], y: frozenset[str]) -> float:
    return len(x & y) / len(x | y) if x | y else 1.0


def _single_fit(fit: gp.BatchFit, index: int) -> gp.BatchFit:
    """Model `index` of a batch as a batch of one, on its own rows (its weights are 0 elsewhere)."""
    rows = fit.mask[index]
    k = slice(index, index + 1)
    lml = fit.lml_grid[k] if fit.lml_grid.shape[0] == fit.n_models else np.zeros((1, 0, 0))
    return gp.BatchFit(inputs=fit.inputs[rows], mask=np.ones((1, int(rows.sum())), dtype=bool),
                       target_mean=fit.target_mean[k], weights=fit.weights[k][:, rows],
                       length_scale=fit.length_scale[k], noise_ratio=fit.noise_ratio[k], amplitude=fit.amplitude[k],
                       noise_variance=fit.noise_variance[k], log_marginal_likelihood=fit.log_marginal_likelihood[k],
                       lml_grid=lml, grid=fit.grid)


def _errors(predicted: np.ndarray, observed: np.ndarray) -> tuple[float, float]:
    """Translation (m) and geodesic rotation (rad) error of one predicted transform."""
    et = float(np.linalg.norm(predicted[:3, 3] - observed[:3, 3]))
    er = float(gp.geodesic_angle(predicted[:3, :3], observed[:3, :3]))
    return et, er


_FIT_ARRAYS = ("inputs", "mask", "target_mean", "weights", "length_scale", "noise_ratio", "amplitude",
               "noise_variance", "log_marginal_likelihood", "lml_grid")


class Monitor:
    """Time-windowed failure detection and life-long adaptation of a body schema (module docstring).

    ``schema``: the initial body schema (GP or analytic edges); without it the monitor learns one from
    its first ``params.learn_steps`` steps. ``parts``: from scratch, the body parts to learn (default:
    every part seen while learning); ``end_effector``: the part whose prediction error the status
    reports (default: the schema's, or the part with the most actions on its path to the camera).
    """

    def __init__(self, schema: BodySchema | None = None, *, params: MonitorParams | None = None,
                 parts: Sequence[str] | None = None, end_effector: str | None = None) -> None:
        self.params = params or MonitorParams()
        self.parts: tuple[str, ...] = ()
        self.joints: tuple[str, ...] = ()
        self.end_effector: str | None = end_effector
        self._wanted_parts = tuple(parts) if parts is not None else None
        self._col: dict[str, int] = {}
        self._models: dict[int, _Model] = {}
        self._tree: list[int] = []
        self._edges: list[tuple[str, str, int]] = []  # (parent, child, model id), breadth-first
        self._paths: dict[str, list[tuple[int, bool]]] = {}  # part -> (model id, forward) from the camera
        self._tree_ids: dict[frozenset[int], int] = {}
        self._repairs: dict[int, _Repair] = {}
        self._events: list[Event] = []
        self._open: int | None = None
        self._invalid_run = 0
        self._invalid_since: int | None = None
        self._valid_since: int | None = None
        self._last_step: int | None = None
        self._next_id = 0
        self._joint_lo = np.zeros(0)
        self._joint_hi = np.zeros(0)
        self._learning = schema is None
        self._learn_at = self.params.learn_steps
        self._buffer: list[tuple[int, np.ndarray, dict[str, np.ndarray]]] = []
        self.last_status: StepStatus | None = None
        if schema is not None:
            self._start_from_schema(schema)

    # -- public ------------------------------------------------------------------------------------
    @property
    def events(self) -> list[Event]:
        """Every event so far (latest snapshots)."""
        return list(self._events)

    @property
    def last_step(self) -> int | None:
        """The last step given to `update` (a restored monitor continues after it)."""
        return self._last_step

    @property
    def learning(self) -> bool:
        return self._learning

    @property
    def tree_id(self) -> int | None:
        return None if self._learning else self._tree_ids[frozenset(self._tree)]

    @property
    def n_models(self) -> int:
        return len(self._models)

    def tree_edges(self) -> list[EdgeRef]:
        """The tree in use, breadth-first from the camera."""
        return [self._edge_ref(p, c, mid) for p, c, mid in self._edges]

    def models(self) -> list[dict[str, Any]]:
        """`model_info` of every held model, oldest first."""
        return [self.model_info(mid) for mid in sorted(self._models)]

    def model_info(self, model_id: int) -> dict[str, Any]:
        """What is known about a held model: parts, actions, origin, training interval, window means."""
        m = self._models[model_id]
        et, er, n = self._window_means(m)
        return {"id": m.id, "a": m.a, "b": m.b, "actions": list(m.actions), "origin": m.origin,
                "kind": m.kind.value, "created_step": m.created_step, "interval": m.interval,
                "training": m.training, "n_train": len(m.train_steps), "in_history": m.in_history,
                "in_tree": m.id in self._tree, "window_t": et, "window_r": er, "n_window": n}

    def current_schema(self) -> BodySchema:
        """The tree in use as a `BodySchema` (for prediction, Jacobians and control)."""
        if self._learning:
            raise BodySchemaError("the monitor is still learning its initial schema "
                                  f"({len(self._buffer)} of {self._learn_at} steps seen)")
        edges = []
        for parent, child, mid in self._edges:
            m = self._models[mid]
            edges.append(SchemaEdge(parent, child, m.actions, m.kind, inverted=m.a != parent, gp_fit=m.fit,
                                    gp_index=0, analytic=m.analytic, info={"model_id": m.id}))
        ranges = {j: (float(lo), float(hi)) for j, lo, hi in zip(self.joints, self._joint_lo, self._joint_hi)
                  if math.isfinite(lo) and math.isfinite(hi)}
        return BodySchema(CAMERA, self.joints, edges, end_effector=self.end_effector, valid=self._tree_valid(),
                          joint_ranges=ranges if len(ranges) == len(self.joints) else None)

    def update(self, step: int, actions: Mapping[str, float], observations: Mapping[str, np.ndarray]) -> list[Event]:
        """Process one step: test, train, swap, detect, repair (module docstring). Returns the events
        created or changed at this step."""
        step = int(step)
        if self._last_step is not None and step <= self._last_step:
            raise BodySchemaError(f"steps must increase: got step {step} after step {self._last_step}")
        x = self._action_vector(actions)
        obs = self._observations(observations)
        self._last_step = step
        self._joint_lo = np.minimum(self._joint_lo, x)
        self._joint_hi = np.maximum(self._joint_hi, x)
        if self._learning:
            self._buffer.append((step, x, obs))
            if len(self._buffer) >= self._learn_at:
                self._learn_initial(step)
            self.last_status = self._status(step, math.nan, math.nan, {})
            return []
        changed: set[int] = set()
        # predict first: the tree in use at the start of the step
        predictions = {mid: self._models[mid].predict(x) for mid in self._tree}
        ee_t = ee_r = math.nan
        if self.end_effector is not None and self.end_effector in obs:
            cam_from_ee = np.eye(4)
            for mid, forward in self._paths[self.end_effector]:
                z = predictions[mid]
                cam_from_ee = cam_from_ee @ (z if forward else invert(z))
            ee_t, ee_r = _errors(cam_from_ee, obs[self.end_effector])
        # then test every held model out of sample, and train those still learning
        step_errors: dict[int, tuple[float, float]] = {}
        for m in list(self._models.values()):
            if m.a not in obs or m.b not in obs:
                continue
            a_from_b = invert(obs[m.a]) @ obs[m.b]
            if m.can_predict:
                z = predictions[m.id] if m.id in predictions else m.predict(x)
                step_errors[m.id] = _errors(z, a_from_b)
                m.window.append((step, *step_errors[m.id]))
            if m.training:
                self._train(m, step, x, a_from_b)
            elif self._refining(m, step_errors.get(m.id)):
                self._refine(m, step, x, a_from_b)
        for mid in self._tree:
            m = self._models[mid]
            if not m.in_history and self._window_verdict(m) is True:
                m.in_history = True
        self._recall(step, changed)
        valid = self._tree_valid()
        if not valid:
            if self._invalid_run == 0:
                self._invalid_since = step
            self._invalid_run += 1
        if self._invalid_run >= self.params.d_test and self._open is None:
            invalid = self._invalid_edges()
            self._open_event(step, EventTrigger.NO_VALID_TREE, [self._edge_ref_of(mid) for mid in invalid],
                             set(invalid), changed)
        self._repair(step, changed)
        valid = self._tree_valid()
        if valid:
            self._invalid_run, self._invalid_since = 0, None
            if self._valid_since is None:
                self._valid_since = step
        else:
            self._valid_since = None
        self._track_open_event(step, valid, changed)
        self.last_status = self._status(step, ee_t, ee_r, step_errors)
        return [self._events[i] for i in sorted(changed)]

    # -- starting ------------------------------------------------------------------------------------
    def _start_from_schema(self, schema: BodySchema) -> None:
        if schema.root != CAMERA:
            raise BodySchemaError(f"the monitor needs a schema rooted at {CAMERA}; this one is rooted at {schema.root}")
        self.parts = tuple(schema.parts)
        self._set_joints(schema.joints)
        if self.end_effector is None:
            self.end_effector = schema.end_effector
        self._learning = False
        for e in schema.edges:
            a, b = (e.child, e.parent) if e.inverted else (e.parent, e.child)
            if e.kind is ModelKind.GP:
                assert e.gp_fit is not None
                m = self._new_model(a, b, e.actions, "initial", -1, fit=_single_fit(e.gp_fit, e.gp_index))
            else:
                m = self._new_model(a, b, e.actions, "initial", -1, analytic=e.analytic)
            m.prior_valid = m.in_history = True
            self._tree.append(m.id)
        self._tree_changed()
        self._check_end_effector()

    def _set_joints(self, joints: Sequence[str]) -> None:
        self.joints = tuple(joints)
        self._col = {j: k for k, j in enumerate(self.joints)}
        self._joint_lo = np.full(len(self.joints), np.inf)
        self._joint_hi = np.full(len(self.joints), -np.inf)

    def _check_end_effector(self) -> None:
        if self.end_effector is None:
            self.end_effector = self.current_schema().end_effector
        elif self.end_effector not in self.parts:
            raise BodySchemaError(f"end effector {self.end_effector!r} is not a body part ({', '.join(self.parts)})")

    def _learn_initial(self, step: int) -> None:
        """Learn the initial schema from the buffered steps (fit every candidate, select the tree)."""
        steps = np.array([s for s, _, _ in self._buffer], dtype=np.int64)
        seen_parts = list(dict.fromkeys(p for _, _, o in self._buffer for p in o if p != CAMERA))
        order = [p for p in self._wanted_parts if p in seen_parts] if self._wanted_parts is not None else seen_parts
        parts = (CAMERA, *order)
        n = len(steps)
        poses = np.full((len(parts), n, 4, 4), np.nan)
        seen = np.zeros((len(parts), n), dtype=bool)
        for k, (_, _, o) in enumerate(self._buffer):
            for i, p in enumerate(parts):
                if p in o:
                    poses[i, k], seen[i, k] = o[p], True
        fit_params = FitParams(max_complexity=self.params.max_complexity, theta_t=self.params.theta_t,
                               theta_r_deg=self.params.theta_r_deg, theta_auto=self.params.theta_auto)
        keep = [i for i in range(len(parts)) if i == 0 or seen[i].sum() >= 2 * fit_params.min_samples]
        parts = tuple(parts[i] for i in keep)
        ds = Dataset(steps, self.joints, np.array([x for _, x, _ in self._buffer]), parts, poses[keep], seen[keep])
        cs = fit_candidates(ds, fit_params)
        try:
            tree = select_tree(candidates_from_rows(cs.rows), parts, root=CAMERA, theta_t=cs.theta_t, theta_r=cs.theta_r)
        except NoValidTreeError:
            # keep buffering (the most recent steps only) and try again a test window later
            self._learn_at = len(self._buffer) + self.params.d_test
            cap = 3 * self.params.learn_steps
            if len(self._buffer) > cap:
                self._buffer = self._buffer[-cap:]
                self._learn_at = cap + self.params.d_test
            return
        self.parts = parts
        if self.params.theta_auto:  # from now on the windows are judged against the estimated noise
            self.params = replace(self.params, theta_t=cs.theta_t, theta_r_deg=math.degrees(cs.theta_r))
        for e in tree.edges:
            row = cs.rows[e.candidate.index]
            fit, _ = cs.fits[tuple(row["actions"])]
            m = self._new_model(row["part_a"], row["part_b"], tuple(row["actions"]), "initial", step,
                                fit=_single_fit(fit, int(row["model_index"])))
            m.interval = (int(steps[0]), int(steps[-1]))
            m.prior_valid = m.in_history = True
            self._tree.append(m.id)
        self._learning = False
        self._buffer = []
        self._tree_changed()
        self._check_end_effector()

    # -- per-step machinery --------------------------------------------------------------------------
    def _action_vector(self, actions: Mapping[str, float]) -> np.ndarray:
        if not self.joints:
            self._set_joints(tuple(actions))
            if not self.joints:
                raise BodySchemaError("the actions of a step name no joints")
        missing = [j for j in self.joints if j not in actions]
        if missing:
            raise BodySchemaError(f"no value for action {missing[0]!r} (the monitor's joints: {', '.join(self.joints)})")
        x = np.array([float(actions[j]) for j in self.joints])
        if not np.all(np.isfinite(x)):
            bad = self.joints[int(np.flatnonzero(~np.isfinite(x))[0])]
            raise BodySchemaError(f"action {bad!r} is not finite ({actions[bad]!r})")
        return x

    def _observations(self, observations: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """cam_from_part of the parts seen (the camera itself always, as the identity)."""
        out = {CAMERA: np.eye(4)}
        for part, pose in observations.items():
            if part == CAMERA or (not self._learning and part not in self.parts):
                continue  # a part the schema does not know cannot be monitored
            t = np.asarray(pose, dtype=np.float64)
            if t.shape != (4, 4) or not np.all(np.isfinite(t)):
                raise BodySchemaError(f"observation of {part!r} must be a finite (4, 4) cam_from_part transform; "
                                      f"got shape {t.shape}")
            out[part] = t
        return out

    def _train(self, m: _Model, step: int, x: np.ndarray, a_from_b: np.ndarray) -> None:
        m.add_sample(step, x, a_from_b)
        if len(m.train_steps) >= 2:
            m.refit()
        if len(m.train_steps) >= self.params.d_train:
            m.training = False

    def _refining(self, m: _Model, error: tuple[float, float] | None) -> bool:
        p = self.params
        return (p.refine_to > 0 and m.origin == "new" and m.fit is not None and len(m.train_steps) < p.refine_to
                and error is not None and error[0] < p.theta_t and error[1] < p.theta_r
                and m.id in self._tree and self._window_verdict(m) is True)

    def _refine(self, m: _Model, step: int, x: np.ndarray, a_from_b: np.ndarray) -> None:
        m.add_sample(step, x, a_from_b)
        if (len(m.train_steps) - self.params.d_train) % self.params.refine_every == 0:
            m.refit()

    def _mean(self, values: list[float]) -> float:
        """Mean of a window's errors, leaving out its largest `trim` fraction (heavy-tailed perception)."""
        keep = len(values) - int(self.params.trim * len(values))
        return sum(sorted(values)[:keep]) / keep

    def _window_means(self, m: _Model) -> tuple[float, float, int]:
        n = len(m.window)
        if n == 0:
            return math.nan, math.nan, 0
        return self._mean([w[1] for w in m.window]), self._mean([w[2] for w in m.window]), n

    def _window_verdict(self, m: _Model) -> bool | None:
        """True/False from a window of at least min_test errors, None before."""
        et, er, n = self._window_means(m)
        if n < self.params.min_test:
            return None
        return et < self.params.theta_t and er < self.params.theta_r

    def _recent_verdict(self, m: _Model) -> bool:
        """Whether the mean of the latest `recall_window` errors (at least that many) is valid."""
        k = self.params.recall_window
        if len(m.window) < max(k, 1):
            return False
        recent = list(m.window)[-k:]
        return (self._mean([w[1] for w in recent]) < self.params.theta_t
                and self._mean([w[2] for w in recent]) < self.params.theta_r)

    def _valid(self, m: _Model) -> bool:
        verdict = self._window_verdict(m)
        return m.prior_valid if verdict is None else verdict

    def _tree_valid(self) -> bool:
        return all(self._valid(self._models[mid]) for mid in self._tree)

    def _invalid_edges(self) -> list[int]:
        return [mid for _, _, mid in self._edges if not self._valid(self._models[mid])]

    def _reconnects(self, failing: int, candidate: _Model) -> bool:
        """Whether `candidate` joins the two halves of the tree left without edge `failing`."""
        parent = {p: p for p in self.parts}

        def find(p: str) -> str:
            while parent[p] != p:
                parent[p] = parent[parent[p]]
                p = parent[p]
            return p

        for mid in self._tree:
            if mid != failing:
                m = self._models[mid]
                parent[find(m.a)] = find(m.b)
        return candidate.a in parent and candidate.b in parent and find(candidate.a) != find(candidate.b)

    def _recall(self, step: int, changed: set[int]) -> None:
        """Swap invalid tree edges for valid history models that reconnect the tree."""
        invalid = self._invalid_edges()
        for failing in invalid:
            f = self._models[failing]
            history = [m for m in self._models.values()
                       if m.in_history and m.id not in self._tree and self._recent_verdict(m)
                       and self._reconnects(failing, m)]
            if not history:
                continue
            best = min(history, key=lambda m: (-_jaccard(f.tokens(), m.tokens()), len(m.actions), m.id))
            old = self._edge_ref_of(failing)
            if self._open is None:
                self._open_event(step, EventTrigger.RECALLED, [old], set(invalid), changed)
            # judged from now on by the errors of the regime it was recalled for
            best.window = deque(list(best.window)[-self.params.recall_window:], maxlen=self.params.d_test)
            self._swap(failing, best)
            self._add_replacement(old, ReplacementSource.HISTORY, best.id, step, 0, changed)

    def _repair(self, step: int, changed: set[int]) -> None:
        """Instantiate, judge and swap in new candidates for the invalid tree edges."""
        p = self.params
        invalid = set(self._invalid_edges())
        for failing in list(self._repairs):
            if failing not in invalid:  # valid again, or replaced: the search is over
                self._drop_repair(failing)
        rule = self._invalid_run >= p.d_test
        for failing in [mid for _, _, mid in self._edges if mid in invalid]:
            rep = self._repairs.get(failing)
            if rep is None:
                if not (rule or p.speculate):
                    continue
                f = self._models[failing]
                rep = _Repair(failing, f.a, f.b, self._candidate_queue(f))
                self._repairs[failing] = rep
                self._next_candidate(rep, step)
                continue
            assert rep.candidate is not None
            cand = self._models[rep.candidate]
            verdict = self._window_verdict(cand)
            if verdict is True and rule:
                old = self._edge_ref_of(failing)
                del self._repairs[failing]
                cand.in_history = True
                self._swap(failing, cand)
                self._add_replacement(old, ReplacementSource.NEW, cand.id, step, rep.tried, changed)
            elif verdict is False and len(cand.window) >= p.d_test and not (cand.training and self._recent_verdict(cand)):
                # a candidate still learning whose latest errors are valid is converging: let it finish
                del self._models[cand.id]
                self._next_candidate(rep, step)

    def _candidate_queue(self, failing: _Model) -> list[tuple[str, ...]]:
        """Action subsets for the failing pair: Jaccard proximity, then complexity, then joints commanded
        next to the failing edge's."""
        excited = [j for j, lo, hi in zip(self.joints, self._joint_lo, self._joint_hi) if hi - lo > 1e-6]
        subsets = [s for c in range(min(self.params.max_complexity, len(excited)) + 1)
                   for s in itertools.combinations(excited, c)]
        ref = failing.tokens()
        own = [self._col[j] for j in failing.actions]

        def distance(s: tuple[str, ...]) -> int:
            return sum(min((abs(self._col[j] - k) for k in own), default=0) for j in s if j not in failing.actions)

        return sorted(subsets, key=lambda s: (-_jaccard(ref, _tokens(failing.a, failing.b, s)), len(s), distance(s),
                                              [self._col[j] for j in s]))

    def _next_candidate(self, rep: _Repair, step: int) -> None:
        subset = rep.queue[rep.position % len(rep.queue)]
        rep.position += 1
        rep.tried += 1
        m = self._new_model(rep.a, rep.b, subset, "new", step)
        m.training = True
        rep.candidate = m.id

    def _drop_repair(self, failing: int) -> None:
        rep = self._repairs.pop(failing)
        if rep.candidate is not None and rep.candidate not in self._tree:
            self._models.pop(rep.candidate, None)

    def _new_model(self, a: str, b: str, actions: Sequence[str], origin: str, step: int, *,
                   fit: gp.BatchFit | None = None, analytic: AnalyticModel | None = None) -> _Model:
        unknown = [j for j in actions if j not in self._col]
        if unknown:
            raise BodySchemaError(f"model {a}-{b} uses unknown action {unknown[0]!r}")
        m = _Model(self._next_id, a, b, tuple(actions), origin, step, np.array([self._col[j] for j in actions],
                                                                               dtype=np.intp),
                   deque(maxlen=self.params.d_test), fit=fit, analytic=analytic)
        self._next_id += 1
        self._models[m.id] = m
        return m

    def _swap(self, failing: int, replacement: _Model) -> None:
        self._tree = [replacement.id if mid == failing else mid for mid in self._tree]
        old = self._models[failing]
        old.training = False  # a model leaving the tree learns no data of the regime that failed it
        self._tree_changed()

    def _tree_changed(self) -> None:
        """Orient the tree breadth-first from the camera; register its id."""
        adjacent: dict[str, list[_Model]] = {}
        for mid in self._tree:
            m = self._models[mid]
            adjacent.setdefault(m.a, []).append(m)
            adjacent.setdefault(m.b, []).append(m)
        order = {p: i for i, p in enumerate(self.parts)}
        self._edges, self._paths = [], {CAMERA: []}
        frontier = [CAMERA]
        while frontier:
            nxt = []
            for parent in frontier:
                for m in sorted(adjacent.get(parent, []), key=lambda m: order[m.b if m.a == parent else m.a]):
                    child = m.b if m.a == parent else m.a
                    if child in self._paths:
                        continue
                    self._edges.append((parent, child, m.id))
                    self._paths[child] = [*self._paths[parent], (m.id, m.a == parent)]
                    nxt.append(child)
            frontier = nxt
        if len(self._paths) != len(self.parts):
            raise AssertionError(f"the tree does not span the parts: {sorted(set(self.parts) - set(self._paths))}")
        self._tree_ids.setdefault(frozenset(self._tree), len(self._tree_ids))

    # -- events ----------------------------------------------------------------------------------------
    def _edge_ref(self, parent: str, child: str, mid: int) -> EdgeRef:
        return EdgeRef(f"{parent} -> {child}", parent, child, self._models[mid].actions, mid)

    def _edge_ref_of(self, mid: int) -> EdgeRef:
        for parent, child, m in self._edges:
            if m == mid:
                return self._edge_ref(parent, child, mid)
        raise AssertionError(f"model {mid} is not in the tree")

    def _open_event(self, step: int, trigger: EventTrigger, mismatching: list[EdgeRef], failing: set[int],
                    changed: set[int]) -> None:
        """Open an event; `failing`: every invalid tree edge now (decides camera-moved vs body-change)."""
        at_camera = {mid for parent, _, mid in self._edges if parent == CAMERA}
        kind = EventKind.CAMERA_MOVED if failing and failing == at_camera else EventKind.BODY_CHANGE
        event = Event(len(self._events), kind, trigger, step, self._invalid_since, tuple(mismatching))
        self._events.append(event)
        self._open = event.index
        changed.add(event.index)

    def _add_replacement(self, old: EdgeRef, source: ReplacementSource, mid: int, step: int, tried: int,
                         changed: set[int]) -> None:
        if self._open is None:
            return
        event = self._events[self._open]
        new = self._edge_ref_of(mid)
        mismatching = event.mismatching
        if all(r.model_id != old.model_id for r in mismatching):
            mismatching = (*mismatching, old)
        self._events[self._open] = Event(event.index, event.kind, event.trigger, event.detected_step,
                                         event.first_invalid_step, mismatching,
                                         (*event.replacements, Replacement(old.label, source, new, step, tried)))
        changed.add(self._open)

    def _track_open_event(self, step: int, valid: bool, changed: set[int]) -> None:
        if self._open is None:
            return
        event = self._events[self._open]
        if not valid:
            # an edge failing while the event is open belongs to it
            known = {r.model_id for r in event.mismatching} | {r.edge.model_id for r in event.replacements}
            extra = tuple(self._edge_ref_of(mid) for mid in self._invalid_edges() if mid not in known)
            if extra:
                self._events[self._open] = Event(event.index, event.kind, event.trigger, event.detected_step,
                                                 event.first_invalid_step, (*event.mismatching, *extra),
                                                 event.replacements)
                changed.add(self._open)
            return
        assert self._valid_since is not None
        start = max(self._valid_since, event.detected_step)
        if step - start + 1 >= self.params.recovered_hold:
            self._events[self._open] = Event(event.index, event.kind, event.trigger, event.detected_step,
                                             event.first_invalid_step, event.mismatching, event.replacements, start)
            changed.add(self._open)
            self._open = None

    def _status(self, step: int, ee_t: float, ee_r: float, step_errors: Mapping[int, tuple[float, float]]
                ) -> StepStatus:
        edges = []
        for parent, child, mid in self._edges:
            m = self._models[mid]
            et, er, n = self._window_means(m)
            now = step_errors.get(mid, (math.nan, math.nan))
            edges.append(EdgeStatus(self._edge_ref(parent, child, mid), now[0], now[1], et, er, n, self._valid(m)))
        return StepStatus(step, self._learning, self.tree_id, (not self._learning) and self._tree_valid(),
                          self._invalid_run, len(self._models), sum(m.training for m in self._models.values()),
                          self.end_effector, ee_t, ee_r, tuple(edges))

    # -- files -----------------------------------------------------------------------------------------
    def save(self, directory: str | Path) -> None:
        """The whole state into `directory`: ``monitor.json`` and ``monitor.npz`` (arrays, no pickle)."""
        d = Path(directory)
        arrays: dict[str, Any] = {}
        models = []
        for m in self._models.values():
            key = f"m{m.id}"
            if m.fit is not None:
                for name in _FIT_ARRAYS:
                    arrays[f"{key}.{name}"] = np.asarray(getattr(m.fit, name))
                arrays[f"{key}.grid_length_scales"] = np.array(m.fit.grid.length_scales)
                arrays[f"{key}.grid_noise_ratios"] = np.array(m.fit.grid.noise_ratios)
            if m.analytic is not None:
                arrays[f"{key}.fixed"] = np.array(m.analytic.fixed)
                arrays[f"{key}.axes"] = np.array(m.analytic.axes).reshape(len(m.analytic.axes), 3)
            if m.train_steps:
                arrays[f"{key}.train_steps"] = np.array(m.train_steps, dtype=np.int64)
                arrays[f"{key}.train_x"] = np.array(m.train_x).reshape(len(m.train_x), len(m.actions))
                arrays[f"{key}.train_y"] = np.array(m.train_y)
            models.append({"id": m.id, "a": m.a, "b": m.b, "actions": list(m.actions), "origin": m.origin,
                           "created_step": m.created_step, "has_fit": m.fit is not None,
                           "has_analytic": m.analytic is not None, "training": m.training,
                           "prior_valid": m.prior_valid, "in_history": m.in_history,
                           "interval": None if m.interval is None else list(m.interval),
                           "window": [list(w) for w in m.window]})
        if self._buffer:
            arrays["buffer.steps"] = np.array([s for s, _, _ in self._buffer], dtype=np.int64)
            arrays["buffer.actions"] = np.array([x for _, x, _ in self._buffer])
        buffer_obs = [list(o) for _, _, o in self._buffer]
        for k, (_, _, o) in enumerate(self._buffer):
            if len(o) > 1:
                arrays[f"buffer.poses{k}"] = np.array([o[p] for p in o])
        doc = {
            "format": FORMAT, "version": FORMAT_VERSION, "params": asdict(self.params),
            "parts": list(self.parts), "joints": list(self.joints), "end_effector": self.end_effector,
            "wanted_parts": None if self._wanted_parts is None else list(self._wanted_parts),
            "learning": self._learning, "learn_at": self._learn_at, "buffer_parts": buffer_obs,
            "last_step": self._last_step, "next_id": self._next_id,
            "joint_lo": [v if math.isfinite(v) else None for v in self._joint_lo.tolist()],
            "joint_hi": [v if math.isfinite(v) else None for v in self._joint_hi.tolist()],
            "models": models, "tree": list(self._tree),
            "tree_ids": [[sorted(k), v] for k, v in self._tree_ids.items()],
            "repairs": [asdict(r) for r in self._repairs.values()],
            "events": [e.to_dict() for e in self._events], "open_event": self._open,
            "invalid_run": self._invalid_run, "invalid_since": self._invalid_since, "valid_since": self._valid_since,
        }

        def write(tmp: str) -> None:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, **arrays)

        atomic_write(d / STATE_ARRAYS, write)
        write_json(d / STATE_JSON, _json_safe(doc))

    @classmethod
    def load(cls, directory: str | Path) -> Monitor:
        """A monitor saved by `save`, ready to take the next step."""
        d = Path(directory)
        path = d / STATE_JSON
        doc = read_json(path, missing=f"{d} has no {STATE_JSON}; save a monitor there first (Monitor.save / --state)")
        if not isinstance(doc, dict) or doc.get("format") != FORMAT:
            raise InputFileError(f"{path} is not a monitor state (no format {FORMAT!r})")
        if doc.get("version") != FORMAT_VERSION:
            raise InputFileError(f"{path} has monitor state version {doc.get('version')!r}; this pipeline reads "
                                 f"version {FORMAT_VERSION}")
        try:
            with np.load(d / STATE_ARRAYS, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except FileNotFoundError:
            raise InputFileError(f"{d} has no {STATE_ARRAYS} beside {STATE_JSON}") from None
        except (OSError, ValueError):
            raise InputFileError(f"{d / STATE_ARRAYS} is not the array file of a monitor state (an .npz written "
                                 "by Monitor.save / pipeline detect --state)") from None
        try:
            return cls._from_state(doc, arrays)
        except (KeyError, TypeError, ValueError) as exc:
            raise InputFileError(f"{path} is incomplete or inconsistent ({type(exc).__name__}: {exc})") from None

    @classmethod
    def _from_state(cls, doc: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> Monitor:
        mon = cls(params=MonitorParams(**doc["params"]), parts=doc["wanted_parts"], end_effector=doc["end_effector"])
        mon.parts = tuple(doc["parts"])
        if doc["joints"]:
            mon._set_joints(doc["joints"])
            mon._joint_lo = np.array([np.inf if v is None else v for v in doc["joint_lo"]], dtype=np.float64)
            mon._joint_hi = np.array([-np.inf if v is None else v for v in doc["joint_hi"]], dtype=np.float64)
        mon._learning, mon._learn_at = bool(doc["learning"]), int(doc["learn_at"])
        mon._last_step, mon._next_id = doc["last_step"], int(doc["next_id"])
        for k, names in enumerate(doc["buffer_parts"]):
            poses = arrays.get(f"buffer.poses{k}", np.zeros((0, 4, 4)))
            obs = {p: (np.eye(4) if p == CAMERA else poses[i]) for i, p in enumerate(names)}
            mon._buffer.append((int(arrays["buffer.steps"][k]), arrays["buffer.actions"][k], obs))
        for md in doc["models"]:
            key = f"m{md['id']}"
            fit = None
            if md["has_fit"]:
                grid = gp.GPGrid(tuple(arrays[f"{key}.grid_length_scales"].tolist()),
                                 tuple(arrays[f"{key}.grid_noise_ratios"].tolist()))
                fit = gp.BatchFit(**{name: arrays[f"{key}.{name}"] for name in _FIT_ARRAYS}, grid=grid)
            analytic = None
            if md["has_analytic"]:
                analytic = AnalyticModel(tuple(arrays[f"{key}.fixed"]), tuple(arrays[f"{key}.axes"]))
            m = _Model(int(md["id"]), md["a"], md["b"], tuple(md["actions"]), md["origin"], int(md["created_step"]),
                       np.array([mon._col[j] for j in md["actions"]], dtype=np.intp),
                       deque((tuple(w) for w in md["window"]), maxlen=mon.params.d_test), fit=fit, analytic=analytic,
                       training=bool(md["training"]), prior_valid=bool(md["prior_valid"]),
                       in_history=bool(md["in_history"]),
                       interval=None if md["interval"] is None else (int(md["interval"][0]), int(md["interval"][1])))
            if f"{key}.train_steps" in arrays:
                m.train_steps = [int(s) for s in arrays[f"{key}.train_steps"]]
                m.train_x = list(arrays[f"{key}.train_x"])
                m.train_y = list(arrays[f"{key}.train_y"])
            mon._models[m.id] = m
        mon._tree = [int(i) for i in doc["tree"]]
        for ids, tree_id in doc["tree_ids"]:
            mon._tree_ids[frozenset(int(i) for i in ids)] = int(tree_id)
        if not mon._learning:
            mon._tree_changed()
        for r in doc["repairs"]:
            rep = _Repair(int(r["failing"]), r["a"], r["b"], [tuple(s) for s in r["queue"]], int(r["position"]),
                          r["candidate"], int(r["tried"]))
            mon._repairs[rep.failing] = rep
        mon._events = [Event.from_dict(e) for e in doc["events"]]
        mon._open = doc["open_event"]
        mon._invalid_run, mon._invalid_since = int(doc["invalid_run"]), doc["invalid_since"]
        mon._valid_since = doc["valid_since"]
        return mon


def dataset_steps(ds: Dataset) -> Iterator[tuple[int, dict[str, float], dict[str, np.ndarray]]]:
    """The steps of a `Dataset` as `Monitor.update` takes them: ``(step, actions by joint, cam_from_part
    of the parts seen)``, in step order (the camera is left out: the monitor adds it)."""
    for k in np.argsort(ds.steps, kind="stable"):
        actions = {j: float(v) for j, v in zip(ds.joints, ds.actions[k])}
        seen = {p: ds.poses[i, k] for i, p in enumerate(ds.parts) if p != CAMERA and ds.seen[i, k]}
        yield int(ds.steps[k]), actions, seen


def _json_safe(value: Any) -> Any:
    """Plain JSON types (numpy scalars and tuples converted)."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value
