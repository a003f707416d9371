"""The body schema: a tree of local models that predicts every part's pose from the actions.

Prediction chains the tree's transforms from the root (the paper's Eq. 9); a model fitted as
Z_b->a where the tree needs a->b is inverted. The Jacobian of a part's pose with respect to the
actions (for control) is taken by central differences of the learned forward model.
"""
from __future__ import annotations

import enum
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.errors import BodySchemaError
from pipeline.io import contracts as C
from pipeline.learn import gp
from pipeline.learn import kinematic as kin
from pipeline.learn.candidates import CandidateSet
from pipeline.learn.dataset import CAMERA, Dataset, joint_ranges
from pipeline.learn.structure import Tree, candidates_from_rows, select_tree
from pipeline.transforms import invert, matrix_from_pose, pose_from_matrix, transform_from_vector


class ModelKind(str, enum.Enum):
    GP = "gp"  # a Gaussian process (pipeline.learn.gp)
    KINEMATIC = "kinematic"  # a learned rigid link, joint or chain of joints (pipeline.learn.kinematic)
    CORRECTED = "corrected"  # a kinematic model with a GP on its residual
    ANALYTIC = "analytic"  # a fixed transform chain (e.g. from a URDF): the engineered model


@dataclass(frozen=True)
class AnalyticModel:
    """Z(a) = fixed[0] @ J(a_1) @ fixed[1] @ ... : joints about (revolute, rad) or along (prismatic,
    m) given unit axes."""

    fixed: tuple[np.ndarray, ...]  # len(actions) + 1 transforms
    axes: tuple[np.ndarray, ...]  # unit axes, one per action
    joint_types: tuple[str, ...] = ()  # "revolute" or "prismatic" per axis; empty: all revolute

    def predict(self, x: np.ndarray) -> np.ndarray:
        """``(k, 4, 4)`` transforms at inputs ``(k, len(axes))``."""
        k = x.shape[0]
        out = np.broadcast_to(self.fixed[0], (k, 4, 4)).copy()
        for i, axis in enumerate(self.axes):
            prismatic = bool(self.joint_types) and self.joint_types[i] == "prismatic"
            motion = _translations(axis, x[:, i]) if prismatic else _rotations(axis, x[:, i])
            out = out @ motion @ self.fixed[i + 1]
        return out


