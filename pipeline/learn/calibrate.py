"""Calibration from a nominal model: a robot's URDF refined against observed part poses.

The measurement model, per observation of part ``p`` (on link ``l``) at joint positions ``q``::

    cam_from_part(q) = cam_from_root · root_from_link(q; origins) · link_from_part

``root_from_link`` is the URDF chain (`pipeline.learn.robot.RobotTree.link_from_link`) with each
commanded joint's origin refined: ``origin_j = nominal_origin_j · exp(xi_j)``, ``xi_j`` a body-frame
correction of 6 parameters (translation ``rho`` m, rotation vector ``phi`` rad). That is the
*full joint origin*: it holds the joint's zero offset (the rotation about its own axis, or for a
prismatic joint the translation along it), its axis direction (the rotation about the two other
axes) and the axis position (the translation across it). Fixed joints stay nominal (their error
is absorbed by the next joint's origin, or by ``link_from_part``), and so do a joint's scale (one
radian commanded is one radian) and type. ``cam_from_root`` and each ``link_from_part`` are free
(6 parameters each) and start from a closed-form hand-eye solution (``A X = Y B``) on the nominal
chain, so no guess of the camera's or the target's pose is needed.

Some directions of the full origins cannot be seen from the data (sliding a revolute axis along
itself; the first joint's offset against ``cam_from_root``; the last one's against
``link_from_part``). A weak Gaussian prior ties each correction to the nominal value (``prior_t``
per translation axis, ``prior_r`` per rotation axis): the nominal URDF is the prior, and the
directions the data do not see stay where it says.

Residuals: per observation the translation difference (m, camera frame) over ``sigma_t`` and
``log(R_pred R_obs^T)`` (rad) over ``sigma_r``, through a robust loss (scipy.optimize.least_squares,
soft-L1 by default, or Huber) that bends at ``f_scale`` noise sigmas. The noise is given, or
estimated from the data: from the residual of a first fit at a generous scale (median residual
distance / 1.5382 per axis, the median of a chi distribution with 3 degrees of freedom), then the
fit is repeated at that scale.
"""
from __future__ import annotations

import enum
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from pipeline.errors import BodySchemaError, ConfigError
from pipeline.io import contracts as C
from pipeline.learn.dataset import Dataset
from pipeline.learn.gp import single_blas_thread
from pipeline.learn.robot import RobotTree
from pipeline.learn.schema import analytic_model_doc
from pipeline.transforms import CAMERA_FRAME, invert, pose_errors, project_to_rotation

_CHI3_MEDIAN = 1.5382


class CalibrationLoss(str, enum.Enum):
    SOFT_L1 = "soft_l1"
    HUBER = "huber"
    LINEAR = "linear"


