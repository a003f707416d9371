"""The monitor: a body schema's local models watched step by step (semantics in `pipeline.monitor`)."""
from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.errors import BodySchemaError, NoiseEstimateError
from pipeline.io import contracts as C
from pipeline.learn import gp
from pipeline.learn import kinematic as kin
from pipeline.learn.candidates import (
    MEAN_NORM_PER_RMS,
    CandidateKind,
    CandidateSet,
    ChosenModel,
    FitParams,
    cross_validated_errors,
    fit_candidates,
)
from pipeline.learn.dataset import CAMERA, Dataset
from pipeline.learn.schema import AnalyticModel, BodySchema, ModelKind, SchemaEdge, candidate_fit
from pipeline.learn.structure import NoValidTreeError, Tree, candidates_from_rows, select_tree
from pipeline.monitor.events import (
    EdgeRef,
    EdgeStatus,
    Event,
    EventKind,
    EventLog,
    EventTrigger,
    Evidence,
    Replacement,
    ReplacementSource,
    StepResult,
    StepStatus,
)
from pipeline.monitor.held import HeldModel, single_model
from pipeline.monitor.params import MonitorParams
from pipeline.monitor.repair import Repair, best_recall, candidate_queue
from pipeline.monitor.sequential import SequentialJudge, make_judge, whitened, window_statistics
from pipeline.monitor.windows import WindowJudge
from pipeline.transforms import invert

#: the least per-axis noise the sequential test assumes of a relative pose learned from the data (a log
#: without noise would otherwise make every rounding error an alarm)
MIN_NOISE_M = 1e-4
MIN_NOISE_RAD = 1e-4
#: folds of the cross-validation that estimates the noise model from the initial tree (`Monitor._tree_noise`)
NOISE_FOLDS = 5


@dataclass(frozen=True)
class InitialLearning:
    """What a monitor learned its first schema from (when it started from scratch)."""

    dataset: Dataset  # the buffered steps
    candidates: CandidateSet  # every candidate fitted on them
    tree: Tree  # the tree selected among them


def _errors(predicted: np.ndarray, observed: np.ndarray) -> tuple[float, float]:
    """Translation (m) and geodesic rotation (rad) error of one predicted transform (`pose_errors` for
    one pair, in scalar arithmetic: the monitor asks it of every held model every step)."""
    (dx, dy, dz) = (predicted[:3, 3] - observed[:3, 3]).tolist()
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = (predicted[:3, :3].T @ observed[:3, :3]).tolist()
    skew = math.sqrt((r21 - r12) ** 2 + (r02 - r20) ** 2 + (r10 - r01) ** 2)
    return math.sqrt(dx * dx + dy * dy + dz * dz), math.atan2(0.5 * skew, (r00 + r11 + r22 - 1.0) / 2.0)


