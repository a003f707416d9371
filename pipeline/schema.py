"""The body schema: a tree of local models that predicts every part's pose from the actions.

Prediction chains the tree's transforms from the root (the paper's Eq. 9); a model fitted as
Z_b->a where the tree needs a->b is inverted. The Jacobian of a part's pose with respect to the
actions (for control) is taken by central differences of the learned forward model.
"""
from __future__ import annotations

import enum
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from . import gp
from .errors import BodySchemaError, InputFileError
from .models import load_batch
from .transforms import invert, matrix_from_pose, pose_from_matrix

if TYPE_CHECKING:
    from .ik import IKParams, IKResult


class ModelKind(str, enum.Enum):
    GP = "gp"  # a learned local model (pipeline.gp)
    ANALYTIC = "analytic"  # a fixed transform chain (e.g. from a URDF): the engineered model


@dataclass(frozen=True)
class AnalyticModel:
    """Z(a) = fixed[0] @ J(a_1) @ fixed[1] @ ... : revolute joints about given axes."""

    fixed: tuple[np.ndarray, ...]  # len(actions) + 1 transforms
    axes: tuple[np.ndarray, ...]  # unit rotation axes, one per action

    def predict(self, x: np.ndarray) -> np.ndarray:
        """``(k, 4, 4)`` transforms at inputs ``(k, len(axes))``."""
        k = x.shape[0]
        out = np.broadcast_to(self.fixed[0], (k, 4, 4)).copy()
        for i, axis in enumerate(self.axes):
            out = out @ _rotations(axis, x[:, i]) @ self.fixed[i + 1]
        return out


def _rotations(axis: np.ndarray, angles: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    out = np.zeros((len(angles), 4, 4))
    out[:, :3, :3] = Rotation.from_rotvec(np.outer(angles, axis)).as_matrix()
    out[:, 3, 3] = 1.0
    return out


@dataclass(frozen=True)
class SchemaEdge:
    parent: str
    child: str
    actions: tuple[str, ...]
    kind: ModelKind
    inverted: bool  # the model predicts Z_child->parent; the tree uses its inverse
    gp_fit: gp.BatchFit | None = None
    gp_index: int = -1
    analytic: AnalyticModel | None = None
    info: Mapping[str, Any] | None = None  # errors, quality, provenance of the model

    def predict(self, x: np.ndarray) -> np.ndarray:
        """parent_from_child ``(k, 4, 4)`` at action inputs ``(k, len(actions))``."""
        if self.kind is ModelKind.GP:
            assert self.gp_fit is not None
            mean, _ = predict_mean(self.gp_fit, x, self.gp_index)
            z = gp.transform_from_vector(mean)
        else:
            assert self.analytic is not None
            z = self.analytic.predict(x)
        return invert(z) if self.inverted else z


def predict_mean(fit: gp.BatchFit, x: np.ndarray, index: int) -> tuple[np.ndarray, None]:
    """Mean 12-vectors ``(k, 12)`` of one model (no variance: cheap enough for control loops)."""
    mean = gp.predict_mean(fit, np.asarray(x, dtype=np.float64).reshape(len(x), fit.n_inputs), models=index)
    return mean[0], None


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
        the GP edges' latent variances along its path to the root (rotation errors' lever arms
        are not propagated; analytic edges add none)."""
        a = self._as_matrix(actions)
        total = np.zeros(len(a))
        for e in self.path(part or self.end_effector):
            if e.kind is ModelKind.GP:
                assert e.gp_fit is not None
                x = a[:, [self._col[j] for j in e.actions]]
                _, var = gp.predict(e.gp_fit, x, models=e.gp_index)
                total += var[0]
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

    def solve_ik(self, target: np.ndarray | Sequence[float], *, part: str | None = None, frame: str | None = None,
                 start: Mapping[str, float] | None = None, limits: Mapping[str, tuple[float, float]] | None = None,
                 params: IKParams | None = None) -> IKResult:
        """Actions bringing `part` to a position ``(3,)`` or pose ``(4, 4)`` target in `frame` (default:
        the root, the camera) by damped least squares on this forward model; see `pipeline.ik`."""
        from .ik import solve_ik

        return solve_ik(self, target, part=part, frame=frame, start=start, limits=limits, params=params)

    # -- files ------------------------------------------------------------------------------------
    @classmethod
    def load(cls, directory: Path) -> BodySchema:
        from .tables import read_json

        path = directory / "schema.json"
        doc = read_json(path, missing=f"{directory} has no schema.json; run `pipeline select {directory}` first")
        try:
            return cls.from_document(doc, directory)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            what = f"no key {exc}" if isinstance(exc, KeyError) else f"{type(exc).__name__}: {exc}"
            raise InputFileError(f"{path} is not a body schema ({what}); write it with `pipeline select` or "
                                 "`pipeline analytic`") from None

    @classmethod
    def from_document(cls, doc: Mapping[str, Any], directory: Path) -> BodySchema:
        batches: dict[str, tuple[gp.BatchFit, tuple[str, ...], list[tuple[str, str]]]] = {}
        edges = []
        for e in doc["edges"]:
            model = e["model"]
            kind = ModelKind(model["kind"])
            if kind is ModelKind.GP:
                file = model["file"]
                if file not in batches:
                    batches[file] = load_batch(directory / file)
                fit, actions, pairs = batches[file]
                if tuple(actions) != tuple(e["actions"]):
                    raise InputFileError(f"{directory / file} holds models of {list(actions)}, "
                                         f"schema.json expects {e['actions']}")
                edges.append(SchemaEdge(e["parent"], e["child"], tuple(e["actions"]), kind, bool(model["inverted"]),
                                        gp_fit=fit, gp_index=int(model["index"]), info=e))
            else:
                fixed = tuple(matrix_from_pose(f["t"], f["q"]) for f in model["fixed"])
                axes = tuple(np.asarray(ax, dtype=np.float64) for ax in model["axes"])
                edges.append(SchemaEdge(e["parent"], e["child"], tuple(e["actions"]), kind, bool(model["inverted"]),
                                        analytic=AnalyticModel(fixed, axes), info=e))
        ranges = doc.get("joint_ranges")
        return cls(doc["root"], tuple(doc["joints"]), edges, end_effector=doc.get("end_effector"),
                   valid=bool(doc.get("valid", True)),
                   joint_ranges=None if ranges is None else {j: (r[0], r[1]) for j, r in ranges.items()})


def analytic_model_json(fixed: list[np.ndarray], axes: list[np.ndarray]) -> dict[str, Any]:
    out = []
    for f in fixed:
        t, q = pose_from_matrix(f)
        out.append({"t": t.tolist(), "q": q.tolist()})
    return {"kind": ModelKind.ANALYTIC.value, "fixed": out, "axes": [list(map(float, a)) for a in axes],
            "inverted": False}