@dataclass(frozen=True)
class CalibrationParams:
    """How `calibrate` fits. Lengths in metres, angles in radians."""

    loss: CalibrationLoss = CalibrationLoss.SOFT_L1
    f_scale: float = 2.0  # where the robust loss bends, in noise sigmas (per residual component)
    sigma_t: float | None = None  # per-axis translation noise of an observation; None: estimated
    sigma_r: float | None = None  # per-axis rotation noise; None: estimated
    prior_t: float = 0.01  # per-axis sigma of a joint origin's translation correction (the nominal's trust)
    prior_r: float = math.radians(2.0)  # per-axis sigma of its rotation correction
    max_evaluations: int = 2000  # residual evaluations per fit (the Jacobian's included)

    def __post_init__(self) -> None:
        for name in ("f_scale", "prior_t", "prior_r"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"calibration {name} must be a finite number > 0, got {v}")
        for name in ("sigma_t", "sigma_r"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ConfigError(f"calibration {name} must be a finite number > 0, got {v}")


@dataclass(frozen=True)
class PoseErrorStats:
    """Errors of predicted against observed poses: translation (m) and rotation (rad)."""

    n: int
    translation_median: float
    translation_p95: float
    rotation_median: float
    rotation_p95: float

    @classmethod
    def of(cls, dt: np.ndarray, dr: np.ndarray) -> PoseErrorStats:
        """Statistics of per-observation errors; rotations NaN (positions only) are left out."""
        if dt.size == 0:
            return cls(0, math.nan, math.nan, math.nan, math.nan)
        r = dr[np.isfinite(dr)]
        return cls(int(dt.size), float(np.median(dt)), float(np.percentile(dt, 95)),
                   float(np.median(r)) if r.size else math.nan, float(np.percentile(r, 95)) if r.size else math.nan)


@dataclass(frozen=True)
class Calibration:
    """A calibrated robot: the refined tree, the camera and the parts on their links."""

    tree: RobotTree  # the nominal tree with the refined origins of `joints`
    nominal: RobotTree
    cam_from_root: np.ndarray  # (4, 4)
    part_links: dict[str, str]  # part -> link
    link_from_part: dict[str, np.ndarray]  # part -> (4, 4)
    joints: tuple[str, ...]  # the joints whose origins were refined (the commanded joints on the parts' chains)
    held: tuple[str, ...]  # movable joints on the chains the measurements give no value for: held at 0
    corrections: dict[str, np.ndarray]  # joint -> (6,) xi: rho (m), phi (rad), in the nominal joint frame
    sigma_t: float  # the noise the fit was weighted by (given or estimated)
    sigma_r: float
    noise_estimated: bool
    n_observations: int
    n_parameters: int
    evaluations: int
    converged: bool
    fit_errors: PoseErrorStats  # on the data it was fitted to

    def predict(self, joint_names: Sequence[str], actions: np.ndarray, part: str) -> np.ndarray:
        """``(n, 4, 4)`` cam_from_part at ``actions (n, J)`` (columns named by `joint_names`)."""
        positions = {j: np.asarray(actions, dtype=np.float64)[:, k] for k, j in enumerate(joint_names)}
        link = self.part_links[part]
        f = self.tree.link_from_link(self.tree.root, link, positions, len(actions))
        return self.cam_from_root @ f @ self.link_from_part[part]


@dataclass(frozen=True)
class FoldErrors:
    """K-fold held-out errors: the nominal model (camera and parts fitted, joints nominal) against
    the calibrated one, pooled over the folds, overall and per part."""

    folds: int
    nominal: PoseErrorStats
    calibrated: PoseErrorStats
    per_part: dict[str, tuple[PoseErrorStats, PoseErrorStats]] = field(default_factory=dict)


# --- the problem ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Problem:
    tree: RobotTree
    parts: tuple[str, ...]  # observed parts (no camera)
    links: tuple[str, ...]  # each part's link
    joints: tuple[str, ...]  # refined joints
    held: tuple[str, ...]  # movable joints on the chains without measured values: at 0
    positions: dict[str, np.ndarray]  # joint -> (n,) commanded positions
    rows: tuple[np.ndarray, ...]  # per part: the rows (steps) where it is seen
    observed: tuple[np.ndarray, ...]  # per part: (k, 4, 4) cam_from_part
    cam0: np.ndarray
    x0: tuple[np.ndarray, ...]  # per part: initial link_from_part
    #: per part: seen as positions only (its rotation residuals are not used; its placement's
    #: rotation is not determined and stays at the start's identity)
    position_only: tuple[bool, ...] = ()

    @property
    def n_params(self) -> int:
        return 6 * (1 + len(self.parts) + len(self.joints))


def _exp(xi: np.ndarray) -> np.ndarray:
    """``(..., 4, 4)`` transforms of body-frame corrections ``(..., 6)``: translation, then rotation vector."""
    xi = np.asarray(xi, dtype=np.float64)
    out = np.zeros((*xi.shape[:-1], 4, 4))
    out[..., :3, :3] = Rotation.from_rotvec(xi[..., 3:6].reshape(-1, 3)).as_matrix().reshape(*xi.shape[:-1], 3, 3)
    out[..., :3, 3] = xi[..., :3]
    out[..., 3, 3] = 1.0
    return out


def _unpack(p: np.ndarray, prob: _Problem, refine_joints: bool
            ) -> tuple[np.ndarray, list[np.ndarray], dict[str, np.ndarray]]:
    """For parameter vectors ``(B, n_params)``: cam_from_root ``(B, 4, 4)``, each part's
    link_from_part ``(B, 4, 4)`` and the refined joints' origins ``(B, 4, 4)``."""
    cam = prob.cam0 @ _exp(p[:, :6])
    xs = [x0 @ _exp(p[:, 6 + 6 * k: 12 + 6 * k]) for k, x0 in enumerate(prob.x0)]
    origins = {}
    if refine_joints:
        base = 6 + 6 * len(prob.parts)
        by_name = prob.tree.by_name
        for k, j in enumerate(prob.joints):
            origins[j] = by_name[j].origin @ _exp(p[:, base + 6 * k: base + 6 * k + 6])
    return cam, xs, origins


def _predictions(p: np.ndarray, prob: _Problem, refine_joints: bool) -> list[np.ndarray]:
    """Per part: cam_from_part ``(B, k, 4, 4)`` for parameter vectors ``(B, n_params)``."""
    cam, xs, origins = _unpack(p, prob, refine_joints)
    out = []
    for link, rows, x in zip(prob.links, prob.rows, xs):
        pose = np.broadcast_to(cam[:, None], (len(p), len(rows), 4, 4))
        for j in prob.tree.chain(link):
            origin = origins[j.name][:, None] if j.name in origins else j.origin
            pose = pose @ origin
            if j.type.movable and j.name in prob.positions:
                pose = pose @ j.motion(prob.positions[j.name][rows])[None]
        out.append(pose @ x[:, None])
    return out


def _residuals(p: np.ndarray, prob: _Problem, refine_joints: bool, sigma_t: float, sigma_r: float,
               prior: np.ndarray | None) -> np.ndarray:
    """``(B, m)`` whitened residuals of parameter vectors ``(B, n)`` (``n``: the parameters solved for)."""
    full = np.zeros((len(p), prob.n_params))
    full[:, :p.shape[1]] = p
    parts = []
    for k, (pred, obs) in enumerate(zip(_predictions(full, prob, refine_joints), prob.observed)):
        rt = (pred[..., :3, 3] - obs[None, :, :3, 3]) / sigma_t
        if _position_only(prob, k):  # the rotations were not observed
            parts.append(rt.reshape(len(p), -1))
            continue
        rel = pred[..., :3, :3] @ np.swapaxes(obs[:, :3, :3], 1, 2)[None]
        rr = Rotation.from_matrix(rel.reshape(-1, 3, 3)).as_rotvec().reshape(*rel.shape[:2], 3) / sigma_r
        parts.append(np.concatenate([rt, rr], axis=2).reshape(len(p), -1))
    if refine_joints and prior is not None:
        parts.append(full[:, 6 + 6 * len(prob.parts):] / prior)
    return np.concatenate(parts, axis=1)


def _position_only(prob: _Problem, k: int) -> bool:
    return bool(prob.position_only and prob.position_only[k])


def _errors(p: np.ndarray, prob: _Problem, refine_joints: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per observation the translation (m) and rotation (rad; NaN for a part seen as positions) errors."""
    preds = _predictions(p[None], prob, refine_joints)
    dts, drs = [], []
    for k, (pred, obs) in enumerate(zip(preds, prob.observed)):
        dt, dr = pose_errors(pred[0], obs)
        dts.append(dt)
        drs.append(np.full_like(dr, np.nan) if _position_only(prob, k) else dr)
    return np.concatenate(dts), np.concatenate(drs)


# --- hand-eye initialisation ------------------------------------------------------------------
def hand_eye(observed: Sequence[np.ndarray], chains: Sequence[np.ndarray]) -> tuple[np.ndarray, list[np.ndarray]]:
    """Closed-form ``cam_from_root`` (Y) and each part's ``link_from_part`` (X_p) from
    ``observed_p[i] ≈ Y · chains_p[i] · X_p`` (``(k_p, 4, 4)`` each): with ``W_p = X_p^-1`` it is
    ``C W = Y F``, linear in the rotations (the null vector of a stacked Kronecker system, projected
    onto SO(3)), then linear in the translations. Needs rotations about two non-parallel axes."""
    n_parts = len(observed)
    rows = []
    for p, (c, f) in enumerate(zip(observed, chains)):
        for ci, fi in zip(c, f):
            block = np.zeros((9, 9 * (1 + n_parts)))
            # vec(R_C R_W) = (I kron R_C) vec(R_W); vec(R_Y R_F) = (R_F^T kron I) vec(R_Y)  (column-major vec)
            block[:, 9 * (1 + p): 9 * (2 + p)] = np.kron(np.eye(3), ci[:3, :3])
            block[:, :9] = -np.kron(fi[:3, :3].T, np.eye(3))
            rows.append(block)
    a = np.concatenate(rows)
    _, vectors = np.linalg.eigh(a.T @ a)
    v = vectors[:, 0]
    ry = v[:9].reshape(3, 3, order="F")
    scale = np.cbrt(np.linalg.det(ry))
    if not np.isfinite(scale) or abs(scale) < 1e-12:
        raise BodySchemaError("the camera-to-base pose cannot be solved from these poses (the joints do not turn "
                              "the parts about two different axes?)")
    ry = project_to_rotation(ry / scale)
    rws = [project_to_rotation(v[9 * (1 + p): 9 * (2 + p)].reshape(3, 3, order="F") / scale) for p in range(n_parts)]
    # translations: R_C t_W + t_C = R_Y t_F + t_Y
    lhs, rhs = [], []
    for p, (c, f) in enumerate(zip(observed, chains)):
        for ci, fi in zip(c, f):
            block = np.zeros((3, 3 * (1 + n_parts)))
            block[:, 3 * (1 + p): 3 * (2 + p)] = ci[:3, :3]
            block[:, :3] = -np.eye(3)
            lhs.append(block)
            rhs.append(ry @ fi[:3, 3] - ci[:3, 3])
    sol = np.linalg.lstsq(np.concatenate(lhs), np.concatenate(rhs), rcond=None)[0]
    y = np.eye(4)
    y[:3, :3], y[:3, 3] = ry, sol[:3]
    xs = []
    for p in range(n_parts):
        w = np.eye(4)
        w[:3, :3], w[:3, 3] = rws[p], sol[3 * (1 + p): 3 * (2 + p)]
        xs.append(invert(w))
    return y, xs


def camera_from_points(observed: Sequence[np.ndarray], chains: Sequence[np.ndarray], *, iterations: int = 20
                       ) -> tuple[np.ndarray, list[np.ndarray]]:
    """``cam_from_root`` (Y) and each part's point on its link (``link_from_part`` with the identity
    rotation) from positions alone: ``p_i ≈ Y · F_i · x`` (``observed (k_p, 4, 4)`` whose translations
    are the observed points, ``chains`` the nominal ``root_from_link``). Alternates the rigid
    registration (Kabsch, scipy's `Rotation.align_vectors`) of the points on the links to the
    observed ones with a linear solve of the points on their links; no rotation is used. Raises
    `BodySchemaError` when the points do not span a plane (the camera's rotation is not determined)."""
    seen = np.concatenate([c[:, :3, 3] for c in observed])
    xs = [_point_on_link(c, f) for c, f in zip(observed, chains)]
    y = np.eye(4)
    for _ in range(iterations):
        on_link = np.concatenate([f[:, :3, :3] @ x + f[:, :3, 3] for f, x in zip(chains, xs)])
        centred = on_link - on_link.mean(0)
        spread = np.linalg.svd(centred, compute_uv=False)
        if spread.size < 2 or spread[1] <= 1e-6 * max(spread[0], 1e-300) or len(on_link) < 3:
            raise BodySchemaError("the camera-to-base pose cannot be solved from these positions: the observed points "
                                  "do not span a plane (move more joints, or observe the orientation)")
        rot, _ = Rotation.align_vectors(seen - seen.mean(0), centred)
        y[:3, :3] = rot.as_matrix()
        # the translation and the points on the links, linear given the rotation
        n_parts = len(observed)
        lhs, rhs = [], []
        for p, (c, f) in enumerate(zip(observed, chains)):
            block = np.zeros((3 * len(c), 3 * (1 + n_parts)))
            block[:, :3] = np.tile(np.eye(3), (len(c), 1))
            block[:, 3 * (1 + p): 3 * (2 + p)] = (y[:3, :3] @ f[:, :3, :3]).reshape(-1, 3)
            lhs.append(block)
            rhs.append((c[:, :3, 3] - f[:, :3, 3] @ y[:3, :3].T).reshape(-1))
        sol = np.linalg.lstsq(np.concatenate(lhs), np.concatenate(rhs), rcond=None)[0]
        y[:3, 3] = sol[:3]
        moved = max(float(np.linalg.norm(sol[3 * (1 + p): 3 * (2 + p)] - xs[p])) for p in range(n_parts))
        xs = [sol[3 * (1 + p): 3 * (2 + p)] for p in range(n_parts)]
        if moved < 1e-9:
            break
    out = []
    for x in xs:
        t = np.eye(4)
        t[:3, 3] = x
        out.append(t)
    return y, out


def _point_on_link(observed: np.ndarray, chain: np.ndarray) -> np.ndarray:
    """A start for a part's point ``x`` on its link from ``p_n = Y (R_n x + t_n) + t_Y``: each
    coordinate of ``p`` is linear in ``vec(R_n)``, ``t_n`` and 1 with coefficients ``Y_ij x_k``,
    ``Y_ij`` and ``t_Y`` (one least-squares solve); ``x`` is the rank-one factor of the first
    block, scaled so that the rotation ``Y`` has unit rows."""
    n = len(chain)
    features = np.concatenate([chain[:, :3, :3].reshape(n, 9), chain[:, :3, 3], np.ones((n, 1))], axis=1)
    coef = np.linalg.lstsq(features, observed[:, :3, 3], rcond=1e-10)[0]  # (13, 3)
    g = coef[:9].T.reshape(3, 3, 3)  # g[i, j, k] = Y_ij x_k
    u, sv, vt = np.linalg.svd(g.reshape(9, 3))
    if not np.isfinite(sv).all() or sv[0] <= 1e-12:
        return np.zeros(3)
    x = vt[0] * sv[0] / math.sqrt(3.0)  # |vec Y| = sqrt 3 for a rotation
    y = u[:, 0].reshape(3, 3) * math.sqrt(3.0)
    if np.linalg.det(y) < 0:
        x = -x
    return x


def _start(observed: Sequence[np.ndarray], chains: Sequence[np.ndarray], position_only: Sequence[bool]
           ) -> tuple[np.ndarray, list[np.ndarray]]:
    """The camera and the parts' placements to start from: the hand-eye solution on the parts whose
    orientation is observed; with none, `camera_from_points`; the points of position-only parts
    on their links by a linear solve given the camera."""
    oriented = [k for k, po in enumerate(position_only) if not po]
    if not oriented:
        return camera_from_points(observed, chains)
    cam, xs_o = hand_eye([observed[k] for k in oriented], [chains[k] for k in oriented])
    xs: list[np.ndarray] = [np.eye(4)] * len(observed)
    for k, x in zip(oriented, xs_o):
        xs[k] = x
    for k, po in enumerate(position_only):
        if po:  # p = R_Y (R_F x + t_F) + t_Y: linear in x
            f, c = chains[k], observed[k]
            a = (cam[:3, :3] @ f[:, :3, :3]).reshape(-1, 3)
            b = (c[:, :3, 3] - f[:, :3, 3] @ cam[:3, :3].T - cam[:3, 3]).reshape(-1)
            x = np.eye(4)
            x[:3, 3] = np.linalg.lstsq(a, b, rcond=None)[0]
            xs[k] = x
    return cam, xs


# --- fitting ----------------------------------------------------------------------------------
def refined_joints(tree: RobotTree, part_links: Mapping[str, str], commanded: Sequence[str]
                   ) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """The commanded joints on the parts' chains (refined), and the movable joints on them that the
    measurements give no value for (held at position 0, not refined), both parents first."""
    on_chain: set[str] = set()
    held: set[str] = set()
    for link in part_links.values():
        tree.check_link(link)
        for j in tree.chain(link):
            if j.type.movable:
                (on_chain if j.name in commanded else held).add(j.name)
    if not on_chain:
        raise BodySchemaError(f"no commanded joint moves the observed parts (links {', '.join(part_links.values())}); "
                              f"the measurements' joints are {', '.join(commanded)}: name them after the URDF's")
    order = tree.movable_joints
    return tuple(j for j in order if j in on_chain), tuple(j for j in order if j in held)


def _problem(tree: RobotTree, ds: Dataset, part_links: Mapping[str, str], rows: np.ndarray | None) -> _Problem:
    parts = tuple(p for p in ds.parts[1:] if p in part_links)
    missing = [p for p in part_links if p not in ds.parts]
    if missing:
        raise BodySchemaError(f"no observations of part {missing[0]!r} (the data has: {', '.join(ds.parts[1:])})")
    if not parts:
        raise BodySchemaError("no observed part is placed on a link; pass --part LINK=PART")
    joints, held = refined_joints(tree, {p: part_links[p] for p in parts}, ds.joints)
    use = np.ones(len(ds.steps), dtype=bool) if rows is None else np.isin(np.arange(len(ds.steps)), rows)
    col = {j: k for k, j in enumerate(ds.joints)}
    positions = {j: ds.actions[:, col[j]] for j in ds.joints if j in tree.by_name}
    seen_rows, observed, chains, position_only = [], [], [], []
    for p in parts:
        i = ds.part_index(p)
        r = np.flatnonzero(ds.seen[i] & use)
        if len(r) < 3:
            raise BodySchemaError(f"part {p} is seen at {len(r)} step(s): too few to calibrate from (at least 3)")
        seen_rows.append(r)
        poses = ds.poses[i, r].copy()
        po = not bool(ds.oriented[i])
        if po:  # positions only: no rotation is used anywhere
            poses[:, :3, :3] = np.eye(3)
        observed.append(poses)
        position_only.append(po)
        chains.append(tree.link_from_link(tree.root, part_links[p], {j: v[r] for j, v in positions.items()}, len(r)))
    cam0, x0 = _start(observed, chains, position_only)
    return _Problem(tree, parts, tuple(part_links[p] for p in parts), joints, held, positions, tuple(seen_rows),
                    tuple(observed), cam0, tuple(x0), tuple(position_only))


def _solve(prob: _Problem, p0: np.ndarray, refine_joints: bool, sigma_t: float, sigma_r: float,
           params: CalibrationParams) -> tuple[np.ndarray, int, bool]:
    prior = np.tile([params.prior_t] * 3 + [params.prior_r] * 3, len(prob.joints)) if refine_joints else None
    n = len(p0) if refine_joints else 6 * (1 + len(prob.parts))
    args = (prob, refine_joints, sigma_t, sigma_r, prior)
    step = 1e-7

    def fun(x: np.ndarray) -> np.ndarray:
        return _residuals(x[None], *args)[0]

    def jac(x: np.ndarray) -> np.ndarray:
        # forward differences, every parameter in one batched evaluation
        probes = np.vstack([x[None], x[None] + step * np.eye(len(x))])
        r = _residuals(probes, *args)
        return ((r[1:] - r[0]) / step).T

    with single_blas_thread():  # small dense factorisations: threads only cost
        res = least_squares(fun, p0[:n], jac=jac, loss=params.loss.value, f_scale=params.f_scale, method="trf",
                            x_scale="jac", max_nfev=params.max_evaluations)
    out = p0.copy()
    out[:n] = res.x
    return out, int(res.nfev), bool(res.success)


def _noise_from(dt: np.ndarray, dr: np.ndarray) -> tuple[float, float]:
    """Per-axis sigmas from the median errors; rotation 1 rad where no orientation is observed (it
    weighs no residual then)."""
    dr = dr[np.isfinite(dr)]
    return (max(float(np.median(dt)) / _CHI3_MEDIAN, 1e-7),
            max(float(np.median(dr)) / _CHI3_MEDIAN, 1e-8) if dr.size else 1.0)


def _fit(prob: _Problem, params: CalibrationParams, refine_joints: bool, sigma: tuple[float, float] | None
         ) -> tuple[np.ndarray, tuple[float, float], int, bool]:
    p0 = np.zeros(prob.n_params)
    # the camera and the parts first, on the nominal chain, at a generous noise scale
    guess = sigma or (params.sigma_t or 0.01, params.sigma_r or math.radians(1.0))
    p, evals, ok = _solve(prob, p0, False, guess[0], guess[1], params)
    if refine_joints:
        p, e, ok = _solve(prob, p, True, guess[0], guess[1], params)
        evals += e
    if sigma is None and (params.sigma_t is None or params.sigma_r is None):
        est = _noise_from(*_errors(p, prob, refine_joints))
        sigma = (params.sigma_t or est[0], params.sigma_r or est[1])
        p, e, ok = _solve(prob, p, refine_joints, sigma[0], sigma[1], params)
        evals += e
    return p, sigma or guess, evals, ok


def calibrate(tree: RobotTree, ds: Dataset, part_links: Mapping[str, str], *,
              params: CalibrationParams | None = None) -> Calibration:
    """Refine `tree`'s commanded joint origins, the camera and the parts' placements against every
    observation of `ds` (cam_from_part of each part at each step). `part_links`: part -> link."""
    params = params or CalibrationParams()
    prob = _problem(tree, ds, part_links, None)
    p, sigma, evals, ok = _fit(prob, params, True, None)
    return _result(prob, p, sigma, params, evals, ok)


def _result(prob: _Problem, p: np.ndarray, sigma: tuple[float, float], params: CalibrationParams, evals: int,
            ok: bool) -> Calibration:
    cam_b, xs_b, origins_b = _unpack(p[None], prob, True)
    cam, xs, origins = cam_b[0], [x[0] for x in xs_b], {j: o[0] for j, o in origins_b.items()}
    base = 6 + 6 * len(prob.parts)
    corrections = {j: p[base + 6 * k: base + 6 * k + 6].copy() for k, j in enumerate(prob.joints)}
    dt, dr = _errors(p, prob, True)
    return Calibration(prob.tree.with_origins(origins), prob.tree, cam, dict(zip(prob.parts, prob.links)),
                       dict(zip(prob.parts, xs)), prob.joints, prob.held, corrections, sigma[0], sigma[1],
                       params.sigma_t is None or params.sigma_r is None, int(sum(len(r) for r in prob.rows)),
                       prob.n_params, evals, ok, PoseErrorStats.of(dt, dr))


def heldout_errors(tree: RobotTree, ds: Dataset, part_links: Mapping[str, str], *, folds: int = 5,
                   params: CalibrationParams | None = None,
                   noise: tuple[float, float] | None = None) -> FoldErrors:
    """K-fold held-out errors (step ``k`` in fold ``k mod folds``) of the nominal model (camera and
    parts fitted on the training steps, the joints as the URDF says) and of the calibrated one.
    `noise`: the (sigma_t, sigma_r) to weight by (e.g. the full calibration's), else estimated per fold."""
    params = params or CalibrationParams()
    if folds < 2 or folds > len(ds.steps):
        raise ConfigError(f"--folds must be between 2 and the number of steps ({len(ds.steps)}), got {folds}")
    everything = _problem(tree, ds, part_links, None)
    pooled: dict[str, list[list[np.ndarray]]] = {p: [[], [], [], []] for p in everything.parts}
    index = np.arange(len(ds.steps))
    for f in range(folds):
        test = index[index % folds == f]
        prob = _problem(tree, ds, part_links, index[index % folds != f])
        for refine, slot in ((False, 0), (True, 2)):
            p, _, _, _ = _fit(prob, params, refine, noise)
            cam_b, xs_b, origins_b = _unpack(p[None], prob, refine)
            cam, xs = cam_b[0], [x[0] for x in xs_b]
            t = prob.tree.with_origins({j: o[0] for j, o in origins_b.items()})
            for part, link, x in zip(prob.parts, prob.links, xs):
                i = ds.part_index(part)
                r = test[ds.seen[i, test]]
                if len(r) == 0:
                    continue
                pos = {j: v[r] for j, v in prob.positions.items()}
                pred = cam @ t.link_from_link(t.root, link, pos, len(r)) @ x
                obs = ds.poses[i, r].copy()
                if not ds.oriented[i]:
                    obs[:, :3, :3] = pred[:, :3, :3]
                dt, dr = pose_errors(pred, obs)
                if not ds.oriented[i]:
                    dr = np.full_like(dr, np.nan)
                pooled[part][slot].append(dt)
                pooled[part][slot + 1].append(dr)

    def stats(lists: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(lists) if lists else np.zeros(0)

    per_part = {p: (PoseErrorStats.of(stats(v[0]), stats(v[1])), PoseErrorStats.of(stats(v[2]), stats(v[3])))
                for p, v in pooled.items()}
    every = [stats([a for v in pooled.values() for a in v[k]]) for k in range(4)]
    return FoldErrors(folds, PoseErrorStats.of(every[0], every[1]), PoseErrorStats.of(every[2], every[3]), per_part)


# --- the body schema ----------------------------------------------------------------------------
def schema_document(cal: Calibration, joints: Sequence[str],
                    joint_ranges: Mapping[str, tuple[float, float]] | None = None) -> C.SchemaDoc:
    """The calibrated robot as a body schema of analytic edges (what `pipeline analytic` writes):
    each part hangs from the placed part whose link is its nearest ancestor (or the same link),
    else from the camera; an edge is the fixed chain of the joints between them."""
    tree = cal.tree
    order = sorted(cal.part_links, key=lambda p: len(tree.chain(cal.part_links[p])))
    edges = []
    placed: list[str] = []
    for part in order:
        link = cal.part_links[part]
        parent, chain, start = CAMERA_FRAME, tree.chain(link), cal.cam_from_root
        best = -1
        for other in placed:
            other_link = cal.part_links[other]
            if not tree.is_ancestor(other_link, link):
                continue
            depth = len(tree.chain(other_link))
            if depth > best:
                best, parent = depth, other
                chain, start = tree.chain(link, other_link), invert(cal.link_from_part[other])
        fixed = [start]
        axes, actions, types = [], [], []
        for j in chain:
            fixed[-1] = fixed[-1] @ j.origin
            if j.name in cal.joints:  # a held joint stays at position 0: no motion
                axes.append(j.axis)
                actions.append(j.name)
                types.append(j.type.kind)
                fixed.append(np.eye(4))
        fixed[-1] = fixed[-1] @ cal.link_from_part[part]
        model = analytic_model_doc(fixed, axes, types)
        edges.append(C.SchemaEdgeDoc(parent=parent, child=part, actions=actions, model=model))
        placed.append(part)
    structure = [f"{e.child} moves with {' and '.join(e.actions)} relative to {e.parent}" if e.actions
                 else f"{e.child} is rigidly attached to {e.parent}" for e in edges]
    return C.SchemaDoc(root=CAMERA_FRAME, joints=list(joints), valid=True, layer=None, edges=edges,
                       structure=structure, joint_ranges=dict(joint_ranges) if joint_ranges else None)
