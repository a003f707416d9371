"""A body schema as a robot tree (for a URDF): parts become links, edges become joints.

The camera frame (the schema's root) is the tree's root link; every body part is a link. An edge
``parent -> child`` over actions ``a_1 .. a_k`` becomes a chain of joints from the parent's link
to the child's through intermediate links ``<child>__<action>``: a revolute or prismatic joint
per action (named after the action, its position being the command) and a fixed joint
``<child>__fixed`` for the rest; a rigid edge is one fixed joint. The joint form comes from the
model:

- analytic edges (`pipeline analytic`, `pipeline calibrate`): their fixed chain as it is;
- kinematic edges: `pipeline.learn.kinematic.describe` (joint origins and z axes at command 0);
  a scale other than exactly 1 (a command in other units than the joint's) cannot be said in URDF:
  the edge is refitted with unit scales to its own prediction and is an approximation unless that
  refit is within `EXACT_TOLERANCE` (0.1 mm) of it; every learned edge's URDF form is checked
  against the schema's prediction at the edge's inputs;
- an edge that only a Gaussian process explains (``gp``): approximated by its best joint model,
  a kinematic chain (each joint revolute or prismatic, whichever fits best; revolute joints over
  more than two actions) fitted to the GP's
  mean at its training inputs; ``corrected`` edges: their kinematic part, the GP correction
  dropped. Both are approximations: each is reported (`Approximation`) with how far the joint
  model is from the schema's prediction there.

An edge used inverted (its model predicts child_from_parent) is the reversed chain: origins
inverted, in reverse order, axes negated. An action that drives more than one edge gets one joint
per edge; the second and later are ``<action>__<child>`` and mimic the first.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from itertools import product

import numpy as np

from pipeline.errors import BodySchemaError
from pipeline.learn import kinematic as kin
from pipeline.learn.robot import JointType, RobotJoint, RobotTree
from pipeline.learn.schema import BodySchema, ModelKind, SchemaEdge
from pipeline.transforms import invert, pose_errors

#: a joint model this far (max over the edge's inputs, m) from the schema's prediction is not exact
EXACT_TOLERANCE = 1e-4


@dataclass(frozen=True)
class Approximation:
    """An edge the URDF does not say exactly: why, and the joint model's deviation from the schema's
    prediction at the edge's training inputs (median and max, m and rad)."""

    parent: str
    child: str
    reason: str
    translation_median: float
    translation_max: float
    rotation_median: float
    rotation_max: float

    def describe(self) -> str:
        return (f"edge {self.parent} -> {self.child}: {self.reason}; the joint model is "
                f"{self.translation_median * 1e3:.2f} mm median ({self.translation_max * 1e3:.2f} mm max) / "
                f"{np.degrees(self.rotation_median):.3f} deg median from the schema's prediction")


@dataclass(frozen=True)
class _Chain:
    """``Z(q) = fixed[0] J_1(q_1) fixed[1] ... J_k(q_k) fixed[k]``, J about (revolute) or along
    (prismatic) a unit axis in the frame after ``fixed[i-1]``."""

    fixed: list[np.ndarray]
    axes: list[np.ndarray]
    kinds: list[str]
    actions: list[str]

    def inverted(self) -> _Chain:
        return _Chain([invert(f) for f in self.fixed[::-1]], [-a for a in self.axes[::-1]], self.kinds[::-1],
                      self.actions[::-1])

    def predict(self, x: np.ndarray, edge_actions: Sequence[str]) -> np.ndarray:
        col = {a: k for k, a in enumerate(edge_actions)}
        out = np.broadcast_to(self.fixed[0], (len(x), 4, 4)).copy()
        for axis, kind, action, f in zip(self.axes, self.kinds, self.actions, self.fixed[1:]):
            joint = RobotJoint("j", JointType(kind), "a", "b", np.eye(4), axis)
            out = out @ joint.motion(x[:, col[action]]) @ f
        return out


def _kinematic_chain(fit: kin.KinematicFit, index: int, actions: Sequence[str]) -> tuple[_Chain, list[float]]:
    d = kin.describe(fit, index)
    z = np.array([0.0, 0.0, 1.0])
    return (_Chain([np.asarray(f) for f in d["fixed"]], [z for _ in d["joints"]], [j["kind"] for j in d["joints"]],
                   [actions[j["action"]] for j in d["joints"]]), [float(j["scale"]) for j in d["joints"]])