class Monitor:
    """Time-windowed failure detection and life-long adaptation of a body schema (`pipeline.monitor`).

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
        #: from scratch: what the first schema was learned from (None until then, or given a schema)
        self.initial_learning: InitialLearning | None = None
        self._judge: WindowJudge = make_judge(self.params, self.params.theta_t, self.params.theta_r)
        self._wanted_parts = tuple(parts) if parts is not None else None
        self._col: dict[str, int] = {}
        self._models: dict[int, HeldModel] = {}
        self._tree: list[int] = []
        self._edges: list[tuple[str, str, int]] = []  # (parent, child, model id), breadth-first
        self._paths: dict[str, list[tuple[int, bool]]] = {}  # part -> (model id, forward) from the camera
        self._tree_ids: dict[frozenset[int], int] = {}
        self._repairs: dict[int, Repair] = {}
        self._log = EventLog()
        self._invalid_run = 0
        self._invalid_since: int | None = None
        self._valid_since: int | None = None
        self._last_step: int | None = None
        self._next_id = 0
        self._joint_lo = np.zeros(0)
        self._joint_hi = np.zeros(0)
        self._learning = schema is None
        self._learn_at = self.params.learn_steps
        #: why the last attempt to learn the initial schema waited for more steps (None: it did not)
        self.learning_obstacle: str | None = None
        self._buffer: list[tuple[int, np.ndarray, dict[str, np.ndarray]]] = []
        #: the latest d_test steps (step, actions, observations): what a new candidate is seeded with
        self._recent: deque[tuple[int, np.ndarray, dict[str, np.ndarray]]] = deque(maxlen=self.params.d_test)
        #: per joint the kind of joint it is ("revolute" unless learning decided "prismatic"), and the
        #: per-axis noise (m, rad) of a relative pose, for new kinematic candidates
        self._joint_kinds: dict[str, str] = {}
        self._noise = (self._judge.theta_t / 3 * math.sqrt(2 / 3), self._judge.theta_r / 3 * math.sqrt(2 / 3))
        if schema is not None:
            self._start_from_schema(schema)

    # -- public ------------------------------------------------------------------------------------
    @property
    def events(self) -> list[Event]:
        """Every event so far (latest snapshots)."""
        return list(self._log.events)

    @property
    def last_step(self) -> int | None:
        """The last step given to `update` (a restored monitor continues after it)."""
        return self._last_step

    @property
    def learning(self) -> bool:
        return self._learning

    @property
    def thresholds(self) -> tuple[float, float]:
        """``(theta_t m, theta_r rad)`` the windows are judged by: the parameters', or from scratch with
        ``theta_auto`` the ones estimated while learning."""
        return self._judge.theta_t, self._judge.theta_r

    def test_doc(self) -> C.TestDoc:
        """The test the tree's edges are judged by, with the thresholds in force."""
        p = self.params
        doc: dict[str, Any] = {"test": p.test, "theta_t_m": self._judge.theta_t,
                               "theta_r_deg": math.degrees(self._judge.theta_r), "d_test": p.d_test}
        if isinstance(self._judge, SequentialJudge):
            var_t, var_r = self.observation_variance("", {})
            doc.update(false_alarm_steps=p.false_alarm_steps, cusum_threshold=self._judge.design.threshold, switch=p.switch,
                       noise_t_mm=math.sqrt(var_t) * 1e3, noise_r_deg=math.degrees(math.sqrt(var_r)))
        return C.TestDoc(**doc)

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
        et, er, n = self._judge.window_means(m)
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
                                    gp_index=0, analytic=m.analytic, info={"model_id": m.id}, kinematic=m.kinematic,
                                    corrected=m.corrected))
        ranges = {j: (float(lo), float(hi)) for j, lo, hi in zip(self.joints, self._joint_lo, self._joint_hi)
                  if math.isfinite(lo) and math.isfinite(hi)}
        return BodySchema(CAMERA, self.joints, edges, end_effector=self.end_effector, valid=self._tree_valid(),
                          joint_ranges=ranges if len(ranges) == len(self.joints) else None)

    def update(self, step: int, actions: Mapping[str, float], observations: Mapping[str, np.ndarray], *,
               uncertainty: Mapping[str, tuple[float, float]] | None = None) -> StepResult:
        """Process one step: test, train, swap, detect, repair (`pipeline.monitor`). Returns the events
        created or changed at this step and the status after it. `uncertainty`: per observed part its
        1-sigma 3D position (m) and orientation (rad) uncertainty where known (extract's; NaN: unknown),
        for the sequential test's noise model."""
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
            return StepResult([], self._status(step, math.nan, math.nan, {}))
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
                if isinstance(self._judge, SequentialJudge):
                    self._sequential_test(self._judge, m, step, x, step_errors[m.id], uncertainty or {})
            if m.training:
                self._train(m, step, x, a_from_b)
            elif self._refining(m, step_errors.get(m.id)):
                self._refine(m, step, x, a_from_b)
        self._recent.append((step, x, obs))
        for mid in self._tree:
            m = self._models[mid]
            if not m.in_history and self._judge.window_verdict(m) is True:
                m.in_history = True
        if isinstance(self._judge, SequentialJudge) and self.params.switch:
            self._switch(self._judge, step, step_errors, changed)
        self._recall(step, changed)
        valid = self._tree_valid()
        if not valid:
            if self._invalid_run == 0:
                self._invalid_since = step
            self._invalid_run += 1
        if self._invalid_run >= self.params.rule_steps and self._log.open is None:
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
        return StepResult([self._log.events[i] for i in sorted(changed)],
                          self._status(step, ee_t, ee_r, step_errors))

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
            learned = e.gp_fit if e.kind is ModelKind.GP else e.kinematic if e.kind is ModelKind.KINEMATIC \
                else e.corrected if e.kind is ModelKind.CORRECTED else None
            if learned is not None:
                g, k, c = single_model(learned, e.gp_index)
                m = self._new_model(a, b, e.actions, "initial", -1, fit=g, kinematic=k, corrected=c)
                if k is not None:
                    self._joint_kinds.update({j: kd.value for j, kd in zip(e.actions, k.kinds)})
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

    def _learn_later(self) -> None:
        """Keep buffering (the most recent steps only) and try again a test window later."""
        self._learn_at = len(self._buffer) + self.params.d_test
        cap = 3 * self.params.learn_steps
        if len(self._buffer) > cap:
            self._buffer = self._buffer[-cap:]
            self._learn_at = cap + self.params.d_test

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
                               theta_r_deg=self.params.theta_r_deg, theta_auto=self.params.theta_auto,
                               kinds="gp" if self.params.model_kinds == "gp" else "auto")
        keep = [i for i in range(len(parts)) if i == 0 or seen[i].sum() >= 2 * fit_params.min_samples]
        parts = tuple(parts[i] for i in keep)
        if len(parts) < 2:  # no part seen often enough yet to learn anything about it
            self._learn_later()
            return
        ds = Dataset(steps, self.joints, np.array([x for _, x, _ in self._buffer]), parts, poses[keep], seen[keep])
        try:
            cs = fit_candidates(ds, fit_params)
        except NoiseEstimateError as err:  # no part explained yet: more steps may show what moves it
            self.learning_obstacle = str(err)
            self._learn_later()
            return
        self.learning_obstacle = None
        try:
            tree = select_tree(candidates_from_rows(cs.rows), parts, root=CAMERA, theta_t=cs.theta_t, theta_r=cs.theta_r)
        except NoValidTreeError:
            self._learn_later()
            return
        self.parts = parts
        self.initial_learning = InitialLearning(ds, cs, tree)
        if self.params.theta_auto:  # from now on the windows are judged against the estimated noise
            self._judge = make_judge(self.params, cs.theta_t, cs.theta_r)
        self._joint_kinds.update(cs.joint_kinds)
        noise_t = None if cs.sigma_estimate is None else cs.sigma_estimate["translation_rms_3d_m"]
        noise_r = None if cs.sigma_estimate is None else cs.sigma_estimate["rotation_rms_3d_rad"]
        if noise_t is not None and noise_r is not None:  # one observation's 3D RMS -> a relative pose's per-axis sigma
            self._noise = (noise_t * math.sqrt(2 / 3), noise_r * math.sqrt(2 / 3))
        edge_errors = self._tree_noise(ds, fit_params, [cs.rows[e.candidate.index] for e in tree.edges])
        for e, errors in zip(tree.edges, edge_errors):
            row = cs.rows[e.candidate.index]
            g_fit, k_fit, c_fit = single_model(candidate_fit(cs, row), int(row["model_index"]))
            m = self._new_model(row["part_a"], row["part_b"], tuple(row["actions"]), "initial", step,
                                fit=g_fit, kinematic=k_fit, corrected=c_fit)
            m.interval = (int(steps[0]), int(steps[-1]))
            m.prior_valid = m.in_history = True
            m.noise_scale = self._noise_scale(m, *errors)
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

    def _train(self, m: HeldModel, step: int, x: np.ndarray, a_from_b: np.ndarray) -> None:
        m.add_sample(step, x, a_from_b)
        if len(m.train_steps) >= m.min_rows:
            m.refit()
        if len(m.train_steps) >= self.params.d_train:
            m.training = False

    def _refining(self, m: HeldModel, error: tuple[float, float] | None) -> bool:
        p = self.params
        return (p.refine_to > 0 and m.origin == "new" and (m.fit is not None or m.kinematic is not None)
                and len(m.train_steps) < p.refine_to
                and error is not None and self._judge.sample_valid(error)
                and m.id in self._tree and self._judge.window_verdict(m) is True)

    def _refine(self, m: HeldModel, step: int, x: np.ndarray, a_from_b: np.ndarray) -> None:
        m.add_sample(step, x, a_from_b)
        if (len(m.train_steps) - self.params.d_train) % self.params.refine_every == 0:
            m.refit()

    def observation_variance(self, part: str, uncertainty: Mapping[str, tuple[float, float]]) -> tuple[float, float]:
        """Per-axis variance (m^2, rad^2) of one observation of `part` for the sequential test: the
        parameters' noise if given, else extract's per-pose uncertainty but at least the noise estimated
        while learning (the camera's own frame is exact)."""
        if part == CAMERA:
            return 0.0, 0.0
        p = self.params
        if p.noise_t_mm is not None and p.noise_r_deg is not None:
            return (p.noise_t_mm * 1e-3) ** 2, math.radians(p.noise_r_deg) ** 2
        # self._noise is a relative pose's per-axis noise: two observations'
        floor_t, floor_r = max(self._noise[0], MIN_NOISE_M) ** 2 / 2, max(self._noise[1], MIN_NOISE_RAD) ** 2 / 2
        if p.noise_t_mm is not None:
            floor_t = (p.noise_t_mm * 1e-3) ** 2
        if p.noise_r_deg is not None:
            floor_r = math.radians(p.noise_r_deg) ** 2
        s_t, s_r = uncertainty.get(part, (math.nan, math.nan))
        var_t = s_t * s_t / 3 if math.isfinite(s_t) else 0.0
        var_r = s_r * s_r / 3 if math.isfinite(s_r) else 0.0
        return max(var_t, floor_t), max(var_r, floor_r)

    def _tree_noise(self, ds: Dataset, fit_params: FitParams, rows: list[Mapping[str, Any]]) -> list[tuple[float, float]]:
        """The noise of the initial tree's edges from every learning step, and the noise model from them.

        The learning fit holds out one step in five: at 100 steps about 19 samples per candidate, and a
        noise estimate off by 10-15 % (sturm4 at the paper's noise: rotation 13 % low, variance 32 %;
        its CUSUM then fired on a fault-free static edge at step 475). Each tree edge's model is
        cross-validated over every learning step (`NOISE_FOLDS` folds); the noise model (one
        observation's per-axis sigma) becomes the median over the edges of their errors as one
        observation's (a pair of two observed parts carries sqrt 2 of it, one with the camera one), and
        each edge keeps its own errors for its `_noise_scale`. An edge that cannot be cross-validated (a
        long chain) keeps its learning errors; without any, the learning estimate stays."""
        models = [ChosenModel(str(r["part_a"]), str(r["part_b"]), tuple(r["actions"]), CandidateKind(r["kind"]))
                  for r in rows]
        cv = cross_validated_errors(ds, fit_params, models, folds=NOISE_FOLDS, sigma=self._noise)
        out: list[tuple[float, float]] = []
        per_t, per_r = [], []
        for r, e in zip(rows, cv):
            if e is None:
                out.append((float(r["error_t"]), float(r["error_r"])))
                continue
            out.append((float(e.translation[0]), float(e.rotation[0])))
            pair = 1.0 if CAMERA in (r["part_a"], r["part_b"]) else math.sqrt(2)
            per_t.append(out[-1][0] / pair / MEAN_NORM_PER_RMS)
            if math.isfinite(out[-1][1]):
                per_r.append(out[-1][1] / pair / MEAN_NORM_PER_RMS)
        if per_t:
            self._noise = (float(np.median(per_t)) * math.sqrt(2 / 3),
                           float(np.median(per_r)) * math.sqrt(2 / 3) if per_r else self._noise[1])
        return out

    def _noise_scale(self, m: HeldModel, error_t: float, error_r: float) -> tuple[float, float]:
        """How much a learned model's held-out errors (means, m / rad) exceed what the noise model
        expects of them (the mean norm of a 3D Gaussian residual is sqrt(8 / pi) sigma): its variance
        factors for the sequential test, at least 1. A model that explains its pair less well than the
        noise (a joint chain fitted over full-turn joints) is then judged against its own residuals."""
        va_t, va_r = self.observation_variance(m.a, {})
        vb_t, vb_r = self.observation_variance(m.b, {})
        out = []
        for error, var in ((error_t, va_t + vb_t), (error_r, va_r + vb_r)):
            expected = math.sqrt(8 / math.pi) * math.sqrt(var)
            out.append(max(1.0, (error / expected) ** 2) if math.isfinite(error) and expected > 0 else 1.0)
        return out[0], out[1]

    def _sequential_test(self, judge: SequentialJudge, m: HeldModel, step: int, x: np.ndarray,
                         error: tuple[float, float], uncertainty: Mapping[str, tuple[float, float]]) -> None:
        """One step of the sequential test of model `m` (`pipeline.monitor.sequential`): its residuals
        whitened by the observations' noise (what a replacement is accepted on), and for a tree edge by
        that plus its own predictive variance (what its CUSUM adds up); a tree edge alarms when a
        statistic reaches the threshold."""
        va_t, va_r = self.observation_variance(m.a, uncertainty)
        vb_t, vb_r = self.observation_variance(m.b, uncertainty)
        obs_t, obs_r = (va_t + vb_t) * m.noise_scale[0], (va_r + vb_r) * m.noise_scale[1]
        m.whitened.append((whitened(error[0], obs_t), whitened(error[1], obs_r)))
        if m.id not in self._tree:
            return
        model_t, model_r = m.predictive_variance(x)
        model_t, model_r = model_t * m.noise_scale[0], model_r * m.noise_scale[1]
        d = judge.design
        m.cusum = (d.step(m.cusum[0], whitened(error[0], obs_t + model_t)),
                   d.step(m.cusum[1], whitened(error[1], obs_r + model_r)))
        # the change point a CUSUM estimates: the first step of its run above zero
        m.cusum_since = tuple(None if value <= 0.0 else step if since is None else since  # type: ignore[assignment]
                              for value, since in zip(m.cusum, m.cusum_since))
        if m.alarm_step is None and max(m.cusum) >= d.threshold:
            m.alarm_step = step
            m.change_step = min(since for value, since in zip(m.cusum, m.cusum_since)
                                if value >= d.threshold and since is not None)

    def _tree_valid(self) -> bool:
        return all(self._judge.valid(self._models[mid]) for mid in self._tree)

    def _invalid_edges(self) -> list[int]:
        return [mid for _, _, mid in self._edges if not self._judge.valid(self._models[mid])]

    def _reconnects(self, failing: int, candidate: HeldModel) -> bool:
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
            history = [m for m in self._models.values()
                       if m.in_history and m.id not in self._tree and self._judge.recent_verdict(m)
                       and self._reconnects(failing, m)]
            if not history:
                continue
            best = best_recall(self._models[failing], history)
            old = self._edge_ref_of(failing)
            if self._log.open is None:
                self._open_event(step, EventTrigger.RECALLED, [old], set(invalid), changed)
            self._take_over(failing, old, best, step, changed, keep=self.params.recall_window)

    def _switch(self, judge: SequentialJudge, step: int, step_errors: Mapping[int, tuple[float, float]],
                changed: set[int]) -> None:
        """The switch test: per remembered model and the tree edge of the same pair of parts, a CUSUM of
        the log-likelihood ratio of the model's residuals against the edge's (both whitened by their noise
        models, `pipeline.monitor.sequential`); when either reaches the test's threshold and the model's
        residual is consistent with the noise at this step, the model replaces the edge at once (a repair
        or a repeated fault: the edge has not failed its own test yet, and need not)."""
        d = judge.design
        by_pair = {frozenset((self._models[mid].a, self._models[mid].b)): mid for mid in self._tree}
        for h in list(self._models.values()):
            if not h.in_history or h.id in self._tree or h.training or not h.can_predict:
                continue
            edge_id = by_pair.get(frozenset((h.a, h.b)))
            if edge_id is None:
                continue
            if h.switch_against != edge_id:
                h.switch, h.switch_joint, h.switch_against = (0.0, 0.0), 0.0, edge_id
            edge = self._models[edge_id]
            if h.id not in step_errors or edge_id not in step_errors or edge.alarm_step is not None:
                continue  # an edge that alarmed is recalled for (`_recall`)
            (qe_t, qe_r), (qh_t, qh_r) = edge.whitened[-1], h.whitened[-1]
            llr_t = d.switch_ratio(qe_t, qh_t, edge.noise_scale[0], h.noise_scale[0])
            llr_r = d.switch_ratio(qe_r, qh_r, edge.noise_scale[1], h.noise_scale[1])
            h.switch = (d.switch_step(h.switch[0], llr_t), d.switch_step(h.switch[1], llr_r))
            if d.switch_joint:
                h.switch_joint = d.switch_step(h.switch_joint, llr_t + llr_r)
            fits = all(not math.isfinite(q) or d.consistent([q]) for q in (qh_t, qh_r))
            if max(*h.switch, h.switch_joint) < d.threshold or not fits or not self._reconnects(edge_id, h):
                continue
            old = self._edge_ref_of(edge_id)
            evidence = Evidence(old.label, step, "switch", h.switch[0], h.switch[1], d.threshold, d.threshold,
                                statistic_joint=h.switch_joint if d.switch_joint else None)
            if self._log.open is None:
                self._open_event(step, EventTrigger.RECALLED, [old], set(), changed, evidence=(evidence,))
            self._take_over(edge_id, old, h, step, changed, keep=1)
            by_pair[frozenset((h.a, h.b))] = h.id

    def _take_over(self, edge_id: int, old: EdgeRef, model: HeldModel, step: int, changed: set[int], *,
                   keep: int) -> None:
        """Remembered `model` replaces tree edge `edge_id` (`old`), judged from now on by its last `keep`
        errors: those of the regime it was recalled for."""
        model.window = deque(list(model.window)[-keep:], maxlen=self.params.d_test)
        model.cusum, model.alarm_step, model.switch, model.switch_against = (0.0, 0.0), None, (0.0, 0.0), None
        model.switch_joint = 0.0
        self._swap(edge_id, model)
        self._log.add_replacement(old, Replacement(old.label, ReplacementSource.HISTORY,
                                                   self._edge_ref_of(model.id), step, 0), changed)

    def _repair(self, step: int, changed: set[int]) -> None:
        """Instantiate, judge and swap in new candidates for the invalid tree edges."""
        p = self.params
        invalid = set(self._invalid_edges())
        for failing in list(self._repairs):
            if failing not in invalid:  # valid again, or replaced: the search is over
                self._drop_repair(failing)
        rule = self._invalid_run >= p.rule_steps
        for failing in [mid for _, _, mid in self._edges if mid in invalid]:
            rep = self._repairs.get(failing)
            if rep is None:
                if not (rule or p.speculate):
                    continue
                f = self._models[failing]
                excited = [j for j, lo, hi in zip(self.joints, self._joint_lo, self._joint_hi) if hi - lo > 1e-6]
                rep = Repair(failing, f.a, f.b, candidate_queue(f, excited, self._col, p.max_complexity))
                self._repairs[failing] = rep
                self._next_candidate(rep, step)
                continue
            assert rep.candidate is not None
            cand = self._models[rep.candidate]
            verdict = self._judge.window_verdict(cand)
            # a candidate still learning is judged, like a recalled model, on its latest errors: the
            # ones before were made from its first few samples, by a model it no longer is
            converged = cand.training and self._judge.recent_verdict(cand)
            if (verdict is True or converged) and rule:
                old = self._edge_ref_of(failing)
                del self._repairs[failing]
                cand.in_history = True
                cand.cusum, cand.alarm_step = (0.0, 0.0), None  # its test starts when it joins the tree
                if verdict is not True:
                    cand.window = deque(list(cand.window)[-p.recall_window:], maxlen=p.d_test)
                self._swap(failing, cand)
                self._log.add_replacement(old, Replacement(old.label, ReplacementSource.NEW,
                                                           self._edge_ref_of(cand.id), step, rep.tried), changed)
            elif (verdict is False and len(cand.window) >= p.d_test
                  and not (cand.training and self._judge.recent_verdict(cand))):
                # a candidate still learning whose latest errors are valid is converging: let it finish
                del self._models[cand.id]
                self._next_candidate(rep, step)

    def _next_candidate(self, rep: Repair, step: int) -> None:
        m = self._new_model(rep.a, rep.b, rep.next_subset(), "new", step)
        m.training = True
        rep.candidate = m.id
        # an edge at the camera re-fitted with its own actions: the arm is what it was, the camera moved,
        # so the failing joint model moved rigidly at the camera's end is the start
        failing = self._models.get(rep.failing)
        learned = None if failing is None else (
            failing.corrected.kinematic if failing.corrected is not None else failing.kinematic)
        if (failing is not None and learned is not None and m.learns is ModelKind.KINEMATIC
                and m.actions == failing.actions and CAMERA in (m.a, m.b) and (m.a, m.b) == (failing.a, failing.b)
                and learned.kinds == tuple(kin.JointKind(k) for k in m.joint_kinds)
                and bool(learned.usable[0]) and not learned.position_only[0]):
            m.prior, m.anchor = learned, "a" if m.a == CAMERA else "b"
        self._seed(m, rep.failing)

    def _seed(self, m: HeldModel, failing_id: int) -> None:
        """Train a new candidate on the recent steps since the change point the failing edge's sequential
        test estimated (the samples of the new regime it has already seen), once its prior is set."""
        failing = self._models.get(failing_id)
        since = None if failing is None else failing.change_step
        if since is None:
            return
        for s, x, obs in self._recent:
            if s >= since and m.a in obs and m.b in obs and m.training:
                self._train(m, s, x, invert(obs[m.a]) @ obs[m.b])

    def _drop_repair(self, failing: int) -> None:
        rep = self._repairs.pop(failing)
        if rep.candidate is not None and rep.candidate not in self._tree:
            self._models.pop(rep.candidate, None)

    def _new_model(self, a: str, b: str, actions: Sequence[str], origin: str, step: int, *,
                   fit: gp.BatchFit | None = None, analytic: AnalyticModel | None = None,
                   kinematic: kin.KinematicFit | None = None, corrected: kin.CorrectedFit | None = None) -> HeldModel:
        unknown = [j for j in actions if j not in self._col]
        if unknown:
            raise BodySchemaError(f"model {a}-{b} uses unknown action {unknown[0]!r}")
        # a new candidate learns a joint model (for subsets a chain can explain), else a GP
        learns = ModelKind.KINEMATIC if self.params.model_kinds == "auto" and len(actions) <= 2 else ModelKind.GP
        m = HeldModel(self._next_id, a, b, tuple(actions), origin, step,
                      np.array([self._col[j] for j in actions], dtype=np.intp),
                      deque(maxlen=self.params.d_test), fit=fit, analytic=analytic, kinematic=kinematic,
                      whitened=deque(maxlen=self.params.d_test),
                      corrected=corrected, learns=learns,
                      joint_kinds=tuple(self._joint_kinds.get(j, "revolute") for j in actions), noise=self._noise)
        self._next_id += 1
        self._models[m.id] = m
        return m

    def _swap(self, failing: int, replacement: HeldModel) -> None:
        self._tree = [replacement.id if mid == failing else mid for mid in self._tree]
        old = self._models[failing]
        old.training = False  # a model leaving the tree learns no data of the regime that failed it
        self._tree_changed()

    def _tree_changed(self) -> None:
        """Orient the tree breadth-first from the camera; register its id."""
        adjacent: dict[str, list[HeldModel]] = {}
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
                    changed: set[int], *, evidence: tuple[Evidence, ...] | None = None) -> None:
        """Open an event; `failing`: every invalid tree edge now (decides camera-moved vs body-change);
        `evidence`: what decided it (default: the mismatching edges' own test statistics)."""
        at_camera = {mid for parent, _, mid in self._edges if parent == CAMERA}
        kind = EventKind.CAMERA_MOVED if failing and failing == at_camera else EventKind.BODY_CHANGE
        if evidence is None:
            evidence = tuple(self._evidence(r, step) for r in mismatching)
        self._log.open_event(Event(self._log.new_index(), kind, trigger, step, self._invalid_since,
                                   tuple(mismatching), evidence=evidence), changed)

    def _evidence(self, ref: EdgeRef, step: int) -> Evidence:
        st, sr, lt, lr = window_statistics(self._judge, self._models[ref.model_id])
        return Evidence(ref.label, step, self.params.test, st, sr, lt, lr)

    def _kind_of(self, labels: set[str]) -> EventKind:
        """camera-moved when the edges failing in an event are exactly the tree's edges at the camera."""
        at_camera = {f"{CAMERA} -> {child}" for parent, child, _ in self._edges if parent == CAMERA}
        return EventKind.CAMERA_MOVED if labels == at_camera else EventKind.BODY_CHANGE

    def _track_open_event(self, step: int, valid: bool, changed: set[int]) -> None:
        event = self._log.current()
        if event is None:
            return
        if not valid:
            # an edge failing while the event is open belongs to it
            known = {r.model_id for r in event.mismatching} | {r.edge.model_id for r in event.replacements}
            extra = tuple(self._edge_ref_of(mid) for mid in self._invalid_edges() if mid not in known)
            if extra:
                mismatching = (*event.mismatching, *extra)
                fields: dict[str, Any] = {"mismatching": mismatching,
                                          "evidence": (*event.evidence, *(self._evidence(r, step) for r in extra))}
                if self.params.test == "cusum":
                    # the sequential test alarms each edge at its own step: a moved camera's edges fail a step
                    # or two apart, and the event is what they turn out to be together
                    fields["kind"] = self._kind_of({r.label for r in mismatching})
                self._log.update_open(changed, **fields)
            return
        assert self._valid_since is not None
        start = max(self._valid_since, event.detected_step)
        if step - start + 1 >= self.params.recovered_hold:
            self._log.recovered(start, changed)

    def _status(self, step: int, ee_t: float, ee_r: float, step_errors: Mapping[int, tuple[float, float]]
                ) -> StepStatus:
        edges = []
        for parent, child, mid in self._edges:
            m = self._models[mid]
            et, er, n = self._judge.window_means(m)
            now = step_errors.get(mid, (math.nan, math.nan))
            edges.append(EdgeStatus(self._edge_ref(parent, child, mid), now[0], now[1], et, er, n, self._judge.valid(m),
                                    *window_statistics(self._judge, m)))
        return StepStatus(step, self._learning, self.tree_id, (not self._learning) and self._tree_valid(),
                          self._invalid_run, len(self._models), sum(m.training for m in self._models.values()),
                          self.end_effector, ee_t, ee_r, tuple(edges))


def dataset_steps(ds: Dataset) -> Iterator[tuple[int, dict[str, float], dict[str, np.ndarray]]]:
    """The steps of a `Dataset` as `Monitor.update` takes them: ``(step, actions by joint, cam_from_part
    of the parts seen)``, in step order (the camera is left out: the monitor adds it)."""
    for k in np.argsort(ds.steps, kind="stable"):
        actions = {j: float(v) for j, v in zip(ds.joints, ds.actions[k])}
        seen = {p: ds.poses[i, k] for i, p in enumerate(ds.parts) if p != CAMERA and ds.seen[i, k]}
        yield int(ds.steps[k]), actions, seen