def _rotations(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rotations ``(k, 4, 4)`` by `angles` (rad) about a unit `axis` (Rodrigues' formula)."""
    u = np.asarray(axis, dtype=np.float64)
    u = u / np.linalg.norm(u)
    skew = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    c, s = np.cos(angles)[:, None, None], np.sin(angles)[:, None, None]
    out = np.zeros((len(angles), 4, 4))
    out[:, :3, :3] = c * np.eye(3) + s * skew + (1.0 - c) * np.outer(u, u)
    out[:, 3, 3] = 1.0
    return out


def _translations(axis: np.ndarray, distances: np.ndarray) -> np.ndarray:
    out = np.broadcast_to(np.eye(4), (len(distances), 4, 4)).copy()
    out[:, :3, 3] = np.outer(distances, axis)
    return out


@dataclass(frozen=True)
class SchemaEdge:
    parent: str
    child: str
    actions: tuple[str, ...]
    kind: ModelKind
    inverted: bool  # the model predicts Z_child->parent; the tree uses its inverse
    gp_fit: gp.BatchFit | None = None
    gp_index: int = -1  # the model's index in its fit (GP, kinematic or corrected)
    analytic: AnalyticModel | None = None
    info: Mapping[str, Any] | None = None  # errors, quality, provenance of the model
    kinematic: kin.KinematicFit | None = None
    corrected: kin.CorrectedFit | None = None

    def model_predict(self, x: np.ndarray) -> np.ndarray:
        """The model's own ``a_from_b`` ``(k, 4, 4)`` (as fitted, before any inversion)."""
        x = np.asarray(x, dtype=np.float64).reshape(len(x), len(self.actions))
        if self.kind is ModelKind.GP:
            assert self.gp_fit is not None
            mean, _ = predict_mean(self.gp_fit, x, self.gp_index)
            return transform_from_vector(mean)
        if self.kind is ModelKind.KINEMATIC:
            assert self.kinematic is not None
            return kin.predict(self.kinematic, x, models=self.gp_index)[0]
        if self.kind is ModelKind.CORRECTED:
            assert self.corrected is not None
            return kin.predict_corrected(self.corrected, x, models=self.gp_index)[0]
        assert self.analytic is not None
        return self.analytic.predict(x)

    def predict(self, x: np.ndarray) -> np.ndarray:
        """parent_from_child ``(k, 4, 4)`` at action inputs ``(k, len(actions))``."""
        z = self.model_predict(x)
        return invert(z) if self.inverted else z

    def translation_variance(self, x: np.ndarray) -> np.ndarray:
        """``(k,)`` predictive variance (m^2 per axis) of the child's position relative to the parent
        (an analytic edge: 0; an inverted edge: the same variance, the lever arm of rotation ignored)."""
        x = np.asarray(x, dtype=np.float64).reshape(len(x), len(self.actions))
        if self.kind is ModelKind.GP:
            assert self.gp_fit is not None
            return gp.predict(self.gp_fit, x, models=self.gp_index)[1][0]
        if self.kind is ModelKind.KINEMATIC:
            assert self.kinematic is not None
            return kin.translation_variance(self.kinematic, x, models=self.gp_index)[0]
        if self.kind is ModelKind.CORRECTED:
            assert self.corrected is not None
            base = kin.translation_variance(self.corrected.kinematic, x, models=self.gp_index)[0]
            return base + gp.predict(self.corrected.correction, x, models=self.gp_index)[1][0]
        return np.zeros(len(x))


def predict_mean(fit: gp.BatchFit, x: np.ndarray, index: int) -> tuple[np.ndarray, None]:
    """Mean 12-vectors ``(k, 12)`` of one model (no variance: cheap enough for control loops)."""
    mean = gp.predict_mean(fit, np.asarray(x, dtype=np.float64).reshape(len(x), fit.n_inputs), models=index)
    return mean[0], None


def _check_tree(root: str, edges: list[SchemaEdge]) -> None:
    """The edges must form a tree hanging from `root`: each part the child of one edge, every parent
    reached from the root (no cycle, no edge from a part outside the tree)."""
    children: dict[str, list[str]] = {}
    seen_child: set[str] = set()
    for e in edges:
        if e.child == root or e.child in seen_child:
            raise BodySchemaError(f"part {e.child!r} is the child of more than one edge (or the root): the schema's "
                                  "edges do not form a tree")
        seen_child.add(e.child)
        children.setdefault(e.parent, []).append(e.child)
    reached, frontier = {root}, [root]
    while frontier:
        frontier = [c for p in frontier for c in children.get(p, []) if c not in reached]
        reached.update(frontier)
    orphans = sorted(seen_child - reached)
    if orphans:
        parent = next(e.parent for e in edges if e.child == orphans[0])
        raise BodySchemaError(f"edge {parent} -> {orphans[0]} does not hang from the root {root!r}: the schema's edges "
                              "do not form a tree")


class BodySchema:
    """A tree of local models rooted at `root` (the camera by default)."""

    def __init__(self, root: str, joints: tuple[str, ...], edges: list[SchemaEdge], *,
                 end_effector: str | None = None, valid: bool = True,
                 joint_ranges: Mapping[str, tuple[float, float]] | None = None) -> None:
        self.root = root
        self.joints = tuple(joints)
        self.edges = list(edges)
        self.valid = valid
        self._by_child = {e.child: e for e in self.edges}
        self.parts = (root, *(e.child for e in self.edges))
        _check_tree(root, self.edges)
        for e in self.edges:
            missing = [a for a in e.actions if a not in self.joints]
            if missing:
                raise BodySchemaError(f"edge {e.parent} -> {e.child} uses unknown action {missing[0]!r}")
        self._col = {j: k for k, j in enumerate(self.joints)}
        self.end_effector = end_effector or self._default_end_effector()
        #: the range of each action the models were trained on (None: unknown); IK stays inside it
        self.joint_ranges = None if joint_ranges is None else {j: (float(lo), float(hi))
                                                                for j, (lo, hi) in joint_ranges.items()}

    def _default_end_effector(self) -> str:
        """The part with the most actions on its path to the root (ties: the last in part order)."""
        best, best_n = self.root, -1
        for part in self.parts:
            n = len(self.actions_to_root(part))
            if n >= best_n:
                best, best_n = part, n
        return best

    def path(self, part: str) -> list[SchemaEdge]:
        if part not in self.parts:
            raise BodySchemaError(f"no part {part!r} in the schema (parts: {', '.join(self.parts)})")
        out = []
        while part != self.root:
            edge = self._by_child[part]
            out.append(edge)
            part = edge.parent
        return out[::-1]

    def actions_to_root(self, part: str) -> set[str]:
        return {a for e in self.path(part) for a in e.actions}

    def actions_between(self, a: str, b: str) -> set[str]:
        pa, pb = self.path(a), self.path(b)
        shared = {id(e) for e in pa} & {id(e) for e in pb}
        return {x for e in pa + pb if id(e) not in shared for x in e.actions}

    def _as_matrix(self, actions: Mapping[str, float] | np.ndarray) -> np.ndarray:
        if isinstance(actions, Mapping):
            missing = [j for j in self.joints if j not in actions]
            if missing:
                raise BodySchemaError(f"no value for action {missing[0]!r}")
            return np.array([[float(actions[j]) for j in self.joints]])
        a = np.asarray(actions, dtype=np.float64)
        a = a[None] if a.ndim == 1 else a
        if a.ndim != 2 or a.shape[1] != len(self.joints):
            raise BodySchemaError(f"actions must have {len(self.joints)} columns ({', '.join(self.joints)}), "
                                  f"got shape {a.shape}")
        return a

    def predict(self, actions: Mapping[str, float] | np.ndarray, parts: list[str] | None = None
                ) -> dict[str, np.ndarray]:
        """root_from_part for each part: ``(4, 4)`` for one action vector, ``(k, 4, 4)`` for ``(k, J)``."""
        a = self._as_matrix(actions)
        single = isinstance(actions, Mapping) or np.asarray(actions).ndim == 1
        wanted = set(self.parts if parts is None else parts)
        needed = {e.child for p in wanted for e in self.path(p)}
        poses = {self.root: np.broadcast_to(np.eye(4), (len(a), 4, 4))}
        for e in self.edges:  # breadth-first: the parent is always known first
            if e.child not in needed:
                continue
            x = a[:, [self._col[j] for j in e.actions]]
            poses[e.child] = poses[e.parent] @ e.predict(x)
        out = {p: poses[p] for p in wanted}
        return {p: m[0] for p, m in out.items()} if single else out

    def translation_variance(self, actions: Mapping[str, float] | np.ndarray, part: str | None = None) -> np.ndarray:
        """Predictive variance (m^2, per translation axis) of a part's position, ``(k,)``: the sum of
        the edges' variances along its path to the root (a GP's latent variance, a joint model's
        from its parameter covariance; rotation errors' lever arms are not propagated; analytic
        edges add none)."""
        a = self._as_matrix(actions)
        total = np.zeros(len(a))
        for e in self.path(part or self.end_effector):
            total += e.translation_variance(a[:, [self._col[j] for j in e.actions]])
        return total

    def jacobian(self, actions: Mapping[str, float] | np.ndarray, part: str | None = None,
                 step: float = 1e-4) -> np.ndarray:
        """``(6, J)`` derivative of the part's pose (translation in m, then rotation vector in rad,
        both in the root frame) with respect to each action, by central differences."""
        from scipy.spatial.transform import Rotation

        part = part or self.end_effector
        a0 = self._as_matrix(actions)[0]
        probes = np.repeat(a0[None], 2 * len(self.joints), axis=0)
        for j in range(len(self.joints)):
            probes[2 * j, j] += step
            probes[2 * j + 1, j] -= step
        poses = self.predict(probes, [part])[part]
        jac = np.zeros((6, len(self.joints)))
        for j in range(len(self.joints)):
            plus, minus = poses[2 * j], poses[2 * j + 1]
            jac[:3, j] = (plus[:3, 3] - minus[:3, 3]) / (2 * step)
            jac[3:, j] = Rotation.from_matrix(plus[:3, :3] @ minus[:3, :3].T).as_rotvec() / (2 * step)
        return jac

    # -- documents ----------------------------------------------------------------------------------
    @classmethod
    def from_document(cls, doc: C.SchemaDoc | Mapping[str, Any],
                      models: Mapping[str, tuple[LearnedModels, tuple[str, ...]]] | None = None) -> BodySchema:
        """A schema from its document (``schema.json``); `models`: the fitted models its edges name, by
        file, with their actions (`pipeline.io.schemas.load_schema` reads them)."""
        if not isinstance(doc, C.SchemaDoc):
            doc = C.SchemaDoc.model_validate(dict(doc))
        edges = []
        for e in doc.edges:
            model = e.model
            info = e.model_dump(exclude={"model"})
            if isinstance(model, C.ModelRef):
                if models is None or model.file not in models:
                    raise BodySchemaError(f"edge {e.parent} -> {e.child}: no model file {model.file!r} given")
                fit, actions = models[model.file]
                if tuple(actions) != tuple(e.actions):
                    raise BodySchemaError(f"{model.file} holds models of {list(actions)}, the schema expects "
                                          f"{e.actions}")
                if model.index >= fit.n_models:
                    raise BodySchemaError(f"edge {e.parent} -> {e.child}: model {model.index} of {model.file}, which "
                                          f"holds {fit.n_models}")
                edges.append(learned_edge(e.parent, e.child, tuple(e.actions), fit, model.index, model.inverted,
                                          info, expected=ModelKind(model.kind)))
            else:
                fixed = tuple(matrix_from_pose(f.t, f.q) for f in model.fixed)
                axes = tuple(_unit(ax, f"edge {e.parent} -> {e.child}") for ax in model.axes)
                edges.append(SchemaEdge(e.parent, e.child, tuple(e.actions), ModelKind.ANALYTIC, model.inverted,
                                        analytic=AnalyticModel(fixed, axes, tuple(model.joint_types or ())),
                                        info=info))
        ranges = doc.joint_ranges
        return cls(doc.root, tuple(doc.joints), edges, end_effector=doc.end_effector, valid=doc.valid,
                   joint_ranges=None if ranges is None else dict(ranges))


LearnedModels = gp.BatchFit | kin.KinematicFit | kin.CorrectedFit
"""The fits of one action subset's learned local models (one file of a model directory)."""


def kind_of(fit: LearnedModels) -> ModelKind:
    if isinstance(fit, gp.BatchFit):
        return ModelKind.GP
    if isinstance(fit, kin.KinematicFit):
        return ModelKind.KINEMATIC
    return ModelKind.CORRECTED


def learned_edge(parent: str, child: str, actions: tuple[str, ...], fit: LearnedModels, index: int, inverted: bool,
                 info: Mapping[str, Any] | None = None, *, expected: ModelKind | None = None) -> SchemaEdge:
    """A tree edge on model `index` of a learned fit of any kind."""
    kind = kind_of(fit)
    if expected is not None and kind is not expected:
        raise BodySchemaError(f"edge {parent} -> {child}: its model file holds {kind.value} models, the schema says "
                              f"{expected.value}")
    return SchemaEdge(parent, child, actions, kind, inverted, info=info, gp_index=index,
                      gp_fit=fit if isinstance(fit, gp.BatchFit) else None,
                      kinematic=fit if isinstance(fit, kin.KinematicFit) else None,
                      corrected=fit if isinstance(fit, kin.CorrectedFit) else None)


def _unit(axis: Sequence[float], where: str) -> np.ndarray:
    a = np.asarray(axis, dtype=np.float64)
    n = float(np.linalg.norm(a))
    if not (np.isfinite(n) and n > 1e-9):
        raise BodySchemaError(f"{where}: joint axis {list(axis)} is zero or not finite")
    return a / n


def analytic_model_doc(fixed: Sequence[np.ndarray], axes: Sequence[np.ndarray],
                       joint_types: Sequence[str] | None = None) -> C.AnalyticModelDoc:
    out = []
    for f in fixed:
        t, q = pose_from_matrix(f)
        out.append(C.PoseDoc(t=tuple(t.tolist()), q=tuple(q.tolist())))
    types = None if joint_types is None or all(j == "revolute" for j in joint_types) else list(joint_types)
    return C.AnalyticModelDoc(fixed=out, axes=[(float(a[0]), float(a[1]), float(a[2])) for a in axes],
                              joint_types=types, inverted=False)  # type: ignore[arg-type]


def describe_tree(tree: Tree) -> list[str]:
    """The tree in words, one line per edge."""
    out = []
    for e in tree.edges:
        child = f"{e.child} (its position)" if e.candidate.translation_only else e.child
        if e.candidate.actions:
            out.append(f"{child} moves with {' and '.join(e.candidate.actions)} relative to {e.parent}")
        else:
            out.append(f"{child} is rigidly attached to {e.parent}")
    return out


def schema_from_tree(tree: Tree, cs: CandidateSet, joints: Sequence[str], *,
                     joint_ranges: Mapping[str, tuple[float, float]] | None = None,
                     end_effector: str | None = None) -> BodySchema:
    """The body schema of a tree chosen among freshly fitted candidates (in memory)."""
    edges = []
    for e in tree.edges:
        row = cs.rows[e.candidate.index]
        info = {k: row[k] for k in ("error_t", "error_r", "error_eq6", "log_q", "complexity", "n_train", "n_test")}
        edges.append(learned_edge(e.parent, e.child, tuple(row["actions"]), candidate_fit(cs, row),
                                  int(row["model_index"]), e.inverted, info))
    return BodySchema(tree.root, tuple(joints), edges, end_effector=end_effector, joint_ranges=joint_ranges)


def candidate_fit(cs: CandidateSet, row: Mapping[str, Any]) -> LearnedModels:
    """The fit (all pairs of the row's action subset) holding a candidate row's chosen model."""
    subset = tuple(row["actions"])
    kind = row.get("kind", "gp")
    if kind == "kinematic":
        return cs.kinematic[subset]
    if kind == "corrected":
        return cs.corrected[subset]
    return cs.fits[subset][0]


def schema_from_candidates(cs: CandidateSet, ds: Dataset, *, end_effector: str | None = None) -> BodySchema:
    """The body schema of freshly fitted candidates (structure search, then the tree's models), in
    memory. Raises `NoValidTreeError`."""
    tree = select_tree(candidates_from_rows(cs.rows), list(ds.parts), root=CAMERA, theta_t=cs.theta_t,
                       theta_r=cs.theta_r)
    return schema_from_tree(tree, cs, ds.joints, joint_ranges=joint_ranges(ds), end_effector=end_effector)


@dataclass(frozen=True)
class SchemaRefinement:
    """What `refine_schema` did: the refined schema and the errors before and after, per part."""

    schema: BodySchema
    report: Any  # pipeline.learn.refine.RefineReport
    parts: tuple[str, ...]
    refined_edges: tuple[str, ...]  # children of the edges that were refined


def refine_schema(schema: BodySchema, ds: Dataset, rows: np.ndarray, *, sigma_t: float, sigma_r: float,
                  robust: bool = True) -> SchemaRefinement:
    """Refine every kinematic edge of `schema` jointly against every observation of every part on the
    steps `rows` of `ds` (each observed pose predicted from the camera along the tree; robust loss,
    observations weighted by their uncertainty). `sigma_t` (m) and `sigma_r` (rad): one observation's
    per-axis noise. GP, corrected and analytic edges stay as they are (their predictions enter as
    fixed transforms). An edge is then learned from the absolute observations of its child, not
    from the difference of two noisy poses."""
    from pipeline.learn import refine as R

    index = {p: i for i, p in enumerate(ds.parts)}
    missing = [p for p in schema.parts if p not in index]
    if missing:
        raise BodySchemaError(f"cannot refine: body part {missing[0]} of the schema is not in the data")
    col = {j: k for k, j in enumerate(ds.joints)}
    tree_edges = []
    for e in schema.edges:
        cols = tuple(col[j] for j in e.actions)
        model: R.ParametricEdge | R.FixedEdge
        if e.kind is ModelKind.KINEMATIC and e.kinematic is not None:
            model = R.ParametricEdge(kin.select(e.kinematic, e.gp_index), 0, e.inverted)
        else:
            model = R.FixedEdge(e.predict)
        tree_edges.append(R.TreeEdge(index[e.parent], index[e.child], cols, model))
    weights = None
    if robust and ds.sigma is not None:
        var = ds.sigma[:, rows, 0] ** 2
        finite = np.isfinite(var) & (var > 0)
        if finite.any():
            ref = float(np.median(var[finite]))
            weights = np.clip(np.where(finite, ref / np.where(finite, var, ref), 1.0), 0.05, 20.0)
    result = R.refine_tree(tree_edges, ds.actions[rows], ds.poses[:, rows], seen=ds.seen[:, rows],
                           sigma_t=sigma_t, sigma_r=sigma_r, weights=weights,
                           loss=kin.RobustLoss.SOFT_L1 if robust else kin.RobustLoss.LINEAR)
    edges = []
    refined = []
    for e, t in zip(schema.edges, result.edges):
        if isinstance(t.model, R.ParametricEdge) and e.kind is ModelKind.KINEMATIC:
            edges.append(SchemaEdge(e.parent, e.child, e.actions, ModelKind.KINEMATIC, t.model.inverted,
                                    gp_index=0, info=e.info, kinematic=t.model.fit))
            refined.append(e.child)
        else:
            edges.append(e)
    out = BodySchema(schema.root, schema.joints, edges, end_effector=schema.end_effector, valid=schema.valid,
                     joint_ranges=schema.joint_ranges)
    return SchemaRefinement(out, result.report, tuple(ds.parts), tuple(refined))