def _inputs(edge: SchemaEdge, schema: BodySchema, rng: np.random.Generator) -> np.ndarray:
    """Inputs to compare an edge's joint model with its prediction: its training inputs, else
    random commands inside the schema's joint ranges."""
    if edge.kind is ModelKind.GP and edge.gp_fit is not None:
        return np.asarray(edge.gp_fit.inputs, dtype=np.float64)
    if edge.kind is ModelKind.CORRECTED and edge.corrected is not None:
        return np.asarray(edge.corrected.correction.inputs, dtype=np.float64)
    ranges = schema.joint_ranges or {}
    lo = np.array([ranges.get(a, (-np.pi, np.pi))[0] for a in edge.actions])
    hi = np.array([ranges.get(a, (-np.pi, np.pi))[1] for a in edge.actions])
    return rng.uniform(lo, hi, (200, len(edge.actions)))


def _best_joint_model(edge: SchemaEdge, x: np.ndarray) -> tuple[_Chain, list[float]]:
    """The kinematic chain that fits a GP edge's mean best (each joint revolute or prismatic; over
    more than two actions, revolute joints by `pipeline.learn.kinematic.chain`)."""
    k = len(edge.actions)
    z = edge.model_predict(x)
    if k > 2:
        return _unit_chain(edge, x, z)
    best: tuple[float, kin.KinematicFit] | None = None
    for kinds in product(("revolute", "prismatic"), repeat=k):
        fit = kin.fit_kinematic(x, z[None], kinds=kinds, sigma_t=1e-3, sigma_r=1e-2)
        if fit.usable[0] and (best is None or fit.cost[0] < best[0]):
            best = (float(fit.cost[0]), fit)
    if best is None:
        raise BodySchemaError(f"edge {edge.parent} -> {edge.child}: no joint model fits its Gaussian process")
    return _kinematic_chain(best[1], 0, edge.actions)


def _unit_chain(edge: SchemaEdge, x: np.ndarray, z: np.ndarray, kinds: Sequence[str] | None = None
                ) -> tuple[_Chain, list[float]]:
    """The chain with unit scales (what a URDF can say: a joint's position is its command) that
    fits the edge's prediction ``z (n, 4, 4)`` at ``x (n, k)`` best (`pipeline.learn.kinematic.chain`)."""
    from pipeline.learn.kinematic import chain as kinematic_chain

    k = len(edge.actions)
    fit = kinematic_chain.fit_chain(x, z[None], kinds=list(kinds or ["revolute"] * k), sigma_t=1e-4,
                                    sigma_r=1e-3, loss=kin.RobustLoss.LINEAR, orders=[list(range(k))]).fit
    if not fit.usable[0]:
        raise BodySchemaError(f"edge {edge.parent} -> {edge.child}: no joint model with unit scales fits it "
                              f"({fit.reasons[0]})")
    return _kinematic_chain(fit, 0, edge.actions)


def _edge_chain(edge: SchemaEdge, schema: BodySchema, rng: np.random.Generator
                ) -> tuple[_Chain, str | None, np.ndarray]:
    """The edge's model as a chain (as fitted, before inversion), why it is an approximation (None:
    exact), and the inputs to measure the approximation at.

    A kinematic joint's scale other than exactly 1 cannot be said in URDF (a joint's position is its
    command): such an edge is refitted with unit scales to its own prediction, and is exact only if
    that refit is (`EXACT_TOLERANCE`); it is never rounded to 1 silently."""
    reason = None
    if edge.kind is ModelKind.ANALYTIC:
        assert edge.analytic is not None
        a = edge.analytic
        kinds = list(a.joint_types) or ["revolute"] * len(a.axes)
        return _Chain(list(a.fixed), list(a.axes), kinds, list(edge.actions)), None, np.zeros((0, len(edge.actions)))
    x = _inputs(edge, schema, rng)
    if edge.kind is ModelKind.KINEMATIC:
        assert edge.kinematic is not None
        chain, scales = _kinematic_chain(edge.kinematic, edge.gp_index, edge.actions)
    elif edge.kind is ModelKind.CORRECTED:
        assert edge.corrected is not None
        chain, scales = _kinematic_chain(edge.corrected.kinematic, edge.gp_index, edge.actions)
        reason = "a kinematic model with a Gaussian-process correction: exported without the correction"
    else:
        chain, scales = _best_joint_model(edge, x)
        reason = ("only a Gaussian process explains it: approximated by its best joint model ("
                  + (" + ".join(chain.kinds) or "rigid") + ")")
    odd = [f"{a} {s:.4f}" for a, s in zip(chain.actions, scales) if s != 1.0]
    if odd and edge.kind is not ModelKind.GP:
        z = edge.model_predict(x) if edge.kind is ModelKind.KINEMATIC else _kinematic_prediction(chain, scales, x,
                                                                                                edge.actions)
        chain, _ = _unit_chain(edge, x, z, chain.kinds)
        dt, _ = pose_errors(chain.predict(x, edge.actions), z)
        if float(dt.max()) > EXACT_TOLERANCE:
            reason = (reason + "; " if reason else "") + "joint scale(s) other than 1 (" + ", ".join(odd) + \
                ") cannot be said in URDF: refitted with unit scales"
    elif odd:
        reason = (reason + "; " if reason else "") + "joint scale(s) other than 1 (" + ", ".join(odd) + \
            ") cannot be said in URDF: exported as 1"
    return chain, reason, x


def _kinematic_prediction(chain: _Chain, scales: Sequence[float], x: np.ndarray, actions: Sequence[str]) -> np.ndarray:
    """The chain's prediction with its scales (what the schema's kinematic part predicts)."""
    col = {a: i for i, a in enumerate(actions)}
    scaled = x.copy()
    for a, s in zip(chain.actions, scales):
        scaled[:, col[a]] = x[:, col[a]] * s
    return chain.predict(scaled, actions)


def robot_from_schema(schema: BodySchema, *, name: str = "bodyschema", seed: int = 0
                      ) -> tuple[RobotTree, list[Approximation]]:
    """The schema as a `RobotTree` rooted at the camera link, and the edges it approximates."""
    rng = np.random.default_rng(seed)
    links = [schema.root]
    joints: list[RobotJoint] = []
    approximations = []
    used: dict[str, int] = {}
    ranges = schema.joint_ranges or {}
    names = set(schema.parts)
    for edge in schema.edges:
        chain, reason, x = _edge_chain(edge, schema, rng)
        exported = chain.inverted() if edge.inverted else chain
        if len(x):  # every learned edge is checked against the schema's prediction at its inputs
            truth = edge.predict(x)
            dt, dr = pose_errors(exported.predict(x, edge.actions), truth)
            if reason is None and edge.kind is ModelKind.KINEMATIC and float(dt.max()) > EXACT_TOLERANCE:
                reason = f"its URDF form is more than {EXACT_TOLERANCE * 1e3:.1f} mm from the kinematic model"
            if reason is not None:
                approximations.append(Approximation(edge.parent, edge.child, reason, float(np.median(dt)),
                                                    float(dt.max()), float(np.median(dr)), float(dr.max())))
        parent = edge.parent
        origin = exported.fixed[0]
        for axis, kind, action, after in zip(exported.axes, exported.kinds, exported.actions, exported.fixed[1:]):
            link = f"{edge.child}__{action}"
            if link in names:
                raise BodySchemaError(f"link name {link} of edge {edge.parent} -> {edge.child} is also a part's name")
            names.add(link)
            links.append(link)
            count = used.get(action, 0)
            used[action] = count + 1
            jtype = JointType.PRISMATIC if kind == "prismatic" else JointType.REVOLUTE
            limits = ranges.get(action)
            if jtype is JointType.REVOLUTE and limits is None:
                jtype = JointType.CONTINUOUS
            joints.append(RobotJoint(action if count == 0 else f"{action}__{edge.child}", jtype, parent, link, origin,
                                     np.asarray(axis, dtype=np.float64), limits, mimic=None if count == 0 else action))
            parent, origin = link, after
        links.append(edge.child)
        joints.append(RobotJoint(f"{edge.child}__fixed" if exported.actions else f"{edge.parent}__to__{edge.child}",
                                 JointType.FIXED, parent, edge.child, origin))
    return RobotTree(name, tuple(links), tuple(joints)), approximations
