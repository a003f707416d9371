"""Parametric kinematic local models: rigid links, revolute and prismatic joints and chains of them.

A local model predicts the relative transform ``a_from_b`` of two body parts from the commands of
an action subset of ``k`` actions (``k = 0``: the rigid model). It is a product of exponentials
(POE) written in frame ``a`` at a reference command ``r`` (the training mean of each action)::

    a_from_b(q) = T_1(s_1 (q_c1 - r_c1)) T_2(s_2 (q_c2 - r_c2)) ... T_k(...) · home
    T_i(alpha)  = F_i · J(alpha) · F_i^-1

``F_i`` is the frame of the ``i``-th joint of the chain (counted from ``a``) at the reference
command, in frame ``a``: its z axis is the joint axis, its origin (revolute) a point on the axis.
``J(alpha)`` is a rotation about z by ``alpha`` radians (revolute) or a translation along z by
``alpha`` metres (prismatic); ``s_i`` is the joint's scale (radians or metres per unit of command,
so a gear ratio or a command in other units is learned, not assumed) and ``c_i`` the action column
that drives the ``i``-th joint (`KinematicFit.order`). ``home`` is ``a_from_b`` at the reference.
This is the form ``A J_1(s_1 q_1) B_1 J_2(s_2 q_2) B_2 ...`` with the fixed offsets absorbed:
`describe` gives that form back (``A = F_1'``, ``B_i = F_i'^-1 F_i+1'``, ``B_k = F_k'^-1 home``).

Parameters and redundancies. The fitted state is kept as transforms (``home``, ``F_i``) and
scales; the optimiser and the covariance work in a minimal tangent space, ``6 + 5`` per revolute
and ``6 + 3`` per prismatic joint:

- ``home``: a body-frame perturbation ``home <- home · exp(rho, phi)``, 6 slots (rho metres, phi rad);
- each joint: ``F_i <- F_i · exp(rho_x, rho_y, 0, phi_x, phi_y, 0)`` and ``s_i <- s_i + ds``, 5 slots
  ``[rho_x, rho_y, phi_x, phi_y, ds]``. Turning ``F_i`` about its own z or sliding it along z does
  not change ``T_i`` (nor, for a prismatic joint, moving its origin at all), so those directions
  are not parameters: a revolute joint has 5 (axis direction 2, axis position 2, scale 1), a
  prismatic joint 3 (direction 2, scale 1; its two ``rho`` slots are kept at zero). The sign
  ambiguity (axis, scale) = (-axis, -scale) is a discrete one and is harmless to the optimiser;
  `describe` reports the scale as positive. ``covariance`` is ``(m, 6 + 5k, 6 + 5k)`` in this slot
  layout (home first, then each joint in chain order; unused prismatic slots are zero), computed
  with a pseudo-inverse, so a direction the data does not determine does not poison the others.

Residuals, per sample: the translation difference ``t_pred - t_obs`` (metres, frame a) divided by
``sigma_t`` and the rotation ``log(R_pred R_obs^T)`` (radians) divided by ``sigma_r`` (both
per-axis standard deviations). A sample's squared norm ``z^2`` goes through a robust loss
(`RobustLoss`) that bends at ``z^2 = 6 f_scale^2`` (a sample whose RMS whitened component exceeds
``f_scale``). Optional per-sample weights multiply a sample's loss; masked rows are ignored.

The optimiser is Levenberg-Marquardt with iteratively reweighted (IRLS) normal equations, all
models of a call in one batch, in cache-sized chunks; a model leaves the batch when its next step
would move it by about 1 % of a standard error. It works in coefficient space: a chain's
``[R | t]`` is multilinear in the per-joint bases ``(1, cos, sin)`` (revolute) and ``(1, alpha)``
(prismatic), so predictions, the analytic Jacobian and the normal matrix come from batched matrix
products with per-model coefficients and moments of that basis, never from per-sample 3x3
products (numpy's per-sample small products were the cost). The rotation error is the exact
geodesic angle (from the chordal distance ``sqrt(8) sin(angle/2)``); the normal matrix equals that
of the rotation-vector residual, and the gradient is the geodesic one (`_normal_equations`). A
model whose residuals stay above three times the given noise (a pair moved by actions outside
the subset) gets two iterations: its exact minimum does not matter. `_jacobian` gives the same
derivatives per sample for the covariance's delta method and for `pipeline.learn.refine`.

Initialisation is from the data (`fit_kinematic` documents each kind). A chain's joint order from
``a`` to ``b`` is not known: both orders of a two-joint chain (and, for two revolute joints, two
more starts) are fitted in the same batch, a start far behind its model's best leaves early, and
the lowest robust cost is kept; two prismatic joints commute, so they get one order. Chains of
three and four joints start from a harmonic regression of the rotations (or, for a part seen as
positions, of its origin) on every joint's angle, in the command's order and its reverse
(`_init_long_chain`); longer chains are not fitted (`MAX_CHAIN_JOINTS`).

Degenerate input never raises: a model with too few rows, a constant action, or a joint whose
axis or motion the data do not determine is marked not usable (`KinematicFit.usable`, with a
reason) and predicts its robust rigid mean (its scales are set to 0). "Usable" means identifiable,
not a good fit: a model of the wrong actions is usable and shows its misfit in its residual
sigmas and held-out errors. Invalid arguments raise `KinematicInputError`.

Beyond single fits: `fit_subsets` fits every action subset of a candidate set in a few batches
(a per-joint kind decision; chains only for pairs both joints move), `fit_correction` adds a GP on
the residual transform of a kinematic mean (interpolates like a GP, extrapolates like the joints),
and `describe` gives a model in URDF joint form.
"""
from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.errors import BodySchemaError
from pipeline.learn.gp import BatchFit, GPGrid, HeldOutErrors, fit_batch, predict_mean, single_blas_thread
from pipeline.transforms import (
    geodesic_angle,
    invert,
    project_to_rotation,
    transform_from_vector,
    vector_from_transform,
)

MAX_CHAIN_JOINTS = 4
"""The longest chain fitted. Starts: one and two joints from their geometry (`fit_kinematic`), three and
four from a harmonic regression (`_init_long_chain`; random chains of 3 and 4 revolute joints are
recovered to the noise in 4 to 5 iterations). Longer chains cost ``(1 + k)^2 9^k`` values per model
in the moment normal equations (200 MB at six joints): calibrate those from a URDF instead."""
HOME_SLOTS = 6
"""Tangent slots of the home transform: body-frame translation (3, m), then rotation (3, rad)."""
JOINT_SLOTS = 5
"""Tangent slots per joint: ``rho_x, rho_y`` (m), ``phi_x, phi_y`` (rad) of its frame, ``ds`` of its scale."""

_LOG_2PI = math.log(2.0 * math.pi)
_CHI3_MEDIAN = 1.5382  # median of a chi distribution with 3 degrees of freedom
# Rank test of the normal matrix: eigenvalues below this fraction of the largest are directions
# the data do not determine (the pseudo-inverse drops them; a model that needs one is degenerate).
_RANK_RTOL = 1e-10
_MAX_DAMPING = 1e10
# A model whose residual variance factor exceeds this is a misfit; it gets this many iterations.
_MISFIT_FACTOR = 9.0
_MISFIT_ITERATIONS = 2
# ...or this many for a chain of three or more joints: its start (`_init_long_chain`) is rougher, and
# two iterations left a third of the five-joint chains of a test far from their minimum
_MISFIT_ITERATIONS_LONG = 12
# Per-sample values a chunk of the optimiser's batch may hold (about 4 MB of float64).
_CHUNK_VALUES = 500_000
_NOT_MOVED = "no first-order effect on it, or another joint explains it alone"


class KinematicInputError(BodySchemaError):
    """Invalid arguments to a kinematic fit or prediction (shapes, non-finite inputs, options)."""


class JointKind(str, enum.Enum):
    """Kind of one joint of a kinematic local model."""

    REVOLUTE = "revolute"
    PRISMATIC = "prismatic"

    @property
    def n_params(self) -> int:
        """Parameters of the joint: axis direction 2, position 2 (revolute only), scale 1."""
        return 5 if self is JointKind.REVOLUTE else 3


class RobustLoss(str, enum.Enum):
    """Loss ``rho(u)`` of a sample's scaled squared residual ``u = z^2 / (6 f_scale^2)``
    (scipy.optimize.least_squares's conventions: ``rho(u) ~ u`` for small ``u``)."""

    LINEAR = "linear"  # rho = u: plain least squares
    SOFT_L1 = "soft_l1"  # rho = 2 (sqrt(1 + u) - 1)
    HUBER = "huber"  # rho = u below 1, 2 sqrt(u) - 1 above
    CAUCHY = "cauchy"  # rho = log(1 + u)


def n_params(kinds: Sequence[JointKind | str]) -> int:
    """Parameter count of a model: 6 (home) + 5 per revolute + 3 per prismatic joint."""
    return HOME_SLOTS + sum(JointKind(k).n_params for k in kinds)


def rows_needed(kinds: Sequence[JointKind | str], *, translation_only: bool = False) -> int:
    """Training rows a model of ``kinds`` needs by default (`fit_kinematic`'s ``min_rows``): more
    residuals than parameters plus one sample, ``ceil(n_params / 6) + 1`` (3 residuals per row and no
    home rotation for a translation-only model)."""
    if translation_only:
        return math.ceil((n_params(kinds) - 3) / 3) + 1
    return math.ceil(n_params(kinds) / 6) + 1


# ---------------------------------------------------------------------------------------------
# results


@dataclass(frozen=True)
class KinematicFit:
    """``m`` kinematic local models of one kind tuple (``k`` actions), fitted together.

    Arrays over chain positions (``order``, ``joint_frames``, ``scales``) run from part ``a``
    towards part ``b``; ``reference`` is per action column. Covariance slots are described in the
    module docstring. Costs are in whitened units (residuals divided by ``sigma_t``/``sigma_r``).
    """

    kinds: tuple[JointKind, ...]
    """Kind of the joint driven by each action column."""
    order: np.ndarray
    """``(m, k)`` int: the action column driving each chain position, from ``a`` to ``b``."""
    reference: np.ndarray
    """``(m, k)`` command of each action column at which the chain is at ``home``."""
    home: np.ndarray
    """``(m, 4, 4)`` ``a_from_b`` at the reference command."""
    joint_frames: np.ndarray
    """``(m, k, 4, 4)`` joint frames ``F_i`` at the reference command, in frame ``a`` (z = axis)."""
    scales: np.ndarray
    """``(m, k)`` joint scales (rad or m per unit of command); 0 for a model that is not usable."""
    covariance: np.ndarray
    """``(m, 6 + 5k, 6 + 5k)`` parameter covariance in the tangent slots (scaled by the residual
    variance factor; zero outside the home block for a model that is not usable)."""
    n_params: int
    """Parameters of the kind: 6 + 5 per revolute + 3 per prismatic joint."""
    usable: np.ndarray
    """``(m,)`` bool: the model is identifiable from its rows (else it predicts its rigid mean)."""
    reasons: tuple[str, ...]
    """Why each model is not usable ("" if it is)."""
    converged: np.ndarray
    """``(m,)`` bool: the optimiser met its tolerance (or could not decrease the cost further)."""
    iterations: np.ndarray
    """``(m,)`` int: Levenberg-Marquardt iterations."""
    n_rows: np.ndarray
    """``(m,)`` int: training samples used (mask and positive weight)."""
    cost: np.ndarray
    """``(m,)`` final robust cost ``1/2 sum_rows w 6 f^2 rho(z^2 / (6 f^2))`` (whitened units) of
    what the model predicts (its rigid mean if it is not usable)."""
    fitted_cost: np.ndarray
    """``(m,)`` robust cost of the kind's own fit, before a model that is not usable fell back to
    its rigid mean (NaN if it was never fitted): evidence that an action moves a pair at all."""
    chi2: np.ndarray
    """``(m,)`` ``sum_rows w z^2``: the unrobust whitened residual sum at the solution."""
    log_likelihood: np.ndarray
    """``(m,)`` ``-cost - n_rows (3 log(2 pi sigma_t^2) + 3 log(2 pi sigma_r^2)) / 2``: the Gaussian
    log-likelihood with the given sigmas for the linear loss, its robust analogue otherwise;
    comparable between kinds fitted on the same rows (`bic`)."""
    residual_sigma_t: np.ndarray
    """``(m,)`` robust per-axis translation residual sigma (m): the median residual distance / 1.5382."""
    residual_sigma_r: np.ndarray
    """``(m,)`` robust per-axis rotation residual sigma (rad): the median geodesic residual / 1.5382."""
    sigma_t: float
    """Given per-axis translation noise (m)."""
    sigma_r: float
    """Given per-axis rotation noise (rad)."""
    loss: RobustLoss
    f_scale: float
    translation_only: np.ndarray | None = None
    """``(m,)`` bool: the model predicts ``b``'s origin only (``b``'s orientation was not observed;
    its predicted rotation is the identity); None: no model is."""

    @property
    def n_models(self) -> int:
        return int(self.home.shape[0])

    @property
    def position_only(self) -> np.ndarray:
        """``(m,)`` bool `translation_only`, all False where it is None."""
        return np.zeros(self.n_models, dtype=bool) if self.translation_only is None else self.translation_only

    @property
    def n_actions(self) -> int:
        return len(self.kinds)

    @property
    def is_rigid(self) -> bool:
        return not self.kinds

    def chain_kinds(self, index: int) -> tuple[JointKind, ...]:
        """Kinds of model ``index``'s joints in chain order (from ``a`` to ``b``)."""
        return tuple(self.kinds[int(c)] for c in self.order[index])


@dataclass(frozen=True)
class KinematicHeldOutErrors(HeldOutErrors):
    """`pipeline.gp.HeldOutErrors` plus medians over each model's test samples (robust to the few
    gross errors of a real detector): ``median_translation`` (m), ``median_rotation`` (rad)."""

    median_translation: np.ndarray
    median_rotation: np.ndarray


# ---------------------------------------------------------------------------------------------
# small SO(3) / SE(3) helpers on stacks


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross products of ``(..., 3)`` stacks (broadcasting); faster than numpy.cross on stacks."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _skew(v: np.ndarray) -> np.ndarray:
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out


def _exp_so3(phi: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of rotation vectors ``(..., 3)``."""
    return Rotation.from_rotvec(phi.reshape(-1, 3)).as_matrix().reshape(*phi.shape[:-1], 3, 3)


def _rotation_about(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotations ``(m, n, 3, 3)`` about unit axes ``(m, 3)`` by angles ``(m, n)``."""
    p, q, s = _rotation_terms(axis)
    c, sn = np.cos(angle)[..., None, None], np.sin(angle)[..., None, None]
    return p[:, None] + c * q[:, None] + sn * s[:, None]


def _rotation_terms(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(u u^T, I - u u^T, [u]x)`` of unit axes ``(..., 3)``: ``R(alpha) = P + cos(alpha) Q + sin(alpha) S``."""
    p = axis[..., :, None] * axis[..., None, :]
    return p, np.eye(3) - p, _skew(axis)


def _log_relative(rot_pred: np.ndarray, rot_obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``log(R_pred R_obs^T)`` as rotation vectors ``(..., 3)`` and their angles ``(...)`` (rad).

    Built from the columns (``vee`` of the skew part is ``1/2 sum_j o_j x p_j``) and the trace,
    without forming the product; the angle is ``atan2(|sin|, cos)``, accurate for small angles."""
    o, p = rot_obs, rot_pred
    w = 0.5 * np.stack([(o[..., 1, :] * p[..., 2, :] - o[..., 2, :] * p[..., 1, :]).sum(-1),
                        (o[..., 2, :] * p[..., 0, :] - o[..., 0, :] * p[..., 2, :]).sum(-1),
                        (o[..., 0, :] * p[..., 1, :] - o[..., 1, :] * p[..., 0, :]).sum(-1)], axis=-1)
    cos = 0.5 * ((o * p).sum(axis=(-2, -1)) - 1.0)
    sin = np.linalg.norm(w, axis=-1)
    angle = np.arctan2(sin, cos)
    factor = np.where(sin > 1e-12, angle / np.maximum(sin, 1e-300), 1.0)
    return w * factor[..., None], angle


def _frame_from_axis(axis: np.ndarray) -> np.ndarray:
    """Rotations ``(..., 3, 3)`` whose third column is the unit ``axis (..., 3)``."""
    z = axis / np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), 1e-300)
    helper = np.where((np.abs(z[..., 0]) < 0.9)[..., None], np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))
    x = _cross(helper, z)
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    return np.stack([x, _cross(z, x), z], axis=-1)


def _homogeneous(rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    out = np.zeros((*rot.shape[:-2], 4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = trans
    out[..., 3, 3] = 1.0
    return out


def _top_eigenvector(sym: np.ndarray) -> np.ndarray:
    """Eigenvector of the largest eigenvalue of symmetric ``(..., 3, 3)`` stacks."""
    _, vec = np.linalg.eigh(sym)
    return vec[..., :, -1]


# ---------------------------------------------------------------------------------------------
# the model state and its forward kinematics (internal, shared with pipeline.learn.refine)


@dataclass
class _State:
    """Mutable parameter arrays of ``m`` chains of ``k`` joints (chain order)."""

    home_rot: np.ndarray  # (m, 3, 3)
    home_trans: np.ndarray  # (m, 3)
    frame_rot: np.ndarray  # (m, k, 3, 3)
    frame_origin: np.ndarray  # (m, k, 3)
    scale: np.ndarray  # (m, k)

    @property
    def m(self) -> int:
        return int(self.home_rot.shape[0])

    @property
    def k(self) -> int:
        return int(self.scale.shape[1])

    def take(self, idx: np.ndarray) -> _State:
        return _State(self.home_rot[idx], self.home_trans[idx], self.frame_rot[idx], self.frame_origin[idx],
                      self.scale[idx])

    def assign(self, idx: np.ndarray, other: _State) -> None:
        self.home_rot[idx] = other.home_rot
        self.home_trans[idx] = other.home_trans
        self.frame_rot[idx] = other.frame_rot
        self.frame_origin[idx] = other.frame_origin
        self.scale[idx] = other.scale

    def copy(self) -> _State:
        return self.take(np.arange(self.m))

    @classmethod
    def concatenate(cls, states: Sequence[_State]) -> _State:
        return cls(*(np.concatenate([getattr(s, f) for s in states]) for f in
                     ("home_rot", "home_trans", "frame_rot", "frame_origin", "scale")))


@dataclass
class _Forward:
    """Per-sample quantities of a forward pass (``m`` models, ``n`` samples, ``k`` joints)."""

    pose: np.ndarray  # (m, n, 3, 4): [R | t] of a_from_b
    frames: list[np.ndarray]  # k x (m, n, 3, 4): joint frame i at the sample, before its own motion
    basis: np.ndarray  # (m, n, k, 3): (1, cos, sin) of revolute angles, (1, alpha, 0) prismatic


def _joint_terms(state: _State, revolute: np.ndarray) -> np.ndarray:
    """``(m, k, 3, 4, 4)`` terms ``E_a`` with ``T_i(alpha) = E_0 + f_1(alpha) E_1 + f_2(alpha) E_2``:
    revolute ``f = (cos, sin)``, prismatic ``f = (alpha, 0)``."""
    m, k = state.scale.shape
    u = state.frame_rot[..., :, 2]
    origin = state.frame_origin
    p, q, s = _rotation_terms(u)
    out = np.zeros((m, k, 3, 4, 4))
    out[..., 0, :3, :3] = p
    out[..., 0, :3, 3] = np.einsum("mkij,mkj->mki", q, origin)
    out[..., 0, 3, 3] = 1.0
    out[..., 1, :3, :3] = q
    out[..., 1, :3, 3] = -out[..., 0, :3, 3]
    out[..., 2, :3, :3] = s
    out[..., 2, :3, 3] = -_cross(u, origin)
    if not revolute.all():
        prismatic = np.zeros((m, k, 3, 4, 4))
        prismatic[..., 0, :, :] = np.eye(4)
        prismatic[..., 1, :3, 3] = u
        out = np.where(revolute[:, :, None, None, None], out, prismatic)
    return out


def _joint_basis(revolute: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """``(m, 3, n)`` basis of one joint at ``alpha (m, n)``: ``(1, cos, sin)`` where ``revolute (m,)``,
    ``(1, alpha, 0)`` (prismatic) elsewhere; the joint's transform is ``E_0 + f_1 E_1 + f_2 E_2``."""
    m, n = alpha.shape
    f = np.zeros((m, 3, n))
    f[:, 0] = 1.0
    if revolute.all():
        f[:, 1], f[:, 2] = np.cos(alpha), np.sin(alpha)
    else:
        f[:, 1] = alpha
        if revolute.any():  # trigonometric functions only where they are needed: they cost
            f[revolute, 1], f[revolute, 2] = np.cos(alpha[revolute]), np.sin(alpha[revolute])
    return f


def _basis(revolute: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """``(m, n, k, 3)`` per-joint bases (`_joint_basis`) at angles/displacements ``alpha (m, n, k)``."""
    k = alpha.shape[2]
    return np.stack([_joint_basis(revolute[:, i], alpha[:, :, i]) for i in range(k)], axis=-1).transpose(0, 2, 3, 1) \
        if k else np.ones((*alpha.shape, 3))


def _forward(state: _State, revolute: np.ndarray, theta: np.ndarray) -> _Forward:
    """Poses and joint frames at chain displacements ``theta (m, n, k)`` (command - reference).

    The chain product is multilinear in the per-joint bases, so every per-sample quantity is a
    batched matrix product of the tensor basis ``(m, n, 3^i)`` with per-model coefficients
    (``3^i x 12``) built from the joint terms: no per-sample 3x3 products."""
    m, n, k = theta.shape
    if k > MAX_CHAIN_JOINTS:  # 3^k coefficients would cost more than k products per sample
        return _forward_direct(state, revolute, theta)
    basis = _basis(revolute, state.scale[:, None, :] * theta)
    terms = _joint_terms(state, revolute)
    prefix = np.broadcast_to(np.eye(4), (m, 1, 4, 4))
    beta = np.ones((m, n, 1))
    frames = []
    for i in range(k):
        frame = _homogeneous(state.frame_rot[:, i], state.frame_origin[:, i])
        coef = (prefix @ frame[:, None])[:, :, :3, :].reshape(m, -1, 12)
        frames.append((beta @ coef).reshape(m, n, 3, 4))
        prefix = (prefix[:, :, None] @ terms[:, i, None]).reshape(m, -1, 4, 4)
        beta = (beta[..., :, None] * basis[:, :, i, None, :]).reshape(m, n, -1)
    home = _homogeneous(state.home_rot, state.home_trans)
    coef = (prefix @ home[:, None])[:, :, :3, :].reshape(m, -1, 12)
    return _Forward((beta @ coef).reshape(m, n, 3, 4), frames, basis)


def _forward_direct(state: _State, revolute: np.ndarray, theta: np.ndarray) -> _Forward:
    """`_forward` by per-sample products of the joint transforms (for long chains)."""
    m, n, k = theta.shape
    alpha = state.scale[:, None, :] * theta
    basis = _basis(revolute, alpha)
    frame = _homogeneous(state.frame_rot, state.frame_origin)  # (m, k, 4, 4)
    frame_inv = _homogeneous(np.swapaxes(state.frame_rot, -1, -2),
                             -np.einsum("mkji,mkj->mki", state.frame_rot, state.frame_origin))
    prefix = np.broadcast_to(np.eye(4), (m, n, 4, 4))
    frames = []
    for i in range(k):
        g = prefix @ frame[:, None, i]
        frames.append(g[..., :3, :])
        motion = np.broadcast_to(np.eye(4), (m, n, 4, 4)).copy()
        c, s = basis[:, :, i, 1], basis[:, :, i, 2]
        rev = revolute[:, i, None]
        motion[..., 0, 0] = np.where(rev, c, 1.0)
        motion[..., 1, 1] = np.where(rev, c, 1.0)
        motion[..., 0, 1] = np.where(rev, -s, 0.0)
        motion[..., 1, 0] = np.where(rev, s, 0.0)
        motion[..., 2, 3] = np.where(rev, 0.0, alpha[:, :, i])
        prefix = g @ motion @ frame_inv[:, None, i]
    home = _homogeneous(state.home_rot, state.home_trans)
    return _Forward((prefix @ home[:, None])[..., :3, :], frames, basis)


def _jacobian(fwd: _Forward, revolute: np.ndarray, theta: np.ndarray, reference_point: np.ndarray | None = None
              ) -> np.ndarray:
    """``(m, n, 6, 6 + 5k)`` derivative of the residual ``(t_pred - t_obs, log(R_pred R_obs^T))``
    with respect to the tangent slots (unwhitened: metres and radians).

    ``reference_point (m, n, 3)``: the point whose translation is the residual, in frame ``a``
    (default: the origin of ``b``, the model's own prediction). `pipeline.learn.refine` passes
    the position of a part further down a tree."""
    m, n, k = theta.shape
    rot, trans = fwd.pose[..., :3], fwd.pose[..., 3]
    jac = np.zeros((m, n, 6, HOME_SLOTS + JOINT_SLOTS * k))
    jac[..., 0:3, 0:3] = rot
    jac[..., 3:6, 3:6] = rot
    if reference_point is None:
        reference_point = trans
    else:
        jac[..., 0:3, 3:6] = np.swapaxes(_cross((trans - reference_point)[..., None, :], np.swapaxes(rot, -1, -2)),
                                         -1, -2)
    for i in range(k):
        g = fwd.frames[i]
        gx, gy, gz, gt = g[..., 0], g[..., 1], g[..., 2], g[..., 3]
        f1, f2 = fwd.basis[:, :, i, 1, None], fwd.basis[:, :, i, 2, None]
        th = theta[:, :, i, None]
        base = HOME_SLOTS + JOINT_SLOTS * i
        rev = revolute[:, i]
        if rev.any():
            lever = gt - reference_point
            ax = (1.0 - f1) * gx - f2 * gy
            ay = f2 * gx + (1.0 - f1) * gy
            cols_t = [ax, ay, _cross(lever, ax), _cross(lever, ay), th * _cross(lever, gz)]
            cols_r = [None, None, ax, ay, th * gz]
            sel = rev[:, None, None]
            for j in range(JOINT_SLOTS):
                jac[..., 0:3, base + j] = np.where(sel, cols_t[j], 0.0) if not rev.all() else cols_t[j]
                col_r = cols_r[j]
                if col_r is not None:
                    jac[..., 3:6, base + j] = np.where(sel, col_r, 0.0) if not rev.all() else col_r
        if not rev.all():
            pri = ~rev[:, None, None]
            # alpha = f1 for a prismatic joint
            for j, col in ((2, -f1 * gy), (3, f1 * gx), (4, th * gz)):
                jac[..., 0:3, base + j] = np.where(pri, col, jac[..., 0:3, base + j])
    return jac


def _retract(state: _State, delta: np.ndarray) -> _State:
    """The state moved by tangent steps ``delta (m, 6 + 5k)`` (slot layout of the module docstring)."""
    rho, phi = delta[:, 0:3], delta[:, 3:6]
    home_rot = state.home_rot @ _exp_so3(phi)
    home_trans = state.home_trans + np.einsum("mij,mj->mi", state.home_rot, rho)
    k = state.k
    if k == 0:
        return _State(home_rot, home_trans, state.frame_rot.copy(), state.frame_origin.copy(), state.scale.copy())
    joint = delta[:, HOME_SLOTS:].reshape(-1, k, JOINT_SLOTS)
    zeros = np.zeros(joint.shape[:2])
    local_rho = np.stack([joint[..., 0], joint[..., 1], zeros], axis=-1)
    local_phi = np.stack([joint[..., 2], joint[..., 3], zeros], axis=-1)
    frame_rot = state.frame_rot @ _exp_so3(local_phi)
    frame_origin = state.frame_origin + np.einsum("mkij,mkj->mki", state.frame_rot, local_rho)
    return _State(home_rot, home_trans, frame_rot, frame_origin, state.scale + joint[..., 4])


def _inactive_slots(revolute: np.ndarray, translation_only: np.ndarray | None = None) -> np.ndarray:
    """``(m, 6 + 5k)`` bool: slots that are not parameters (the ``rho`` slots of prismatic joints;
    the home rotation of a translation-only model, which moves no origin)."""
    m, k = revolute.shape
    out = np.zeros((m, HOME_SLOTS + JOINT_SLOTS * k), dtype=bool)
    if translation_only is not None:
        out[:, 3:HOME_SLOTS] = translation_only[:, None]
    for i in range(k):
        out[:, HOME_SLOTS + JOINT_SLOTS * i] = ~revolute[:, i]
        out[:, HOME_SLOTS + JOINT_SLOTS * i + 1] = ~revolute[:, i]
    return out


# ---------------------------------------------------------------------------------------------
# robust loss and the Levenberg-Marquardt core


@dataclass(frozen=True)
class _Objective:
    sigma_t: float
    sigma_r: float
    loss: RobustLoss
    f_scale: float

    @property
    def c2(self) -> float:
        """Squared-residual scale at which the loss bends: 6 components of RMS ``f_scale``."""
        return 6.0 * self.f_scale**2

    def rho(self, z2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-sample cost ``c2/2 rho(z2/c2)`` and IRLS weight ``rho'(z2/c2)``."""
        c2 = self.c2
        u = z2 / c2
        if self.loss is RobustLoss.LINEAR:
            return 0.5 * z2, np.ones_like(z2)
        if self.loss is RobustLoss.SOFT_L1:
            root = np.sqrt(1.0 + u)
            return c2 * (root - 1.0), 1.0 / root
        if self.loss is RobustLoss.HUBER:
            big = u > 1.0
            root = np.sqrt(np.where(big, u, 1.0))
            return 0.5 * c2 * np.where(big, 2.0 * root - 1.0, u), np.where(big, 1.0 / root, 1.0)
        return 0.5 * c2 * np.log1p(u), 1.0 / (1.0 + u)


@dataclass
class _Solution:
    state: _State
    cost: np.ndarray  # (m,)
    hessian: np.ndarray  # (m, P, P) whitened J^T W J at (or one negligible step before) the solution
    irls_chi2: np.ndarray  # (m,) sum w rho' z^2
    converged: np.ndarray
    iterations: np.ndarray
    z2: np.ndarray  # (m, n) whitened squared residual per sample at the solution
    angle: np.ndarray  # (m, n) rotation error (rad)
    distance: np.ndarray  # (m, n) translation error (m)


# the 12 outputs of a [R | t] 3x4 block, row-major: which are rotation entries
_ROTATION_ENTRIES = np.array([1.0, 1.0, 1.0, 0.0] * 3)
_TRANSLATION_ENTRIES = 1.0 - _ROTATION_ENTRIES
_ROTATION_ROWS = np.flatnonzero(_ROTATION_ENTRIES)
_TRANSLATION_ROWS = np.flatnonzero(_TRANSLATION_ENTRIES)


def _kron(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Products ``a_i b_j`` ``(m, I J, d, d)`` of term stacks ``(m, I, d, d)`` and ``(m, J, d, d)``,
    ordered like the tensor basis (earlier joints vary slowest)."""
    return (a[:, :, None] @ b[:, None]).reshape(a.shape[0], -1, *a.shape[-2:])


def _output_whitening(obj: _Objective) -> np.ndarray:
    """``(4,)`` column scales of ``[R | t]`` that whiten its 12 entries: ``1 / (sqrt(2) sigma_r)``
    for rotation entries (the chordal metric of a small rotation is twice its squared angle),
    ``1 / sigma_t`` for the translation."""
    return np.array([1.0 / (math.sqrt(2.0) * obj.sigma_r)] * 3 + [1.0 / obj.sigma_t])


@dataclass
class _Coefficients:
    """The chain as multilinear coefficients of the tensor basis (``B = 3^k`` products of the
    per-joint bases): whitened ``[R | t] diag(whitening)`` ``= beta(theta) @ value``."""

    value: np.ndarray  # (m, B, 12)
    slope: np.ndarray | None = None  # (m, B, 12, 6 + 4k): d value / d (home and frame slots)


def _term_slopes(state: _State, revolute: np.ndarray) -> np.ndarray:
    """``(m, k, 4, 3, 4, 4)`` derivatives of the joint terms ``E_a`` (`_joint_terms`) along the
    frame slots ``rho_x, rho_y, phi_x, phi_y``: ``F <- F exp(eps)`` moves the axis ``u = z_F`` by
    ``(-phi_x y_F + phi_y x_F)`` and the point by ``(rho_x x_F + rho_y y_F)``."""
    m, k = state.scale.shape
    x, y, u = state.frame_rot[..., 0], state.frame_rot[..., 1], state.frame_rot[..., 2]
    p = state.frame_origin
    out = np.zeros((m, k, 4, 3, 4, 4))
    # point slots (revolute only): E_0 t += d, E_1 t -= d, E_2 t -= u x d
    for slot, d, ud in ((0, x, y), (1, y, -x)):
        out[:, :, slot, 0, :3, 3] = d
        out[:, :, slot, 1, :3, 3] = -d
        out[:, :, slot, 2, :3, 3] = -ud
    for slot, du in ((2, -y), (3, x)):
        sym = du[..., :, None] * u[..., None, :] + u[..., :, None] * du[..., None, :]
        out[:, :, slot, 0, :3, :3] = sym
        out[:, :, slot, 0, :3, 3] = -np.einsum("mkij,mkj->mki", sym, p)
        out[:, :, slot, 1, :3, :] = -out[:, :, slot, 0, :3, :]
        out[:, :, slot, 2, :3, :3] = _skew(du)
        out[:, :, slot, 2, :3, 3] = -_cross(du, p)
    if not revolute.all():
        prismatic = np.zeros((m, k, 4, 3, 4, 4))
        prismatic[:, :, 2, 1, :3, 3] = -y
        prismatic[:, :, 3, 1, :3, 3] = x
        out = np.where(revolute[:, :, None, None, None, None], out, prismatic)
    return out


def _coefficients(state: _State, revolute: np.ndarray, whitening: np.ndarray, *, derivatives: bool
                  ) -> _Coefficients:
    m, k = state.scale.shape
    terms = _joint_terms(state, revolute)
    home = _homogeneous(state.home_rot, state.home_trans) * whitening
    suffix: list[np.ndarray] = [home[:, None]]
    for i in range(k - 1, -1, -1):
        suffix.insert(0, _kron(terms[:, i], suffix[0]))
    value = suffix[0][:, :, :3, :]
    n_basis = value.shape[1]
    if not derivatives:
        return _Coefficients(value.reshape(m, n_basis, 12))
    slope = np.zeros((m, n_basis, 3, 4, HOME_SLOTS + 4 * k))
    # home <- home exp(delta): value G_j (whitened): a rho_j moves the translation column by the
    # rotation's column j; a phi_j turns the rotation columns by [e_j]x
    rot = value[..., :3]
    ratio = whitening[3] / whitening[0]
    for j in range(3):
        slope[..., 3, j] = rot[..., j] * ratio
    slope[..., 1, 3], slope[..., 2, 3] = rot[..., 2], -rot[..., 1]
    slope[..., 0, 4], slope[..., 2, 4] = -rot[..., 2], rot[..., 0]
    slope[..., 0, 5], slope[..., 1, 5] = rot[..., 1], -rot[..., 0]
    if k:
        d_terms = _term_slopes(state, revolute)
        prefix = None
        for i in range(k):
            part = (d_terms[:, i, :, :, None] @ suffix[i + 1][:, None, None]).reshape(m, 4, -1, 4, 4)
            if prefix is None:
                prefix = terms[:, 0]
            else:
                part = (prefix[:, None, :, None] @ part[:, :, None]).reshape(m, 4, n_basis, 4, 4)
                prefix = _kron(prefix, terms[:, i])
            slope[..., HOME_SLOTS + 4 * i:HOME_SLOTS + 4 * i + 4] = np.moveaxis(part[:, :, :, :3, :], 1, -1)
    return _Coefficients(value.reshape(m, n_basis, 12), slope.reshape(m, n_basis, 12, -1))


def _scale_values(value: np.ndarray, revolute: np.ndarray) -> np.ndarray:
    """``(m, k, B, 12)`` coefficients of ``d [R | t] / d alpha_i``: the derivative of a joint's
    basis is a signed selection of it (revolute ``(1, c, s)' = (0, -s, c)``, prismatic
    ``(1, a, 0)' = (0, 1, 0)``), so ``d/d alpha_i (beta @ value) = beta @ V_i``."""
    m, n_basis, _ = value.shape
    k = revolute.shape[1]
    out = np.zeros((m, k, n_basis, 12))
    for i in range(k):
        v = value.reshape(m, 3**i, 3, 3 ** (k - 1 - i), 12)
        o = out[:, i].reshape(m, 3**i, 3, 3 ** (k - 1 - i), 12)
        rev = revolute[:, i, None, None, None]
        o[:, :, 0] = np.where(rev, 0.0, v[:, :, 1])
        o[:, :, 1] = np.where(rev, v[:, :, 2], 0.0)
        o[:, :, 2] = np.where(rev, -v[:, :, 1], 0.0)
    return out


def _tensor_basis(revolute: np.ndarray, scale: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``(m, 3^k, n)`` products of the per-joint bases (`_joint_basis`) at displacements ``theta
    (m, k, n)`` (earlier joints slowest). Samples are the last axis throughout the optimiser:
    numpy's inner loops then run over them."""
    m, k, n = theta.shape
    beta = np.ones((m, 1, n))
    for i in range(k):
        f = _joint_basis(revolute[:, i], scale[:, i, None] * theta[:, i])
        beta = f if i == 0 else (beta[:, :, None, :] * f[:, None, :, :]).reshape(m, -1, n)
    return beta


@dataclass
class _Data:
    """What an optimiser batch fits (samples last): chain displacements ``(m, k, n)``, kinds
    ``(m, k)``, whitened observed ``[R | t]`` ``(m, 12, n)`` and weights ``(m, n)``."""

    theta: np.ndarray
    revolute: np.ndarray
    target: np.ndarray
    weight: np.ndarray
    translation_only: np.ndarray = None  # type: ignore[assignment]  # (m,) bool: the rotation residual does not count

    def __post_init__(self) -> None:
        if self.translation_only is None:
            self.translation_only = np.zeros(self.weight.shape[0], dtype=bool)

    def take(self, idx: np.ndarray) -> _Data:
        return _Data(self.theta[idx], self.revolute[idx], self.target[idx], self.weight[idx],
                     self.translation_only[idx])

    @property
    def residuals_per_row(self) -> np.ndarray:
        """``(m,)`` residual components of a sample: 6, or 3 for a translation-only model."""
        return np.where(self.translation_only, 3, 6)


@dataclass
class _Evaluation:
    cost: np.ndarray  # (m,)
    beta: np.ndarray  # (m, B, n)
    residual: np.ndarray  # (m, 12, n) whitened predicted - observed [R | t]
    z2: np.ndarray  # (m, n)
    angle: np.ndarray  # (m, n) geodesic rotation error (rad)

    def take(self, idx: np.ndarray) -> _Evaluation:
        return _Evaluation(self.cost[idx], self.beta[idx], self.residual[idx], self.z2[idx], self.angle[idx])


def _evaluate(state: _State, data: _Data, obj: _Objective) -> _Evaluation:
    """Robust cost of each model; the rotation error is the exact geodesic angle, from the chordal
    distance ``|R_pred - R_obs|_F = sqrt(8) sin(angle / 2)``."""
    coef = _coefficients(state, data.revolute, _output_whitening(obj), derivatives=False)
    beta = _tensor_basis(data.revolute, state.scale, data.theta)
    residual = np.swapaxes(coef.value, 1, 2) @ beta - data.target
    sq = residual * residual
    chord2 = (_ROTATION_ENTRIES @ sq) * (2.0 * obj.sigma_r**2)
    angle = 2.0 * np.arcsin(np.minimum(np.sqrt(chord2 / 8.0), 1.0))
    if data.translation_only.any():
        angle = np.where(data.translation_only[:, None], 0.0, angle)
    z2 = _TRANSLATION_ENTRIES @ sq + angle**2 / obj.sigma_r**2
    rows, _ = obj.rho(z2)
    return _Evaluation((data.weight * rows).sum(1), beta, residual, z2, angle)


def _normal_equations(state: _State, data: _Data, obj: _Objective, ev: _Evaluation
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IRLS normal matrix ``(m, P, P)`` and gradient ``(m, P)`` in the slot layout, and
    ``sum w rho' z^2``, from moments of the tensor basis.

    The Jacobian of the whitened ``[R | t]`` entries is ``beta_n @ slope`` for the home and frame
    slots and ``theta_n,i beta_n @ V_i`` for scale ``i`` (`_scale_values`), so the normal matrix
    is a contraction of the per-model moments ``M_ij = sum_n w_n theta_i theta_j beta_n beta_n^T``
    (``theta_0 = 1``; one batched product): no per-sample Jacobian. On rotation entries the chordal
    metric of a tangent change equals the squared rotation vector, so this is the Gauss-Newton
    matrix of the (translation, rotation-vector) residual; the gradient of the geodesic cost is the
    chordal one weighted by ``angle / sin(angle)`` per sample."""
    m, k, n = data.theta.shape
    coef = _coefficients(state, data.revolute, _output_whitening(obj), derivatives=True)
    assert coef.slope is not None
    _, drho = obj.rho(ev.z2)
    w = data.weight * drho
    safe = np.clip(ev.angle, 1e-12, 3.0)
    kappa = np.where(ev.angle > 1e-6, np.minimum(safe / np.sin(safe), 10.0), 1.0)
    res = ev.residual.copy()
    res[:, _ROTATION_ROWS] *= kappa[:, None, :]
    tonly = data.translation_only
    if tonly.any():  # a translation-only model: its rotation entries carry no residual and no slope
        res[tonly[:, None] & (_ROTATION_ENTRIES > 0)[None, :]] = 0.0
    beta = ev.beta
    nb = beta.shape[1]
    if k:
        aug = (beta[:, None] * np.concatenate([np.ones((m, 1, n)), data.theta], axis=1)[:, :, None]
               ).reshape(m, (1 + k) * nb, n)  # [beta, theta_1 beta, ...]
    else:
        aug = beta
    left = aug * w[:, None, :]
    moments = left @ np.swapaxes(aug, 1, 2)  # (m, (1+k) B, (1+k) B): blocks M_ij
    grad_moments = left @ np.swapaxes(res, 1, 2)  # (m, (1+k) B, 12): blocks sum w theta_i beta^T res
    slope = coef.slope
    if tonly.any():
        slope = np.where(tonly[:, None, None, None] & (_ROTATION_ENTRIES > 0)[None, None, :, None], 0.0, slope)
    pg = slope.shape[-1]
    slope_t = np.swapaxes(slope.reshape(m, nb * 12, pg), 1, 2)
    spread = (moments[:, :nb, :nb] @ slope.reshape(m, nb, 12 * pg)).reshape(m, nb * 12, pg)
    p_full = pg + k
    hess = np.empty((m, p_full, p_full))
    grad = np.empty((m, p_full))
    hess[:, :pg, :pg] = slope_t @ spread
    grad[:, :pg] = (slope_t @ grad_moments[:, :nb].reshape(m, nb * 12, 1))[..., 0]
    if k:
        scale_values = _scale_values(coef.value, data.revolute)  # (m, k, B, 12)
        if tonly.any():
            scale_values = np.where(tonly[:, None, None, None] & (_ROTATION_ENTRIES > 0), 0.0, scale_values)
        blocks = moments.reshape(m, 1 + k, nb, 1 + k, nb)
        for i in range(k):
            # M_0i V_i -> cross terms with the geometric slots; V_j^T M_ji V_i -> scale block
            mv = blocks[:, :, :, 1 + i, :] @ scale_values[:, i, None]  # (m, 1+k, B, 12)
            hess[:, :pg, pg + i] = (slope_t @ mv[:, 0].reshape(m, nb * 12, 1))[..., 0]
            hess[:, pg:, pg + i] = np.einsum("mjbo,mjbo->mj", scale_values, mv[:, 1:])
            grad[:, pg + i] = np.einsum("mbo,mbo->m", scale_values[:, i], grad_moments[:, (1 + i) * nb:(2 + i) * nb])
        hess[:, pg:, :pg] = np.swapaxes(hess[:, :pg, pg:], 1, 2)
    perm = _slot_permutation(k)
    hess = hess[:, perm][:, :, perm]
    grad = grad[:, perm]
    inactive = _inactive_slots(data.revolute, tonly)
    if inactive.any():
        hess = np.where(inactive[:, :, None] | inactive[:, None, :], 0.0, hess)
        grad = np.where(inactive, 0.0, grad)
    return hess, grad, (w * ev.z2).sum(1)


def _slot_permutation(k: int) -> np.ndarray:
    """Slot layout from the moment layout (home 6, frame slots 4 per joint, then the k scales)."""
    pg = HOME_SLOTS + 4 * k
    perm = list(range(HOME_SLOTS))
    for i in range(k):
        perm += [HOME_SLOTS + 4 * i + j for j in range(4)] + [pg + i]
    return np.array(perm)


def _chunks(idx: np.ndarray, n: int, k: int) -> list[np.ndarray]:
    """Pieces of ``idx`` whose per-sample arrays (about ``(1 + k) 3^k n`` values per model) stay in
    cache: the optimiser is bound by memory traffic, not arithmetic, at large batches."""
    size = max(8, _CHUNK_VALUES // max(1, (1 + k) * 3**k * n))
    return [idx[i:i + size] for i in range(0, idx.size, size)]


def _levenberg_marquardt(state: _State, data: _Data, obj: _Objective, *, max_iterations: int, tolerance: float,
                         owner: np.ndarray | None = None) -> _Solution:
    """Robust (IRLS) Levenberg-Marquardt of ``m`` models at once, in cache-sized chunks.

    A model leaves the batch when the decrease its next step predicts (or, failing that, achieves)
    is below `_stop_limit`, or when no damping finds a lower cost. ``owner (m,)``:
    several starts of one model (chain orders) share an owner; a start whose cost exceeds its
    owner's best by more than ``max(25, best / 2)`` (whitened units) stops: it is not the order
    that will be kept."""
    state = state.copy()
    m, k = state.m, state.k
    n = data.theta.shape[2]
    p = HOME_SLOTS + JOINT_SLOTS * k
    cost = np.full(m, np.inf)
    hess = np.zeros((m, p, p))
    grad = np.zeros((m, p))
    chi2 = np.zeros(m)
    z2 = np.zeros((m, n))
    angle = np.zeros((m, n))
    distance = np.zeros((m, n))
    rows = (data.weight > 0).sum(1)
    misfit_steps = np.zeros(m, dtype=np.int64)

    def keep(ids: np.ndarray, ev: _Evaluation) -> None:
        cost[ids], z2[ids], angle[ids] = ev.cost, ev.z2, ev.angle
        distance[ids] = np.sqrt(_TRANSLATION_ENTRIES @ (ev.residual * ev.residual)) * obj.sigma_t

    evaluations = []
    for chunk in _chunks(np.arange(m), n, k):
        evaluations.append(_evaluate(state.take(chunk), data.take(chunk), obj))
        keep(chunk, evaluations[-1])
    active = _race(np.flatnonzero(np.isfinite(cost)), cost, owner, rows)
    reuse = active.size == m  # same chunks as above: keep their evaluations
    for j, chunk in enumerate(_chunks(active, n, k)):
        ev = evaluations[j] if reuse else _evaluate(state.take(chunk), data.take(chunk), obj)
        hess[chunk], grad[chunk], chi2[chunk] = _normal_equations(state.take(chunk), data.take(chunk), obj, ev)
    del evaluations
    inactive = _inactive_slots(data.revolute, data.translation_only)
    per_row = data.residuals_per_row
    n_slots = p - inactive.sum(1)
    damping = np.full(m, 1e-3)
    converged = np.zeros(m, dtype=bool)
    iterations = np.zeros(m, dtype=np.int64)
    eye = np.eye(p)
    for _ in range(max_iterations):
        active = _race(active, cost, owner, rows)
        if active.size == 0:
            break
        done = np.zeros(m, dtype=bool)
        for chunk in _chunks(active, n, k):
            h, g = hess[chunk], grad[chunk]
            diag = np.diagonal(h, axis1=1, axis2=2)
            scale = np.where(inactive[chunk], 1.0,
                             np.maximum(diag, 1e-12 * diag.max(axis=1, keepdims=True) + 1e-300))
            system = h + eye * (damping[chunk, None] * scale + np.where(inactive[chunk], 1.0, 0.0))[:, :, None]
            try:
                step = np.linalg.solve(system, -g[..., None])[..., 0]
            except np.linalg.LinAlgError:
                step = np.stack([np.linalg.lstsq(a, -b, rcond=None)[0] for a, b in zip(system, g)])
            # decrease the quadratic model predicts: -(g.step + step.H.step / 2)
            predicted = -np.einsum("mp,mp->m", g, step) - 0.5 * np.einsum("mp,mpq,mq->m", step, h, step)
            factor = _variance_factor(chi2[chunk], rows[chunk] * per_row[chunk], n_slots[chunk])
            misfit_steps[chunk] += factor > _MISFIT_FACTOR
            finished = ((predicted <= _stop_limit(cost[chunk], factor, tolerance)) & (damping[chunk] <= 1e-2)) | \
                (misfit_steps[chunk] > (_MISFIT_ITERATIONS if k <= 2 else _MISFIT_ITERATIONS_LONG))
            done[chunk[finished]] = True
            go = np.flatnonzero(~finished)
            if not go.size:
                continue
            ids = chunk[go]
            sub = data.take(ids)
            trial = _retract(state.take(ids), step[go])
            trial_ev = _evaluate(trial, sub, obj)
            iterations[ids] += 1
            better = np.isfinite(trial_ev.cost) & (trial_ev.cost <= cost[ids])
            accepted, rejected = ids[better], ids[~better]
            damping[accepted] = np.maximum(damping[accepted] / 3.0, 1e-9)
            damping[rejected] *= 4.0
            done[rejected[damping[rejected] > _MAX_DAMPING]] = True
            if accepted.size:
                pick = np.flatnonzero(better)
                decrease = cost[accepted] - trial_ev.cost[pick]
                state.assign(accepted, trial.take(pick))
                keep(accepted, trial_ev.take(pick))
                # after a negligible step the normal equations are those of the previous point
                # (they serve the covariance only): do not recompute them
                small = decrease <= _stop_limit(cost[accepted], _variance_factor(
                    chi2[accepted], rows[accepted] * per_row[accepted], n_slots[accepted]), tolerance)
                done[accepted[small]] = True
                more = np.flatnonzero(~small)
                if more.size:
                    hess[accepted[more]], grad[accepted[more]], chi2[accepted[more]] = _normal_equations(
                        state.take(accepted[more]), sub.take(pick[more]), obj, trial_ev.take(pick[more]))
        converged |= done
        active = active[~done[active]]
    return _Solution(state, cost, hess, chi2, converged, iterations, z2, angle, distance)


def _variance_factor(chi2: np.ndarray, residuals: np.ndarray, n_slots: np.ndarray | int) -> np.ndarray:
    """IRLS ``chi^2`` per degree of freedom (``residuals`` components less the active slots): 1 for
    residuals at the given noise."""
    return chi2 / np.maximum(residuals - n_slots, 1)


def _stop_limit(cost: np.ndarray, factor: np.ndarray, tolerance: float) -> np.ndarray:
    """Cost decrease below which a model has converged.

    In whitened units the decrease of a Gauss-Newton step is half its squared length in standard
    errors (for a residual variance factor ``s^2`` of 1), so ``tolerance = 1e-4`` stops at steps of
    about 1.4 % of a standard error: the limit is ``tolerance max(1, s^2)``. A misfit (``s^2 > 9``,
    residuals over three times the given noise: a pair moved by actions outside the subset) stops
    at ``1e-3`` of its cost, or after `_MISFIT_ITERATIONS`: its exact minimum does not matter,
    and in the L1-like regime of a robust loss it would creep for dozens of iterations."""
    return np.where(factor > _MISFIT_FACTOR, 1e-3 * cost, tolerance * np.maximum(1.0, factor))


def _race(active: np.ndarray, cost: np.ndarray, owner: np.ndarray | None, rows: np.ndarray) -> np.ndarray:
    """The active starts still in the race: within ``max(25, best / 2)`` of their owner's best cost;
    if even the best is a misfit (a cost over `_MISFIT_FACTOR` times that of residuals at the noise,
    about 3 per row) only the best: the pair is not this subset's, its order does not matter."""
    if owner is None or not active.size:
        return active
    best = np.full(int(owner.max()) + 1, np.inf)
    finite = np.where(np.isfinite(cost), cost, np.inf)
    np.minimum.at(best, owner, finite)
    lead = best[owner[active]]
    keep = cost[active] <= lead + np.maximum(25.0, 0.5 * lead)
    misfit = lead > _MISFIT_FACTOR * 3.0 * rows[active]
    first = np.zeros(active.size, dtype=bool)
    is_best = np.flatnonzero(finite[active] <= lead)
    _, pos = np.unique(owner[active][is_best], return_index=True)
    first[is_best[pos]] = True
    return active[np.where(misfit, first, keep)]


# ---------------------------------------------------------------------------------------------
# initialisation from the data


def _chordal_mean(rot: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Weighted chordal mean rotation ``(m, 3, 3)`` of rotations ``(m, 9, n)`` (entries row-major)."""
    total = (rot @ weight[..., None])[..., 0].reshape(-1, 3, 3)
    return project_to_rotation(total + 1e-300 * np.eye(3))


def _init_rigid(rot: np.ndarray, trans: np.ndarray, weight: np.ndarray) -> _State:
    """The chordal mean rotation and the mean translation (``rot (m, 9, n)``, ``trans (m, 3, n)``)."""
    m = rot.shape[0]
    total = np.maximum(weight.sum(1), 1e-300)
    mean_t = (trans @ weight[..., None])[..., 0] / total[:, None]
    return _State(_chordal_mean(rot, weight), mean_t, np.zeros((m, 0, 3, 3)), np.zeros((m, 0, 3)), np.zeros((m, 0)))


def _init_revolute_rotation(rot: np.ndarray, weight: np.ndarray, theta: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Axis ``(m, 3)`` (frame a), scale ``(m,)`` and home rotation ``(m, 3, 3)`` of one revolute
    joint from rotations ``(m, 9, n)`` and displacements ``theta (m, n)``.

    With ``R(q) = Rot(u, s q + a) R0`` the chordal mean is a rotation about the same axis, so
    ``R_i mean^T = Rot(u, phi_i)``: the skew parts ``sin(phi_i) u`` share the axis as principal
    direction, and ``phi_i = atan2(skew . u, (trace - 1) / 2)``. Unwrapped in the order of the
    command the angles are a line whose slope is the scale (any scale: only neighbouring samples
    must be less than half a turn apart)."""
    m, _, n = rot.shape
    mean = _chordal_mean(rot, weight)
    r = rot.reshape(m, 3, 3, n)
    rel = sum(r[:, :, None, j, :] * mean[:, None, :, j, None] for j in range(3))  # (m, 3, 3, n): R_i mean^T
    assert isinstance(rel, np.ndarray)
    skew = 0.5 * np.stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0], rel[:, 1, 0] - rel[:, 0, 1]],
                          axis=1)  # (m, 3, n)
    cos = 0.5 * (rel[:, 0, 0] + rel[:, 1, 1] + rel[:, 2, 2] - 1.0)
    axis = _top_eigenvector((skew * weight[:, None, :]) @ np.swapaxes(skew, 1, 2))
    angle = np.arctan2(np.einsum("min,mi->mn", skew, axis), cos)
    slope, offset = _angle_line(angle, theta, weight)
    flip = np.where(slope < 0, -1.0, 1.0)
    axis = axis * flip[:, None]
    home_rot = _rotation_about(axis, (offset * flip)[:, None])[:, 0] @ mean
    return axis, slope * flip, home_rot


def _angle_line(angle: np.ndarray, theta: np.ndarray, weight: np.ndarray, order: np.ndarray | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    """Slope and offset ``(m,)`` of ``angle ~ offset + slope theta`` (``(m, n)``, weighted least
    squares) after unwrapping the angles in the order of the command (``order``: that sort, if
    known; rows of zero weight last)."""
    if order is None:
        order = np.argsort(np.where(weight > 0, theta, np.inf), axis=1, kind="stable")
    angle_sorted = np.unwrap(np.take_along_axis(angle, order, axis=1), axis=1)
    th = np.take_along_axis(theta, order, axis=1)
    w = np.take_along_axis(weight, order, axis=1)
    sw = np.maximum(w.sum(1), 1e-300)
    mt = (w * th).sum(1) / sw
    ma = (w * angle_sorted).sum(1) / sw
    var = (w * (th - mt[:, None]) ** 2).sum(1)
    slope = np.where(var > 0, (w * (th - mt[:, None]) * (angle_sorted - ma[:, None])).sum(1) / np.maximum(var, 1e-300),
                     0.0)
    return slope, ma - slope * mt


def _angle_about(vectors: np.ndarray, axis: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """``(m, n)`` angles of ``vectors (m, 3, n)`` about unit ``axis (m, 3)``, from their weighted
    mean direction in the plane normal to the axis."""
    mean = (vectors @ weight[..., None])[..., 0]
    x = mean - np.einsum("mi,mi->m", mean, axis)[:, None] * axis
    x /= np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-300)
    y = _cross(axis, x)
    return np.arctan2(np.einsum("min,mi->mn", vectors, y), np.einsum("min,mi->mn", vectors, x))


def _rotation_kron(factors: list[np.ndarray]) -> np.ndarray:
    """``(m, 3^k, 3, 3)`` products of per-joint 3x3 factor stacks ``(m, 3, 3, 3)`` (earlier slowest)."""
    out = factors[0]
    for f in factors[1:]:
        out = _kron(out, f)
    return out


def _init_translation(home_rot: np.ndarray, axes: np.ndarray, revolute: np.ndarray, scale: np.ndarray,
                      theta: np.ndarray, trans: np.ndarray, weight: np.ndarray) -> _State:
    """The full state, given the rotational part (``axes (m, k, 3)`` in frame a at home; revolute
    ``scale (m, k)``; ``theta (m, k, n)``; ``trans (m, 3, n)``).

    Translations are linear in the revolute joints' points, the prismatic joints' velocity vectors
    ``s u`` and the home translation: ``t = sum_i L_i-1 (I - R_i) c_i + theta_i L_i-1 w_i + L_k
    t_home`` with ``L_i = R_1 ... R_i``. The design is multilinear in the engine's tensor basis
    (``D_n = sum_b beta_nb G_b``), so the normal equations are ``G^T (M (x) I) G`` with the moments
    ``M = sum_n w_n beta_n beta_n^T``: one small solve per model; the unobservable along-axis part of
    each point is set to zero."""
    m, k, n = theta.shape
    eye = np.broadcast_to(np.eye(3), (m, 3, 3))
    zero = np.zeros((m, 3, 3))
    constant = np.stack([eye, zero, zero], axis=1)  # a joint that has not turned yet: f_0 only
    p, q, s = _rotation_terms(axes)  # (m, k, 3, 3)
    turn = np.where(revolute[:, :, None, None, None], np.stack([p, q, s], axis=2), constant[:, None])
    blocks = []
    for i in range(k):
        before = [turn[:, j] for j in range(i)]
        after = [constant] * (k - 1 - i)
        if revolute[:, i].all():
            blocks.append(_rotation_kron([*before, constant, *after]) - _rotation_kron([*before, turn[:, i], *after]))
        elif not revolute[:, i].any():
            blocks.append(_rotation_kron([*before, np.stack([zero, eye, zero], axis=1), *after]))
        else:
            rev_block = _rotation_kron([*before, constant, *after]) - _rotation_kron([*before, turn[:, i], *after])
            pri_block = _rotation_kron([*before, np.stack([zero, eye, zero], axis=1), *after])
            blocks.append(np.where(revolute[:, i, None, None, None], rev_block, pri_block))
    blocks.append(_rotation_kron([turn[:, j] for j in range(k)]) if k else eye[:, None])
    design = np.concatenate(blocks, axis=-1)  # (m, B, 3, 3 (k + 1))
    n_basis, width = design.shape[1], design.shape[-1]
    beta = _tensor_basis(revolute, np.where(revolute, scale, 1.0), theta)  # (m, B, n)
    bw = beta * weight[:, None, :]
    moments = bw @ np.swapaxes(beta, 1, 2)
    flat = design.reshape(m, n_basis * 3, width)
    normal = np.swapaxes(flat, 1, 2) @ (moments @ design.reshape(m, n_basis, 3 * width)).reshape(m, n_basis * 3, width)
    rhs = np.swapaxes(flat, 1, 2) @ (bw @ np.swapaxes(trans, 1, 2)).reshape(m, n_basis * 3, 1)
    level = np.trace(normal, axis1=1, axis2=2)[:, None, None] / width + 1e-300
    normal = normal + 1e-12 * level * np.eye(width)
    for i in range(k):
        # the along-axis part of a revolute joint's point is in the null space: penalise it alone
        along = axes[:, i, :, None] * axes[:, i, None, :]
        blk = slice(3 * i, 3 * i + 3)
        normal[:, blk, blk] += np.where(revolute[:, i, None, None], 1e-6 * level * along, 0.0)
    x = np.linalg.solve(normal, rhs)[..., 0]
    joint = x[:, :3 * k].reshape(m, k, 3)
    speed = np.linalg.norm(joint, axis=-1)
    direction = np.where(revolute[..., None], axes,
                         np.where(speed[..., None] > 0, joint / np.maximum(speed, 1e-300)[..., None],
                                  np.array([0.0, 0.0, 1.0])))
    return _State(home_rot, x[:, 3 * k:], _frame_from_axis(direction), np.where(revolute[..., None], joint, 0.0),
                  np.where(revolute, scale, speed))


def _init_revolute_pair(rot: np.ndarray, weight: np.ndarray, theta: np.ndarray
                        ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Two revolute joints, for both orders: ``[(axes (m, 2, 3) in chain order, frame a at home;
    scales (m, 2) in chain order; home rotation (m, 3, 3); chain order (2,))]`` from rotations
    ``(m, 9, n)`` and displacements ``theta (m, 2, n)`` per action column.

    With ``R_i = R_u(a_1) R_home R_e(a_2)`` (``u``: the axis next to ``a`` in frame a, ``e``: the axis
    next to ``b`` in frame b), ``u^T R_i e`` is the same for every sample, whatever the angles: ``W =
    u e^T`` is the null vector of the moments of ``[vec(R_i), -1]`` (a 10x10 eigenproblem; no scale
    assumed). Then ``R_i e`` turns about ``u`` by exactly the first joint's angle and ``R_i^T u`` about
    ``e`` by minus the second's: regressing those angles on the commands (each order assigns them
    to the other column) gives the scales with their signs. The home rotation is the chordal mean
    of ``R_u(-a_1) R_i R_e(-a_2)``, from trigonometric moments of the data."""
    m, _, n = rot.shape
    aug = np.concatenate([rot, -np.ones((m, 1, n))], axis=1)
    _, vecs = np.linalg.eigh((aug * weight[:, None, :]) @ np.swapaxes(aug, 1, 2))
    w_mat = vecs[:, :9, 0].reshape(m, 3, 3)
    left, _, right_t = np.linalg.svd(w_mat)
    u, e = left[:, :, 0], right_t[:, 0, :]
    r = rot.reshape(m, 3, 3, n)
    angle_first = _angle_about(np.einsum("mijn,mj->min", r, e), u, weight)  # R_i e about u
    angle_last = -_angle_about(np.einsum("mjin,mj->min", r, u), e, weight)  # R_i^T u about e
    pu, qu, su = _rotation_terms(u)
    pe, qe, se = _rotation_terms(e)
    out = []
    lines = {}
    for col in (0, 1):
        ranks = np.argsort(np.where(weight > 0, theta[:, col], np.inf), axis=1, kind="stable")
        lines[col] = (_angle_line(angle_first, theta[:, col], weight, ranks)[0],
                      _angle_line(angle_last, theta[:, col], weight, ranks)[0])
    for first in (0, 1):
        order = np.array([first, 1 - first])
        th = np.ascontiguousarray(theta[:, order])
        s_first, s_last = lines[first][0], lines[1 - first][1]
        # a negative scale is the same joint about the opposite axis: keep scales positive
        sign_f = np.where(s_first < 0, -1.0, 1.0)
        sign_l = np.where(s_last < 0, -1.0, 1.0)
        scales = np.stack([np.abs(s_first), np.abs(s_last)], axis=1)
        beta = _tensor_basis(np.ones((m, 2), dtype=bool), scales, th)  # (m, 9, n)
        moment = ((beta * weight[:, None, :]) @ np.swapaxes(rot, 1, 2)).reshape(m, 3, 3, 3, 3)
        # sum_i R_u(a_1)^T R_i R_e(a_2)^T = sum_ab G_a M_ab H_b, G = (P, Q, -S) in the basis (1, cos, sin)
        g_terms = [pu, qu, -su * sign_f[:, None, None]]
        h_terms = [pe, qe, -se * sign_l[:, None, None]]
        total = sum(g_terms[a] @ moment[:, a, b] @ h_terms[b] for a in range(3) for b in range(3))
        assert isinstance(total, np.ndarray)
        home_rot = project_to_rotation(total + 1e-300 * np.eye(3))
        axes = np.stack([u * sign_f[:, None], np.einsum("mij,mj->mi", home_rot, e * sign_l[:, None])], axis=1)
        out.append((axes, scales, home_rot, order))
    return out


def _init_revolute_peeled(rot: np.ndarray, weight: np.ndarray, theta: np.ndarray, first: int
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A two-revolute start that does not need both joints to move the pair: the single-joint
    estimate of column ``first`` (next to ``a``; the other joint's motion counts as noise), then the
    single-joint estimate of the other column on the rotations with the first joint turned back,
    ``Rot(u_1, -a_1) R_i = Rot(u_2, a_2) R_home``. Same outputs as `_init_revolute_pair`."""
    m, _, n = rot.shape
    order = np.array([first, 1 - first])
    th = np.ascontiguousarray(theta[:, order])
    u1, s1, _ = _init_revolute_rotation(rot, weight, th[:, 0])
    p, q, s = _rotation_terms(u1)
    c, sn = np.cos(s1[:, None] * th[:, 0]), np.sin(s1[:, None] * th[:, 0])
    back = p[..., None] + q[..., None] * c[:, None, None, :] - s[..., None] * sn[:, None, None, :]  # (m, 3, 3, n)
    r = rot.reshape(m, 3, 3, n)
    peeled = sum(back[:, :, j, None, :] * r[:, j, None, :, :] for j in range(3))
    assert isinstance(peeled, np.ndarray)
    u2, s2, home_rot = _init_revolute_rotation(peeled.reshape(m, 9, n), weight, th[:, 1])
    scales = np.stack([s1, s2], axis=1)
    return np.stack([u1, u2], axis=1), np.where(scales > 1e-9, scales, 1.0), home_rot, order


def _initial_states(kinds: tuple[JointKind, ...], theta: np.ndarray, rot: np.ndarray, trans: np.ndarray,
                    weight: np.ndarray) -> list[tuple[_State, np.ndarray]]:
    """Starting states of every chain order to try: ``[(state (m models), order (k,))]``, from
    displacements ``theta (m, k, n)`` per action column, rotations ``(m, 9, n)``, translations
    ``(m, 3, n)``."""
    m, k, n = theta.shape
    revolute_cols = np.array([kd is JointKind.REVOLUTE for kd in kinds], dtype=bool)
    if k == 0:
        return [(_init_rigid(rot, trans, weight), np.zeros(0, dtype=np.intp))]
    if k == 1:
        rev = np.broadcast_to(revolute_cols, (m, 1))
        if revolute_cols[0]:
            axis, scale, home_rot = _init_revolute_rotation(rot, weight, theta[:, 0])
            state = _init_translation(home_rot, axis[:, None], rev, scale[:, None], theta, trans, weight)
        else:
            state = _init_translation(_chordal_mean(rot, weight), np.zeros((m, 1, 3)), rev, np.ones((m, 1)), theta,
                                      trans, weight)
        return [(state, np.zeros(1, dtype=np.intp))]
    if k > MAX_CHAIN_JOINTS:
        raise KinematicInputError(f"chains of {k} joints are not supported (at most {MAX_CHAIN_JOINTS}); "
                                  f"fit sub-chains of at most {MAX_CHAIN_JOINTS} actions")
    if k > 2:
        # the command's order and its reverse (a serial arm's joints are usually published in chain order)
        return [(_init_long_chain(kinds, theta, rot, trans, weight, order), order)
                for order in (np.arange(k), np.arange(k)[::-1])]
    out = []
    if revolute_cols.all():
        starts = _init_revolute_pair(rot, weight, theta) + [_init_revolute_peeled(rot, weight, theta, first)
                                                             for first in (0, 1)]
        # parallel axes (an elbow and a wrist pitch): the rotation turns by the summed angle about one
        # axis, and the invariant of `_init_revolute_pair` holds for every vector in the plane of motion
        axis, scale, home_rot = _init_revolute_rotation(rot, weight, theta[:, 0] + theta[:, 1])
        both = np.repeat(axis[:, None], 2, axis=1)
        starts += [(both, np.repeat(scale[:, None], 2, axis=1), home_rot, order)
                   for order in (np.array([0, 1]), np.array([1, 0]))]
        for axes, scales, home_rot, order in starts:
            out.append((_init_translation(home_rot, axes, np.ones((m, 2), dtype=bool), scales,
                                          np.ascontiguousarray(theta[:, order]), trans, weight), order))
        return out
    if not revolute_cols.any():
        state = _init_translation(_chordal_mean(rot, weight), np.zeros((m, 2, 3)), np.zeros((m, 2), dtype=bool),
                                  np.ones((m, 2)), theta, trans, weight)
        return [(state, np.arange(2))]
    r = int(np.flatnonzero(revolute_cols)[0])
    axis, scale, home_rot = _init_revolute_rotation(rot, weight, theta[:, r])
    for order in (np.array([r, 1 - r]), np.array([1 - r, r])):
        pos = int(np.flatnonzero(order == r)[0])
        axes = np.zeros((m, 2, 3))
        axes[:, pos] = axis
        scales = np.ones((m, 2))
        scales[:, pos] = scale
        out.append((_init_translation(home_rot, axes, np.broadcast_to(revolute_cols[order], (m, 2)), scales,
                                      np.ascontiguousarray(theta[:, order]), trans, weight), order))
    return out


def _circle_axis(trans: np.ndarray, weight: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis ``(m, 3)`` (frame a) and scale ``(m,)`` of one revolute joint from the positions ``trans
    (m, 3, n)`` of ``b``'s origin alone: they lie on a circle about the axis, whose direction is the
    normal of their plane (the least-variance direction) and whose centre a linear (Kasa) circle fit
    in that plane gives; the angles about the centre, unwrapped in the order of the command, are a
    line whose slope is the scale."""
    m, _, n = trans.shape
    total = np.maximum(weight.sum(1), 1e-300)
    mean = (trans @ weight[..., None])[..., 0] / total[:, None]
    d = trans - mean[..., None]
    _, vecs = np.linalg.eigh((d * weight[:, None, :]) @ np.swapaxes(d, 1, 2))
    x, y = vecs[..., 2], vecs[..., 1]
    u, v = np.einsum("min,mi->mn", d, x), np.einsum("min,mi->mn", d, y)
    design = np.stack([u, v, np.ones_like(u)], axis=1)  # 2 c . p + (r^2 - |c|^2) = |p|^2
    dw = design * weight[:, None, :]
    normal = dw @ np.swapaxes(design, 1, 2) + 1e-12 * np.eye(3)
    rhs = dw @ (u * u + v * v)[..., None]
    c = np.linalg.solve(normal, rhs)[..., 0] / np.array([2.0, 2.0, 1.0])
    angle = np.arctan2(v - c[:, 1:2], u - c[:, 0:1])
    axis = _cross(x, y)  # the angles above turn about it
    slope, _ = _angle_line(angle, theta, weight)
    flip = np.where(slope < 0, -1.0, 1.0)
    return axis * flip[:, None], np.maximum(np.abs(slope), 1e-6)


def _harmonic_axes(trans: np.ndarray, weight: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``(m, k, 3)`` axis estimates of revolute joints (unit scale assumed) from positions alone: a
    weighted regression of ``trans (m, 3, n)`` on ``(1, cos theta_i, sin theta_i)`` of every column
    ``theta (m, k, n)``; a rotation by ``theta`` about ``u`` moves a point by ``cos theta v + sin theta
    u x v``, so the two coefficient vectors ``a, b`` of column ``i`` give ``u ~ a x b`` (exact for the
    joint next to ``a``, an average over the others' motion for the rest: a start, not a fit)."""
    m, k, n = theta.shape
    features = np.concatenate([np.ones((m, 1, n)), np.cos(theta), np.sin(theta)], axis=1)  # (m, 1 + 2k, n)
    fw = features * weight[:, None, :]
    gram = fw @ np.swapaxes(features, 1, 2)
    gram = gram + 1e-10 * np.trace(gram, axis1=1, axis2=2)[:, None, None] * np.eye(1 + 2 * k)
    coef = np.linalg.solve(gram, fw @ np.swapaxes(trans, 1, 2))  # (m, 1 + 2k, 3)
    axes = _cross(coef[:, 1:1 + k], coef[:, 1 + k:])
    norm = np.linalg.norm(axes, axis=-1, keepdims=True)
    return np.where(norm > 1e-12, axes / np.maximum(norm, 1e-300), np.array([0.0, 0.0, 1.0]))


def _translation_start(kinds: tuple[JointKind, ...], theta: np.ndarray, trans: np.ndarray, weight: np.ndarray,
                       order: np.ndarray) -> _State:
    """A start in chain `order` for translation-only models, from ``b``'s positions ``trans (m, 3, n)``
    and displacements ``theta (m, k, n)`` per action column: one revolute joint by its circle
    (`_circle_axis`), several by `_harmonic_axes` (unit scales); prismatic joints and every point
    and offset by `_init_translation`'s linear solve. The home rotation is the identity (not a
    parameter)."""
    m, k, _ = theta.shape
    th = np.ascontiguousarray(theta[:, order]) if k else theta
    revolute = np.broadcast_to(np.array([kinds[int(c)] is JointKind.REVOLUTE for c in order], dtype=bool), (m, k))
    axes = np.zeros((m, k, 3))
    scales = np.ones((m, k))
    if k == 1 and revolute[0, 0]:
        axis, scale = _circle_axis(trans, weight, th[:, 0])
        axes[:, 0], scales[:, 0] = axis, scale
    elif k and revolute[0].any():
        cols = np.flatnonzero(revolute[0])
        axes[:, cols] = _harmonic_axes(trans, weight, th[:, cols])
    return _init_translation(np.tile(np.eye(3), (m, 1, 1)), axes, np.ascontiguousarray(revolute), scales, th, trans,
                             weight)


def _init_long_chain(kinds: tuple[JointKind, ...], theta: np.ndarray, rot: np.ndarray, trans: np.ndarray,
                     weight: np.ndarray, order: np.ndarray) -> _State:
    """A start for a chain of three or more joints in chain `order`, from rotations ``(m, 9, n)``: a
    weighted regression of the rotation entries on ``(1, cos theta_c, sin theta_c)`` of every revolute
    column (unit scales assumed). With the other joints averaged out, ``E[R | theta] = X Rot(u, theta) Y``
    (``X`` the average of the joints before, ``Y`` of those after, times the home rotation): the cosine
    and sine terms ``X (I - u u^T) Y`` and ``X [u]x Y`` share the left null vector ``X^-T u`` (``u``
    itself for the first joint, close to it for the others: ``X`` is a rotation shrunk towards its
    axis), and the skew part of their product ``[u]x`` gives the sign. The home rotation is the
    chordal mean of the rotations with the joints turned back; points and offsets by
    `_init_translation`. A start, not a fit."""
    m, k, n = theta.shape
    th = np.ascontiguousarray(theta[:, order])
    revolute = np.broadcast_to(np.array([kinds[int(c)] is JointKind.REVOLUTE for c in order], dtype=bool), (m, k))
    axes = _harmonic_rotation_axes(th, rot, weight, revolute[0])
    turned = np.tile(np.eye(3), (m, n, 1, 1))
    for i in range(k):
        if revolute[0, i]:
            turned = turned @ _rotation_about(axes[:, i], th[:, i])
    total = np.einsum("mnji,mjkn,mn->mik", turned, rot.reshape(m, 3, 3, n), weight)
    home_rot = project_to_rotation(total + 1e-300 * np.eye(3))
    return _init_translation(home_rot, axes, np.ascontiguousarray(revolute), np.ones((m, k)), th, trans, weight)


def _harmonic_rotation_axes(th: np.ndarray, rot: np.ndarray, weight: np.ndarray, revolute: np.ndarray) -> np.ndarray:
    """``(m, k, 3)`` axis estimates of the revolute joints (``revolute (k,)``; zero for the others)
    from rotations ``(m, 9, n)`` and displacements ``th (m, k, n)``, unit scales: the regression of
    `_init_long_chain`."""
    m, k, n = th.shape
    cols = np.flatnonzero(revolute)
    axes = np.zeros((m, k, 3))
    if cols.size:
        r = cols.size
        features = np.concatenate([np.ones((m, 1, n)), np.cos(th[:, cols]), np.sin(th[:, cols])], axis=1)
        fw = features * weight[:, None, :]
        gram = fw @ np.swapaxes(features, 1, 2)
        gram = gram + 1e-10 * np.trace(gram, axis1=1, axis2=2)[:, None, None] * np.eye(1 + 2 * r)
        coef = np.linalg.solve(gram, fw @ np.swapaxes(rot, 1, 2)).reshape(m, 1 + 2 * r, 3, 3)
        for j, c in enumerate(cols):
            cos_term, sin_term = coef[:, 1 + j], coef[:, 1 + r + j]
            left, _, _ = np.linalg.svd(np.concatenate([cos_term, sin_term], axis=2))
            u = left[:, :, 2]
            product = sin_term @ np.swapaxes(cos_term, 1, 2)
            vee = 0.5 * np.stack([product[:, 2, 1] - product[:, 1, 2], product[:, 0, 2] - product[:, 2, 0],
                                  product[:, 1, 0] - product[:, 0, 1]], axis=1)
            sign = np.sign(np.einsum("mi,mi->m", u, vee))
            axes[:, c] = u * np.where(sign == 0, 1.0, sign)[:, None]
    return axes


def _merge_states(a: _State, b: _State, use_b: np.ndarray) -> _State:
    """State ``b`` where ``use_b (m,)``, else ``a``."""
    pick = [np.where(use_b.reshape(-1, *([1] * (getattr(a, f).ndim - 1))), getattr(b, f), getattr(a, f))
            for f in ("home_rot", "home_trans", "frame_rot", "frame_origin", "scale")]
    return _State(*pick)


# ---------------------------------------------------------------------------------------------
# the fit


def fit_kinematic(X: Any, Z: Any, *, kinds: Sequence[JointKind | str], sigma_t: float, sigma_r: float,
                  mask: Any = None, weights: Any = None, loss: RobustLoss | str = RobustLoss.SOFT_L1,
                  f_scale: float = 2.0, min_rows: int | None = None, init: KinematicFit | None = None,
                  max_iterations: int = 50, tolerance: float = 1e-4, translation_only: Any = False) -> KinematicFit:
    """Fit ``m`` kinematic local models of one kind tuple by robust Levenberg-Marquardt.

    ``X``: ``(n, k)`` commands of the action subset at the training steps, shared by all models,
    or ``(m, n, k)`` per model (to fit many subsets of one kind tuple in one batch). ``Z``:
    ``(m, n, 4, 4)`` observed ``a_from_b`` of each model (pair of parts); entries off ``mask``
    ``(m, n)`` are ignored and may be NaN. ``kinds``: the joint kind of each action column (``()``
    is the rigid model). ``sigma_t`` (m) and ``sigma_r`` (rad): per-axis noise of a relative pose,
    the residuals' scale. ``weights``: optional ``(m, n)`` non-negative per-sample weights (e.g. the
    inverse variance ratio of an observation). ``loss``/``f_scale``: the robust loss and where it
    bends (`RobustLoss`). ``min_rows``: rows a model needs
    (default: ``ceil(n_params / 6) + 1``, i.e. more residuals than parameters plus one sample).
    ``init``: a previous fit of the same kinds (``m`` or 1 models) to start from; its chain
    order and reference are kept (the online monitor's refit after one more sample).
    ``translation_only``: True, or ``(m,)`` flags, for models of a part whose orientation was not
    observed: only ``b``'s origin counts (3 residuals per sample), the home rotation is not a
    parameter, the rotations of ``Z`` are ignored (may be NaN) and the model predicts the identity
    rotation. Their starts come from the positions: one revolute joint from the circle its origin
    runs on, several from a harmonic regression that assumes commands in radians.

    Initialisation: rigid, the chordal mean rotation and the mean translation; revolute, the axis
    from the relative rotations to their chordal mean, the scale by regressing their unwrapped
    angles on the command, the centre by the linear circle fit ``t_i = (I - R_i) c + R_i t_home``;
    prismatic, the direction and scale by regressing the translations on the command; two joints,
    both orders: a revolute+prismatic chain takes the revolute joint's rotation fit and solves the
    translations linearly for each order; two revolute joints, both axes from the invariant
    ``u^T R_i e = const`` (a 10x10 eigenproblem, no scale assumed) and the scales from the angles
    it then exposes (`_init_revolute_pair`); two prismatic joints commute (one order). Both orders are refined in one batch and the lower robust
    cost is kept. Two revolute joints get two more starts that do not need both to move the pair
    (`_init_revolute_peeled`); a start far behind its model's best stops early.
    """
    kind_tuple = _parse_kinds(kinds)
    obj = _objective(sigma_t, sigma_r, loss, f_scale)
    z_in, tonly = _translation_targets(Z, translation_only)
    x, z, mask_arr, base_weight = _validate(X, z_in, mask, weights, len(kind_tuple))
    if max_iterations < 0 or not (tolerance > 0):
        raise KinematicInputError(f"max_iterations must be >= 0 and tolerance > 0; got {max_iterations}, {tolerance}")
    return _fit(x, z, mask_arr, base_weight, kind_tuple, obj, min_rows=min_rows, init=init,
                max_iterations=max_iterations, tolerance=tolerance, translation_only=tonly)


def _translation_targets(Z: Any, translation_only: Any) -> tuple[Any, np.ndarray | None]:
    """``Z`` with the rotations of translation-only models set to the identity (they may be NaN: not
    observed), and the per-model flags ``(m,)`` (None: no model is translation-only)."""
    flags = np.asarray(translation_only, dtype=bool)
    if not flags.any():
        return Z, None
    try:
        z = np.array(Z, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise KinematicInputError(f"Z must be a numeric array ({exc})") from None
    if z.ndim != 4 or z.shape[2:] != (4, 4):
        raise KinematicInputError(f"Z must be (m, n, 4, 4) transforms a_from_b; got shape {z.shape}")
    tonly = np.broadcast_to(flags, (z.shape[0],)).copy() if flags.ndim <= 1 and flags.size in (1, z.shape[0]) \
        else None
    if tonly is None:
        raise KinematicInputError(f"translation_only must be a bool or ({z.shape[0]},) flags; got shape {flags.shape}")
    z[tonly, :, :3, :3] = np.eye(3)
    return z, tonly


def _fit(x: np.ndarray, z: np.ndarray, mask_arr: np.ndarray, base_weight: np.ndarray, kind_tuple: tuple[JointKind, ...],
         obj: _Objective, *, min_rows: int | None, init: KinematicFit | None, max_iterations: int, tolerance: float,
         preset: Sequence[str] | None = None, rigid_fit: KinematicFit | None = None,
         translation_only: np.ndarray | None = None) -> KinematicFit:
    """`fit_kinematic` on validated arrays (``x (m, n, k)``); ``preset``: reasons that mark models
    not usable before fitting (they get their rigid mean only); ``rigid_fit``: the rigid models of
    the same ``m`` pairs and rows, to take a fallback from instead of fitting it again;
    ``translation_only (m,)``: models fitted to ``b``'s origin alone (`fit_kinematic`)."""
    k = len(kind_tuple)
    m, n = mask_arr.shape
    p = n_params(kind_tuple)
    tonly = np.zeros(m, dtype=bool) if translation_only is None else np.asarray(translation_only, dtype=bool)
    per_row = np.where(tonly, 3, 6)
    p_model = p - 3 * tonly  # a translation-only model has no home rotation
    if min_rows is None:
        need = np.where(tonly, rows_needed(kind_tuple, translation_only=True), rows_needed(kind_tuple))
    else:
        need = np.full(m, int(min_rows))
    # [R | t] entries row-major with samples last (m, 12, n); unseen rows (and a translation-only
    # model's rotations) become the identity
    z = np.where(tonly[:, None, None, None] & (np.arange(4) < 3)[:, None] & (np.arange(4) < 3)[None, :],
                 np.eye(4), z) if tonly.any() else z
    observed = np.ascontiguousarray(np.swapaxes(np.where(mask_arr[..., None, None], z, np.eye(4))[..., :3, :]
                                                .reshape(m, n, 12), 1, 2))
    rot_obs = np.ascontiguousarray(observed[:, _ROTATION_ROWS])
    trans_obs = np.ascontiguousarray(observed[:, _TRANSLATION_ROWS])
    target = observed * np.tile(_output_whitening(obj), 3)[:, None]
    used = base_weight > 0
    n_rows = used.sum(1)
    reasons = [""] * m if preset is None else list(preset)
    for i in np.flatnonzero(n_rows < need):
        reasons[i] = f"{n_rows[i]} rows, a {p_model[i]}-parameter model needs at least {need[i]}"
    if k:
        lo = np.where(used[..., None], x, np.inf).min(1)
        hi = np.where(used[..., None], x, -np.inf).max(1)
        span = hi - lo
        for i, c in zip(*np.nonzero(span <= 1e-9 * np.maximum(1.0, np.abs(np.where(np.isfinite(lo), lo, 0.0))))):
            if not reasons[i] and n_rows[i]:
                reasons[i] = f"action column {c} is constant on the model's rows"
    if init is not None:
        reference = _warm_reference(init, kind_tuple, m)
    else:
        total = np.maximum(base_weight.sum(1), 1e-300)
        reference = np.einsum("mn,mnk->mk", base_weight, x) / total[:, None] if k else np.zeros((m, 0))
    theta_cols = x - reference[:, None, :]
    fit_models = np.array([not r for r in reasons], dtype=bool)
    idx = np.flatnonzero(fit_models)
    revolute_cols = np.array([kd is JointKind.REVOLUTE for kd in kind_tuple], dtype=bool)

    state = _State(np.tile(np.eye(3), (m, 1, 1)), np.zeros((m, 3)), np.tile(np.eye(3), (m, k, 1, 1)),
                   np.zeros((m, k, 3)), np.zeros((m, k)))
    order = np.tile(np.arange(k), (m, 1))
    hessian = np.zeros((m, HOME_SLOTS + JOINT_SLOTS * k, HOME_SLOTS + JOINT_SLOTS * k))
    cost = np.full(m, np.nan)
    irls_chi2 = np.zeros(m)
    converged = np.zeros(m, dtype=bool)
    iterations = np.zeros(m, dtype=np.int64)
    z2, angle, distance = np.zeros((m, n)), np.zeros((m, n)), np.zeros((m, n))  # per-sample errors at the end
    with single_blas_thread():
        if idx.size:
            starts: list[tuple[_State, np.ndarray | None]]
            if init is not None:
                starts = [(_warm_state(init, m).take(idx), None)]
            else:
                th_idx = np.ascontiguousarray(np.swapaxes(theta_cols[idx], 1, 2))
                starts = list(_initial_states(kind_tuple, th_idx, rot_obs[idx], trans_obs[idx], base_weight[idx]))
                if tonly[idx].any():  # rotations say nothing there: start those from the translations
                    merged: list[tuple[_State, np.ndarray | None]] = []
                    for state0, order0 in starts:
                        assert order0 is not None
                        merged.append((_merge_states(state0, _translation_start(
                            kind_tuple, th_idx, trans_obs[idx], base_weight[idx], order0), tonly[idx]), order0))
                    starts = merged
            states, orders, owners = [], [], []
            for start, start_order in starts:
                states.append(start)
                if start_order is None:
                    orders.append(_warm_order(init, m)[idx])
                else:
                    orders.append(np.tile(start_order, (idx.size, 1)))
                owners.append(idx)
            batch = _State.concatenate(states)
            batch_order = np.concatenate(orders)
            owner = np.concatenate(owners)
            theta = np.take_along_axis(theta_cols[owner], batch_order[:, None, :], axis=2)
            data = _Data(np.ascontiguousarray(np.swapaxes(theta, 1, 2)), revolute_cols[batch_order], target[owner],
                         base_weight[owner], tonly[owner])
            sol = _levenberg_marquardt(batch, data, obj, max_iterations=max_iterations, tolerance=tolerance,
                                       owner=owner if len(starts) > 1 else None)
            best = _best_per_owner(owner, sol.cost, m)
            keep = best[idx]
            state.assign(idx, sol.state.take(keep))
            order[idx] = batch_order[keep]
            hessian[idx], cost[idx], irls_chi2[idx] = sol.hessian[keep], sol.cost[keep], sol.irls_chi2[keep]
            converged[idx], iterations[idx] = sol.converged[keep], sol.iterations[keep]
            z2[idx], angle[idx], distance[idx] = sol.z2[keep], sol.angle[keep], sol.distance[keep]
        fitted_cost = cost.copy()
        revolute = revolute_cols[order] if k else np.zeros((m, 0), dtype=bool)
        dof = np.maximum(per_row * n_rows - p_model, 1)
        factor = irls_chi2 / dof
        covariance, rank_ok = _covariance(hessian, factor, _inactive_slots(revolute, tonly))
        joint_reasons = _joint_degeneracy(covariance, state.scale, order) if k else [""] * m
        diverged = ~np.isfinite(cost) | ~np.isfinite(state.scale).all(1)
        for i in idx:
            if diverged[i]:
                reasons[i] = "the fit diverged"
            elif not rank_ok[i]:
                reasons[i] = "degenerate: the rows do not determine every parameter (axis or motion unobservable)"
            else:
                reasons[i] = joint_reasons[i]
        unusable = np.array([bool(r) for r in reasons], dtype=bool)
        fallback = np.flatnonzero(unusable & (n_rows > 0))
        if fallback.size and rigid_fit is not None:
            state.home_rot[fallback] = rigid_fit.home[fallback, :3, :3]
            state.home_trans[fallback] = rigid_fit.home[fallback, :3, 3]
            covariance[fallback] = 0.0
            covariance[fallback, :HOME_SLOTS, :HOME_SLOTS] = rigid_fit.covariance[fallback]
            cost[fallback], converged[fallback] = rigid_fit.cost[fallback], rigid_fit.converged[fallback]
            iterations[fallback] = rigid_fit.iterations[fallback]
        elif fallback.size:
            rigid = _levenberg_marquardt(
                _init_rigid(rot_obs[fallback], trans_obs[fallback], base_weight[fallback]),
                _Data(np.zeros((fallback.size, 0, n)), np.zeros((fallback.size, 0), dtype=bool), target[fallback],
                      base_weight[fallback], tonly[fallback]), obj, max_iterations=max_iterations, tolerance=tolerance)
            state.home_rot[fallback] = rigid.state.home_rot
            state.home_trans[fallback] = rigid.state.home_trans
            rigid_cov, _ = _covariance(rigid.hessian, rigid.irls_chi2 / np.maximum(
                per_row[fallback] * n_rows[fallback] - p_model[fallback] + (p - HOME_SLOTS), 1),
                _inactive_slots(np.zeros((fallback.size, 0), dtype=bool), tonly[fallback]))
            covariance[fallback] = 0.0
            covariance[fallback, :HOME_SLOTS, :HOME_SLOTS] = rigid_cov
            cost[fallback], converged[fallback], iterations[fallback] = rigid.cost, rigid.converged, rigid.iterations
            z2[fallback], angle[fallback], distance[fallback] = rigid.z2, rigid.angle, rigid.distance
        state.scale[unusable] = 0.0
        empty = unusable & (n_rows == 0)
        cost[empty] = 0.0
    chi2 = (base_weight * z2).sum(1)
    sig_t = _robust_sigma(distance, used)
    sig_r = _robust_sigma(angle, used)
    if rigid_fit is not None and fallback.size:
        chi2[fallback] = rigid_fit.chi2[fallback]
        sig_t[fallback] = rigid_fit.residual_sigma_t[fallback]
        sig_r[fallback] = rigid_fit.residual_sigma_r[fallback]
    log_lik = -cost - 0.5 * n_rows * (3 * math.log(2 * math.pi * obj.sigma_t**2)
                                      + np.where(tonly, 0.0, 3 * math.log(2 * math.pi * obj.sigma_r**2)))
    frames = _homogeneous(state.frame_rot, state.frame_origin)
    return KinematicFit(kinds=kind_tuple, order=order, reference=reference, home=_homogeneous(state.home_rot,
                                                                                             state.home_trans),
                        joint_frames=frames, scales=state.scale, covariance=covariance, n_params=p,
                        usable=~unusable, reasons=tuple(reasons), converged=converged, iterations=iterations,
                        n_rows=n_rows, cost=cost, fitted_cost=fitted_cost, chi2=chi2, log_likelihood=log_lik, residual_sigma_t=sig_t,
                        residual_sigma_r=sig_r, sigma_t=obj.sigma_t, sigma_r=obj.sigma_r, loss=obj.loss,
                        f_scale=obj.f_scale, translation_only=tonly if tonly.any() else None)


@dataclass(frozen=True)
class SubsetFits:
    """Kinematic local models of every requested action subset of one candidate set (`fit_subsets`)."""

    fits: dict[tuple[int, ...], KinematicFit]
    """Per action subset (action columns, ascending), the ``m`` models of the candidate pairs."""
    kinds: dict[int, JointKind]
    """The joint kind decided (or given) for each action column that occurs in a subset."""
    moves: np.ndarray
    """``(J, m)`` bool: action column ``j`` moves pair ``i`` (`fit_subsets` says how this is decided)."""


def fit_subsets(actions: Any, Z: Any, *, subsets: Sequence[Sequence[int]], sigma_t: float, sigma_r: float,
                mask: Any = None, weights: Any = None, loss: RobustLoss | str = RobustLoss.SOFT_L1,
                f_scale: float = 2.0, kinds: Mapping[int, JointKind | str] | None = None, relevance: float = 10.0,
                max_iterations: int = 50, tolerance: float = 1e-4, translation_only: Any = False) -> SubsetFits:
    """Fit the models of every action subset (sizes 0 to `MAX_CHAIN_JOINTS`) of ``m`` candidate pairs, batched.

    ``actions (n, J)``: all commands; ``Z (m, n, 4, 4)``, ``mask``, ``weights``, ``loss``, ``sigma_*``
    as in `fit_kinematic`; ``subsets``: tuples of action columns. The work is cut by two decisions:

    - each joint has one kind for every pair: its single-action models are fitted as revolute and
      as prismatic (all pairs and joints in one batch per kind) and `decide_joint_kind` picks the
      lower summed BIC over the pairs that joint moves alone by the first-order test below, unless
      ``kinds`` gives it;
    - a model of two or more actions is fitted only for pairs that all its joints move (``moves``). A pair
      that a single-joint model explains to within the noise (robust residual sigmas below three
      times the given ones) is moved by that joint alone, unless another joint's first-order effect
      on what that joint's model leaves (the residual transforms) exceeds ``relevance``: at a high
      noise three sigmas hide a joint (an xArm6's forearm behind its elbow at the paper's noise);
      otherwise a joint moves it if the F
      statistic of its first-order effect (`_motion_statistics`: a linear regression of the pair's
      whitened 12-vector on ``(cos q, sin q, q)`` of every command, tested per command and entry)
      exceeds ``relevance``. The
      other two-action models are not usable ("action j does not move the pair") and predict their
      rigid mean: such a pair is explained by a smaller subset, a candidate of its own. Erring
      towards "moves" costs time, not models.

    The chains of all subsets of one kind tuple are fitted in one batch (commands per
    model). ``translation_only``: as in `fit_kinematic` (per pair). Raises `KinematicInputError` for a
    subset of more than two actions."""
    obj = _objective(sigma_t, sigma_r, loss, f_scale)
    try:
        a = np.asarray(actions, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise KinematicInputError(f"actions must be a numeric array ({exc})") from None
    if a.ndim != 2:
        raise KinematicInputError(f"actions must be (n, J) commands; got shape {a.shape}")
    n_joints = a.shape[1]
    wanted = []
    for subset in subsets:
        cols = tuple(sorted(int(c) for c in subset))
        if len(set(cols)) != len(cols) or any(not 0 <= c < n_joints for c in cols):
            raise KinematicInputError(f"subset {tuple(subset)} must hold distinct action columns in 0..{n_joints - 1}")
        if len(cols) > MAX_CHAIN_JOINTS:
            raise KinematicInputError(f"subset {cols} has {len(cols)} actions; fit_subsets fits subsets of at most "
                                      f"{MAX_CHAIN_JOINTS}")
        wanted.append(cols)
    z_in, tonly_in = _translation_targets(Z, translation_only)
    _, z, mask_arr, base_weight = _validate(a[:, :0], z_in, mask, weights, 0)
    m, n = mask_arr.shape
    tonly = np.zeros(m, dtype=bool) if tonly_in is None else tonly_in
    settings = {"min_rows": None, "init": None, "max_iterations": max_iterations, "tolerance": tolerance}

    rigid: KinematicFit | None = None

    def batch(cols_per_model: Sequence[tuple[int, ...]], model_of: np.ndarray, kind_tuple: tuple[JointKind, ...],
              preset: list[str] | None = None) -> KinematicFit:
        x = np.stack([a[:, list(c)] for c in cols_per_model]) if kind_tuple else np.zeros((len(model_of), n, 0))
        fallback = None if rigid is None else select(rigid, model_of)
        return _fit(x, z[model_of], mask_arr[model_of], base_weight[model_of], kind_tuple, obj, preset=preset,
                    rigid_fit=fallback, translation_only=tonly[model_of], **settings)  # type: ignore[arg-type]

    everyone = np.arange(m)
    rigid = batch([()] * m, everyone, ())
    joints = sorted({c for cols in wanted for c in cols})
    given = {int(j): JointKind(kd) for j, kd in (kinds or {}).items()}
    singles: dict[int, KinematicFit] = {}
    decided: dict[int, JointKind] = {}
    moves = np.zeros((n_joints, m), dtype=bool)
    explained = np.zeros((n_joints, m), dtype=bool)
    if joints:
        # which commands move each pair, from a linear test that needs no fit: a joint's kind is decided
        # on the pairs it moves alone (a pair moved by two joints can be fitted as well by the wrong kind)
        moves = _motion_statistics(a, z, base_weight, obj, tonly) > relevance
        model_of = np.tile(everyone, len(joints))
        single_cols = [(j,) for j in joints for _ in range(m)]
        per_kind = {}
        for kind in JointKind:
            if any(given.get(j, kind) is kind for j in joints):
                per_kind[kind] = batch(single_cols, model_of, (kind,))
        for pos, j in enumerate(joints):
            part = np.arange(pos * m, (pos + 1) * m)
            options = {kind: select(fit, part) for kind, fit in per_kind.items()}
            if j in given:
                decided[j] = given[j]
            else:
                only_j = moves[j] & ~np.delete(moves, j, axis=0).any(axis=0)
                decided[j] = decide_joint_kind(options[JointKind.REVOLUTE], options[JointKind.PRISMATIC],
                                               pairs=only_j)
            singles[j] = options[decided[j]]
            explained[j] = explains(singles[j], 3.0)
        moves[[j for j in range(n_joints) if j not in decided]] = False
    # a pair that one joint explains to within the noise is moved by that joint alone, unless another
    # joint explains what that joint's model leaves (at a high noise "within the noise" is loose)
    alone = explained.any(0)
    if alone.any():
        first = np.argmax(explained, axis=0)  # (m,) the first joint that explains each pair
        strong = moves.copy()
        for j in np.unique(first[alone]):
            who = np.flatnonzero(alone & (first == j))
            left = np.linalg.inv(predict(singles[j], a[:, [j]], models=who)) @ z[who]  # what j leaves
            rest = _motion_statistics(a, left, base_weight[who], obj, tonly[who]) > relevance
            strong[:, who] = (strong[:, who] & rest) | explained[:, who]
        moves[:, alone] = strong[:, alone]
    out: dict[tuple[int, ...], KinematicFit] = {}
    pairs = [cols for cols in dict.fromkeys(wanted) if len(cols) >= 2]
    for kind_tuple in dict.fromkeys(tuple(decided[c] for c in cols) for cols in pairs):
        group = [cols for cols in pairs if tuple(decided[c] for c in cols) == kind_tuple]
        preset = []
        for cols in group:
            for i in range(m):
                still = [c for c in cols if not moves[c, i]]
                preset.append(f"action column {still[0]} does not move the pair (not fitted: {_NOT_MOVED})"
                              if still else "")
        fit = batch([cols for cols in group for _ in range(m)], np.tile(everyone, len(group)), kind_tuple, preset)
        for g, cols in enumerate(group):
            out[cols] = select(fit, np.arange(g * m, (g + 1) * m))
    for cols in wanted:
        if not cols:
            out[cols] = rigid
        elif len(cols) == 1:
            out[cols] = singles[cols[0]]
    return SubsetFits(fits={cols: out[cols] for cols in dict.fromkeys(wanted)}, kinds=decided, moves=moves)


def _motion_statistics(actions: np.ndarray, z: np.ndarray, weight: np.ndarray, obj: _Objective,
                       translation_only: np.ndarray | None = None) -> np.ndarray:
    """``(J, m)`` evidence that command ``j`` moves pair ``i``: the largest over the 12 whitened
    entries of ``Z (m, n, 4, 4)`` of the partial F statistic of ``j``'s first-order features
    ``(cos q_j, sin q_j, q_j)`` in a weighted linear regression on those of all commands (3 and
    ``rows - 1 - 3 J`` degrees of freedom). Linear, so it does not depend on a nonlinear fit
    converging; the other commands' first-order motion is regressed out, so a joint shows even
    when another one moves the pair far more."""
    m, n = weight.shape
    n_cmd = actions.shape[1]
    y = np.swapaxes(np.where(weight[..., None, None] > 0, z, np.eye(4))[..., :3, :].reshape(m, n, 12), 1, 2)
    y = y * np.tile(_output_whitening(obj), 3)[:, None]  # (m, 12, n)
    features = np.concatenate([np.ones((1, n)), np.cos(actions.T), np.sin(actions.T), actions.T])  # (1 + 3J, n)
    width = features.shape[0]
    fw = features[None] * weight[:, None, :]
    gram = fw @ features.T
    gram = gram + 1e-10 * np.trace(gram, axis1=1, axis2=2)[:, None, None] / width * np.eye(width)
    rhs = fw @ np.swapaxes(y, 1, 2)  # (m, F, 12)
    inverse = np.linalg.inv(gram)
    coef = inverse @ rhs
    rss = np.maximum(np.einsum("mn,mon->mo", weight, y * y) - np.einsum("mfo,mfo->mo", rhs, coef), 1e-300)  # (m, 12)
    dof = np.maximum((weight > 0).sum(1) - width, 1)
    out = np.zeros((n_cmd, m))
    for j in range(n_cmd):
        block = np.array([1 + j, 1 + n_cmd + j, 1 + 2 * n_cmd + j])
        c = coef[:, block]  # (m, 3, 12)
        wald = np.einsum("mfo,mfg,mgo->mo", c, np.linalg.inv(inverse[:, block][:, :, block]), c)
        f_stat = (wald / 3.0) / (rss / dof[:, None])
        if translation_only is not None and translation_only.any():  # constant rotation entries: round-off
            f_stat = np.where(translation_only[:, None] & (_ROTATION_ENTRIES > 0), 0.0, f_stat)
        out[j] = np.max(f_stat, axis=1)
    return np.where((weight > 0).sum(1) > width, out, np.inf)  # too few rows to tell: assume it moves


def moving_actions(actions: Any, Z: Any, *, mask: Any = None, translation_only: Any = False,
                   relevance: float = 10.0, floor: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
    """``(J, m)`` bool: command ``j`` moves pair ``i``, and ``(m,)`` bool: the data decide it (a pair
    with fewer rows than twice the first-order features is undecided), from the data alone (no fit,
    no noise level):
    the partial F statistic of every feature of ``j`` in a linear regression of the pair's ``[R | t]``
    entries on ``(cos q, sin q, q)`` of every command and the products of the cosines and sines of
    every two (`_interaction_statistics`; first order only, `_motion_statistics`, where the rows are
    fewer than twice the features) exceeds ``relevance``, and the pair moves by more than ``floor``
    (m, or rad-like rotation entries; round-off of noise-free data is not motion). The products
    matter: the first-order features of a joint deep in a chain of wide motions explain little of
    it (a hand behind four joints: F 14 to 16 for its inner joints, 140 to 220 with the products).
    ``actions (n, J)``, ``Z (m, n, 4, 4)``, ``mask (m, n)``, ``translation_only (m,)`` as in
    `fit_subsets`."""
    a = np.asarray(actions, dtype=np.float64)
    z_in, tonly = _translation_targets(Z, translation_only)
    _, z, mask_arr, weight = _validate(a[:, :0], z_in, mask, None, 0)
    m, n = mask_arr.shape
    if m == 0:
        return np.zeros((a.shape[1], 0), dtype=bool), np.zeros(0, dtype=bool)
    unit = _Objective(1.0 / math.sqrt(2.0), 1.0, RobustLoss.LINEAR, 1.0)  # whitening 1 for every entry
    n_cmd = a.shape[1]
    rows = (weight > 0).sum(1)
    rich = rows >= 2 * (1 + 3 * n_cmd + 2 * n_cmd * (n_cmd - 1))
    decided = rows >= 2 * (1 + 3 * n_cmd)
    f_stat = np.zeros((n_cmd, m))
    for use, statistic in ((rich, _interaction_statistics), (decided & ~rich, None)):
        if use.any():
            t = None if tonly is None else tonly[use]
            f_stat[:, use] = statistic(a, z[use], weight[use], t) if statistic is not None else \
                _motion_statistics(a, z[use], weight[use], unit, t)
    y = np.swapaxes(np.where(weight[..., None, None] > 0, z, np.eye(4))[..., :3, :].reshape(m, n, 12), 1, 2)
    spread = np.sqrt(np.maximum(np.einsum("mn,mon->mo", weight, (y - (y @ weight[..., None]) /
                                                                 np.maximum(weight.sum(1), 1)[:, None, None]) ** 2)
                                / np.maximum(weight.sum(1), 1)[:, None], 0.0)).max(axis=1)  # (m,)
    return (f_stat > relevance) & (spread > floor)[None, :] & decided[None, :], decided


def _interaction_statistics(actions: np.ndarray, z: np.ndarray, weight: np.ndarray,
                            translation_only: np.ndarray | None) -> np.ndarray:
    """``(J, m)`` largest over the 12 entries of ``Z (m, n, 4, 4)`` of the partial F statistic of
    all features that involve command ``j`` (its ``cos, sin, q`` and its products ``cos cos, cos sin,
    sin cos, sin sin`` with every other command) in a weighted linear regression on all of them."""
    m, n = weight.shape
    n_cmd = actions.shape[1]
    y = np.swapaxes(np.where(weight[..., None, None] > 0, z, np.eye(4))[..., :3, :].reshape(m, n, 12), 1, 2)
    cos, sin = np.cos(actions.T), np.sin(actions.T)
    features: list[np.ndarray] = [np.ones(n)]
    owners: list[tuple[int, ...]] = [()]
    for j in range(n_cmd):
        features += [cos[j], sin[j], actions[:, j]]
        owners += [(j,)] * 3
    for i in range(n_cmd):
        for j in range(i + 1, n_cmd):
            features += [cos[i] * cos[j], cos[i] * sin[j], sin[i] * cos[j], sin[i] * sin[j]]
            owners += [(i, j)] * 4
    f = np.array(features)
    width = f.shape[0]
    fw = f[None] * weight[:, None, :]
    gram = fw @ f.T
    gram = gram + 1e-10 * np.trace(gram, axis1=1, axis2=2)[:, None, None] / width * np.eye(width)
    rhs = fw @ np.swapaxes(y, 1, 2)  # (m, F, 12)
    inverse = np.linalg.inv(gram)
    coef = inverse @ rhs
    rss = np.maximum(np.einsum("mn,mon->mo", weight, y * y) - np.einsum("mfo,mfo->mo", rhs, coef), 1e-300)
    dof = np.maximum((weight > 0).sum(1) - width, 1)
    out = np.zeros((n_cmd, m))
    for j in range(n_cmd):
        block = np.array([k for k, o in enumerate(owners) if j in o])
        c = coef[:, block]
        wald = np.einsum("mfo,mfg,mgo->mo", c, np.linalg.inv(inverse[:, block][:, :, block]), c)
        f_stat = (wald / block.size) / (rss / dof[:, None])
        if translation_only is not None and translation_only.any():  # constant rotation entries: round-off
            f_stat = np.where(translation_only[:, None] & (_ROTATION_ENTRIES > 0), 0.0, f_stat)
        out[j] = np.max(f_stat, axis=1)
    return out


def _best_per_owner(owner: np.ndarray, cost: np.ndarray, m: int) -> np.ndarray:
    """``(m,)`` index into the batch of the lowest-cost start of each model (-1 if none)."""
    key = np.where(np.isfinite(cost), cost, np.inf)
    ranked = np.lexsort((np.arange(owner.size), key, owner))  # by owner, then cost, then start
    first = np.ones(ranked.size, dtype=bool)
    first[1:] = owner[ranked][1:] != owner[ranked][:-1]
    best = np.full(m, -1)
    best[owner[ranked[first]]] = ranked[first]
    return best


def _covariance(hessian: np.ndarray, factor: np.ndarray, inactive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pseudo-inverse covariance ``(m, P, P)`` (times the variance factor) and whether the active
    block had full rank, from whitened normal matrices.

    On the matrix scaled to unit diagonal (so the test does not depend on the slots' units): a
    Cholesky factorisation for the well-conditioned ones, and an eigendecomposition (dropping
    eigenvalues below ``1e-10`` of the largest) for those with a small pivot."""
    m, p, _ = hessian.shape
    active = ~inactive
    h = np.where(active[:, :, None] & active[:, None, :], hessian, 0.0)
    h = 0.5 * (h + np.swapaxes(h, 1, 2))
    d = np.sqrt(np.maximum(np.diagonal(h, axis1=1, axis2=2), 0.0))
    ok_d = d > 0
    inv_d = np.where(ok_d, 1.0 / np.where(ok_d, d, 1.0), 0.0)
    hn = h * inv_d[:, :, None] * inv_d[:, None, :]
    unused = ~(ok_d & active)
    padded = hn + np.eye(p) * (unused[:, :, None] + 1e-13)
    cov_n = np.zeros((m, p, p))
    rank_ok = np.zeros(m, dtype=bool)
    try:
        lower = np.linalg.cholesky(padded)
        pivots = np.diagonal(lower, axis1=1, axis2=2) ** 2
        good = (np.where(unused, 1.0, pivots).min(axis=1) > 1e-8) & (ok_d | inactive).all(1)
    except np.linalg.LinAlgError:
        good = np.zeros(m, dtype=bool)
    if good.any():
        cov_n[good] = np.where(unused[good, :, None] | unused[good, None, :], 0.0, np.linalg.inv(padded[good]))
        rank_ok[good] = True
    bad = np.flatnonzero(~good)
    if bad.size:
        vals, vecs = np.linalg.eigh(hn[bad])
        top = np.maximum(vals[:, -1:], 1e-300)
        keep = vals > _RANK_RTOL * top
        inv_vals = np.where(keep, 1.0 / np.where(keep, vals, 1.0), 0.0)
        cov_n[bad] = (vecs * inv_vals[:, None, :]) @ np.swapaxes(vecs, 1, 2)
        rank_ok[bad] = (keep.sum(1) >= active[bad].sum(1)) & (ok_d[bad] | inactive[bad]).all(1)
    return cov_n * inv_d[:, :, None] * inv_d[:, None, :] * factor[:, None, None], rank_ok


def _joint_degeneracy(cov: np.ndarray, scale: np.ndarray, order: np.ndarray) -> list[str]:
    """Why each fitted model's joints are not determined ("" if they are): a scale within three
    standard deviations of zero, or an axis direction uncertain by more than 0.2 rad."""
    m, k = scale.shape
    base = HOME_SLOTS + JOINT_SLOTS * np.arange(k)
    diag = np.maximum(np.diagonal(cov, axis1=1, axis2=2), 0.0)
    sd_scale = np.sqrt(diag[:, base + 4])
    sd_axis = np.sqrt(diag[:, base + 2] + diag[:, base + 3])
    still = np.abs(scale) <= 3.0 * sd_scale
    loose = sd_axis > 0.2
    out = [""] * m
    for i in np.flatnonzero((still | loose).any(1)):
        j = int(np.flatnonzero(still[i] | loose[i])[0])
        c = int(order[i, j])
        if still[i, j]:
            out[i] = (f"action column {c} does not move the pair measurably "
                      f"(scale {scale[i, j]:.3g} +- {sd_scale[i, j]:.2g})")
        else:
            out[i] = f"the axis of action column {c} is undetermined (+- {math.degrees(sd_axis[i, j]):.0f} deg)"
    return out


def _robust_sigma(norms: np.ndarray, used: np.ndarray) -> np.ndarray:
    """``(m,)`` robust per-axis sigma from the norms ``(m, n)`` of 3D errors on each model's used
    rows: their median divided by 1.5382, the median of a chi distribution with 3 degrees of freedom."""
    return _masked_median(norms, used) / _CHI3_MEDIAN


def _masked_median(values: np.ndarray, used: np.ndarray) -> np.ndarray:
    """``(m,)`` median of each row of ``values (m, n)`` over its ``used`` entries (NaN if none);
    a sort, where `numpy.nanmedian` goes through masked arrays and costs milliseconds."""
    ordered = np.sort(np.where(used, values, np.inf), axis=1)
    count = used.sum(1)
    rows = np.arange(values.shape[0])
    lo = ordered[rows, np.maximum(count - 1, 0) // 2]
    hi = ordered[rows, np.minimum(count // 2, values.shape[1] - 1)]
    return np.where(count > 0, 0.5 * (lo + hi), np.nan)


# ---------------------------------------------------------------------------------------------
# validation


def _parse_kinds(kinds: Sequence[JointKind | str]) -> tuple[JointKind, ...]:
    if isinstance(kinds, (str, JointKind)):
        raise KinematicInputError(f"kinds must be a sequence of joint kinds, one per action column; got {kinds!r} "
                                  f"(write kinds=({str(kinds)!r},) for one action)")
    out = []
    for kd in kinds:
        try:
            out.append(JointKind(kd))
        except ValueError:
            names = ", ".join(j.value for j in JointKind)
            raise KinematicInputError(f"unknown joint kind {kd!r}; expected one of {names}") from None
    return tuple(out)


def _objective(sigma_t: float, sigma_r: float, loss: RobustLoss | str, f_scale: float) -> _Objective:
    for name, value in (("sigma_t", sigma_t), ("sigma_r", sigma_r), ("f_scale", f_scale)):
        if not (isinstance(value, (int, float, np.floating)) and math.isfinite(value) and value > 0):
            raise KinematicInputError(f"{name} must be a finite positive number; got {value!r}")
    try:
        loss_kind = RobustLoss(loss)
    except ValueError:
        names = ", ".join(x.value for x in RobustLoss)
        raise KinematicInputError(f"unknown loss {loss!r}; expected one of {names}") from None
    return _Objective(float(sigma_t), float(sigma_r), loss_kind, float(f_scale))


def _validate(X: Any, Z: Any, mask: Any, weights: Any, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    try:
        z = np.asarray(Z, dtype=np.float64)
        x = np.asarray(X, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise KinematicInputError(f"X and Z must be numeric arrays ({exc})") from None
    if z.ndim != 4 or z.shape[2:] != (4, 4):
        raise KinematicInputError(f"Z must be (m, n, 4, 4) transforms a_from_b; got shape {z.shape}")
    m, n = z.shape[:2]
    if x.ndim == 1 and k == 1:
        x = x[:, None]
    if x.ndim == 2:
        if x.shape != (n, k):
            raise KinematicInputError(f"X must be ({n}, {k}) commands for Z of {n} steps and {k} kinds; "
                                      f"got shape {x.shape}")
        x = np.broadcast_to(x, (m, n, k))
    elif x.ndim != 3 or x.shape != (m, n, k):
        raise KinematicInputError(f"X must be ({n}, {k}) or ({m}, {n}, {k}) commands; got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise KinematicInputError("X has non-finite entries; commands are always known, drop those steps")
    if mask is None:
        mask_arr = np.ones((m, n), dtype=bool)
    else:
        mask_arr = np.asarray(mask)
        if mask_arr.shape != (m, n):
            raise KinematicInputError(f"mask must be ({m}, {n}) for Z of shape {z.shape}; got shape {mask_arr.shape}")
        mask_arr = mask_arr.astype(bool)
    bad = mask_arr & ~np.isfinite(z).all(axis=(2, 3))
    if bad.any():
        models = sorted({int(i) for i in np.nonzero(bad)[0]})
        raise KinematicInputError(f"Z has non-finite entries on the rows of models {models[:5]}; mask those rows out")
    if weights is None:
        w = mask_arr.astype(np.float64)
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (m, n):
            raise KinematicInputError(f"weights must be ({m}, {n}); got shape {w.shape}")
        if not np.all(np.isfinite(w[mask_arr])) or np.any(w[mask_arr] < 0):
            raise KinematicInputError("weights must be finite and >= 0 on the masked rows")
        w = np.where(mask_arr, w, 0.0)
    return x, z, mask_arr, w


def _warm_reference(init: KinematicFit, kinds: tuple[JointKind, ...], m: int) -> np.ndarray:
    if init.kinds != kinds:
        raise KinematicInputError(f"init has kinds {[k.value for k in init.kinds]}, the fit asks for "
                                  f"{[k.value for k in kinds]}")
    if init.n_models not in (1, m):
        raise KinematicInputError(f"init holds {init.n_models} models; give 1 or {m}")
    return np.broadcast_to(init.reference, (m, len(kinds))).copy()


def _warm_state(init: KinematicFit, m: int) -> _State:
    idx = np.zeros(m, dtype=np.intp) if init.n_models == 1 else np.arange(m)
    state = _state_of(init).take(idx)
    # a model that fell back to its rigid mean restarts with small moving joints
    state.scale = np.where(state.scale == 0.0, 1e-3, state.scale)
    return state


def _warm_order(init: KinematicFit | None, m: int) -> np.ndarray:
    assert init is not None
    return np.broadcast_to(init.order, (m, init.n_actions)).copy()


def _state_of(fit: KinematicFit) -> _State:
    return _State(fit.home[:, :3, :3].copy(), fit.home[:, :3, 3].copy(), fit.joint_frames[..., :3, :3].copy(),
                  fit.joint_frames[..., :3, 3].copy(), fit.scales.copy())


# ---------------------------------------------------------------------------------------------
# prediction, uncertainty, evaluation


def _model_indices(fit: KinematicFit, models: int | Sequence[int] | np.ndarray | None) -> np.ndarray:
    if models is None:
        return np.arange(fit.n_models)
    idx = np.atleast_1d(np.asarray(models))
    if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer) or np.any((idx < -fit.n_models)
                                                                           | (idx >= fit.n_models)):
        raise KinematicInputError(f"models must be indices into {fit.n_models} models; got {models!r}")
    return idx.astype(np.intp) % fit.n_models


def _chain_inputs(fit: KinematicFit, X_new: Any, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Chain displacements ``(m', q, k)`` and revolute flags ``(m', k)`` at commands ``X_new``."""
    k = fit.n_actions
    try:
        x = np.asarray(X_new, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise KinematicInputError(f"X_new must be a numeric array ({exc})") from None
    if x.ndim == 1 and k <= 1:
        x = x.reshape(-1, k)
    if x.ndim == 2 and x.shape[1] == k:
        x = np.broadcast_to(x, (idx.size, *x.shape))
    elif not (x.ndim == 3 and x.shape[0] == idx.size and x.shape[2] == k):
        raise KinematicInputError(f"X_new must be (q, {k}) commands (or ({idx.size}, q, {k})); got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise KinematicInputError("X_new has non-finite entries")
    order = fit.order[idx]
    theta = np.take_along_axis(x - fit.reference[idx][:, None, :], order[:, None, :], axis=2)
    revolute = np.array([kd is JointKind.REVOLUTE for kd in fit.kinds], dtype=bool)[order] if k else \
        np.zeros((idx.size, 0), dtype=bool)
    return theta, revolute


def predict(fit: KinematicFit, X_new: Any, *, models: int | Sequence[int] | np.ndarray | None = None) -> np.ndarray:
    """Predicted ``a_from_b`` ``(m', q, 4, 4)`` at commands ``X_new (q, k)`` (or ``(m', q, k)``).

    ``models``: indices of the models to predict with (default all; an int gives ``m' = 1``). A
    model that is not usable predicts its rigid mean."""
    idx = _model_indices(fit, models)
    theta, revolute = _chain_inputs(fit, X_new, idx)
    with single_blas_thread():
        pose = _forward(_state_of(fit).take(idx), revolute, theta).pose
    out = np.zeros((*pose.shape[:2], 4, 4))
    out[..., :3, :] = pose
    out[..., 3, 3] = 1.0
    tonly = fit.position_only[idx]
    if tonly.any():
        out[tonly, :, :3, :3] = np.eye(3)
    return out


def translation_variance(fit: KinematicFit, X_new: Any, *, models: int | Sequence[int] | np.ndarray | None = None,
                         include_noise: bool = False) -> np.ndarray:
    """Predictive variance ``(m', q)`` (m^2 per axis) of ``b``'s origin in frame ``a`` at
    ``X_new``, by the delta method from the parameter covariance: ``trace(J C J^T) / 3``; with
    ``include_noise`` plus the robust residual variance ``residual_sigma_t^2`` (a new observation)."""
    idx = _model_indices(fit, models)
    theta, revolute = _chain_inputs(fit, X_new, idx)
    with single_blas_thread():
        fwd = _forward(_state_of(fit).take(idx), revolute, theta)
        jac_t = _jacobian(fwd, revolute, theta)[..., 0:3, :]  # (m', q, 3, P)
        cov = fit.covariance[idx]
        var = np.einsum("mqip,mpr,mqir->mq", jac_t, cov, jac_t) / 3.0
    if include_noise:
        var = var + np.nan_to_num(fit.residual_sigma_t[idx])[:, None] ** 2
    return np.maximum(var, 0.0)


def heldout_errors(fit: KinematicFit, X_test: Any, Z_test: Any, *, mask: Any = None,
                   models: int | Sequence[int] | np.ndarray | None = None) -> KinematicHeldOutErrors:
    """Errors of the models at test commands ``X_test (q, k)`` against observed ``Z_test (m', q, 4, 4)``.

    ``mask (m', q)``: test samples at which each model's parts were both seen (default all).
    Means as `pipeline.gp.HeldOutErrors` (translation norm, geodesic rotation, Eq. 6 of the
    12-vectors), plus the medians over each model's samples (NaN without samples)."""
    idx = _model_indices(fit, models)
    pred = predict(fit, X_test, models=idx)
    try:
        obs = np.asarray(Z_test, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise KinematicInputError(f"Z_test must be a numeric array ({exc})") from None
    if obs.shape != pred.shape:
        raise KinematicInputError(f"Z_test must be {pred.shape} (models, test steps, 4, 4); got shape {obs.shape}")
    mk = np.ones(pred.shape[:2], dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    if mk.shape != pred.shape[:2]:
        raise KinematicInputError(f"mask must be {pred.shape[:2]}; got shape {mk.shape}")
    if not np.isfinite(obs[mk]).all():
        raise KinematicInputError("Z_test has non-finite entries on masked-in samples; mask those samples out")
    obs = np.where(mk[..., None, None], obs, pred)
    trans = np.linalg.norm(pred[..., :3, 3] - obs[..., :3, 3], axis=-1)
    rot = geodesic_angle(pred[..., :3, :3], obs[..., :3, :3])
    eq6 = np.linalg.norm(vector_from_transform(pred) - vector_from_transform(obs), axis=-1) / 12.0
    count = mk.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        def mean(v: np.ndarray) -> np.ndarray:
            return np.where(count > 0, np.where(mk, v, 0.0).sum(1) / np.maximum(count, 1), np.nan)

        def median(v: np.ndarray) -> np.ndarray:
            return _masked_median(v, mk)

        return KinematicHeldOutErrors(translation=mean(trans), rotation=mean(rot), eq6=mean(eq6), n_samples=count,
                                      median_translation=median(trans), median_rotation=median(rot))


def bic(fit: KinematicFit) -> np.ndarray:
    """``(m,)`` Bayesian information criterion ``n_params log(6 n_rows) - 2 log_likelihood`` (lower
    is better; a model that is not usable counts the rigid model's 6 parameters)."""
    count = np.where(fit.usable, fit.n_params, HOME_SLOTS)
    return count * np.log(np.maximum(6 * fit.n_rows, 1)) - 2.0 * fit.log_likelihood


def reanchor(fit: KinematicFit, X: Any, Z: Any, *, side: str, index: int = 0, iterations: int = 4) -> KinematicFit:
    """Model ``index`` of ``fit`` moved rigidly at one end to explain new rows: ``side="a"`` gives
    ``C · model(q)`` (frame ``a`` moved, e.g. a bumped camera), ``side="b"`` gives ``model(q) · C``.

    The joints' geometry is kept; only the six parameters of ``C`` are fitted, so one row already
    determines it (the full model needs ``ceil(n_params / 6) + 1``). ``C`` minimises the fit's
    whitened residuals (translations over ``sigma_t``, rotation angles over ``sigma_r``, chordal
    for small angles) in closed form: for ``side="a"`` a weighted absolute orientation (the SVD of
    ``sum (t_p - mean)(t_o - mean)^T / sigma_t^2 + sum R_p R_o^T / (2 sigma_r^2)``), for ``side="b"``
    the mean of ``R_p^T (t_o - t_p)`` and the chordal mean of ``R_p^T R_o``; reweighted
    ``iterations`` times by the fit's robust loss. ``X (n, k)``, ``Z (n, 4, 4)`` observed
    ``a_from_b``. Returns a one-model fit (its covariance, costs and counts are those of the model
    it came from, its residual sigmas those on the new rows)."""
    if side not in ("a", "b"):
        raise KinematicInputError(f"side must be 'a' or 'b'; got {side!r}")
    obs = np.asarray(Z, dtype=np.float64)
    if obs.ndim != 3 or obs.shape[1:] != (4, 4) or obs.shape[0] < 1 or not np.all(np.isfinite(obs)):
        raise KinematicInputError(f"Z must be (n >= 1, 4, 4) finite transforms a_from_b; got shape {obs.shape}")
    one = _model_indices(fit, index)
    if fit.position_only[one].any():
        raise KinematicInputError("a model of positions only has no frame to re-anchor")
    pred = predict(fit, X, models=one)[0]
    if pred.shape[0] != obs.shape[0]:
        raise KinematicInputError(f"X has {pred.shape[0]} rows and Z {obs.shape[0]}")
    obj = _objective(fit.sigma_t, fit.sigma_r, fit.loss, fit.f_scale)
    w = np.ones(obs.shape[0])
    c = np.eye(4)
    for _ in range(max(1, iterations)):
        wn = w / w.sum()
        if side == "a":
            t_p, t_o = pred[:, :3, 3], obs[:, :3, 3]
            mp, mo = wn @ t_p, wn @ t_o
            m = np.einsum("n,ni,nj->ij", w, t_p - mp, t_o - mo) / obj.sigma_t**2
            m += np.einsum("n,nij,nkj->ik", w, pred[:, :3, :3], obs[:, :3, :3]) / (2.0 * obj.sigma_r**2)
            u, _, vt = np.linalg.svd(m)
            rot = vt.T @ np.diag([1.0, 1.0, np.linalg.det(vt.T @ u.T)]) @ u.T
            c = _homogeneous(rot, mo - rot @ mp)
            moved = c @ pred
        else:
            rel = np.swapaxes(pred[:, :3, :3], 1, 2)
            t_c = wn @ np.einsum("nij,nj->ni", rel, obs[:, :3, 3] - pred[:, :3, 3])
            c = _homogeneous(project_to_rotation(np.einsum("n,nij->ij", wn, rel @ obs[:, :3, :3])), t_c)
            moved = pred @ c
        dist = np.linalg.norm(moved[:, :3, 3] - obs[:, :3, 3], axis=1)
        angle = geodesic_angle(moved[:, :3, :3], obs[:, :3, :3])
        _, w = obj.rho((dist / obj.sigma_t) ** 2 + (angle / obj.sigma_r) ** 2)
        w = np.maximum(w, 1e-12)
    home, frames = fit.home[one].copy(), fit.joint_frames[one].copy()
    if side == "a":
        home, frames = c @ home, c @ frames
    else:
        home = home @ c
    used = np.ones((1, obs.shape[0]), dtype=bool)
    return dataclasses.replace(
        select(fit, one), home=home, joint_frames=frames,
        residual_sigma_t=_robust_sigma(dist[None], used), residual_sigma_r=_robust_sigma(angle[None], used))


def explains(fit: KinematicFit, within: float) -> np.ndarray:
    """``(m,)``: usable models whose robust residual sigmas are below ``within`` times the given ones."""
    with np.errstate(invalid="ignore"):
        return fit.usable & (fit.residual_sigma_t < within * fit.sigma_t) & (fit.residual_sigma_r < within * fit.sigma_r)


def decide_joint_kind(revolute: KinematicFit, prismatic: KinematicFit, *, within: float = 3.0,
                      pairs: Any = None) -> JointKind:
    """The kind of one action's joint for every pair, from its single-action fits of the same
    models as revolute and as prismatic: revolute iff its summed `bic` is the lower one over the
    pairs that one of the kinds explains to within the noise (robust residual sigmas below
    ``within`` times the given ones: pairs moved by this joint alone). Pairs moved by other joints
    too say little about the kind (both fit badly). Without such a pair the joint is revolute: most
    joints are, and a joint always seen together with others (a positioner's first axis behind a
    full turn of its second) fits a single revolute and a single prismatic model equally badly, so
    their costs do not decide (a prismatic joint shows itself on a pair that it moves alone).
    ``pairs``: optional ``(m,)`` bool, the pairs that may decide (`fit_subsets` passes those that a
    first-order test says this joint moves and no other does: at a high noise a pair moved by two
    joints can fall within three sigmas of the wrong single kind, and swing the sum)."""
    if revolute.kinds != (JointKind.REVOLUTE,) or prismatic.kinds != (JointKind.PRISMATIC,):
        raise KinematicInputError("decide_joint_kind needs a single-revolute and a single-prismatic fit")
    if revolute.n_models != prismatic.n_models:
        raise KinematicInputError(f"the fits hold {revolute.n_models} and {prismatic.n_models} models; "
                                  "fit the same pairs with both kinds")

    alone = explains(revolute, within) | explains(prismatic, within)
    if pairs is not None:
        alone = alone & np.broadcast_to(np.asarray(pairs, dtype=bool), alone.shape)
    if not alone.any():
        return JointKind.REVOLUTE
    diff = float(np.sum((bic(revolute) - bic(prismatic))[alone]))
    return JointKind.REVOLUTE if diff <= 0.0 else JointKind.PRISMATIC


# ---------------------------------------------------------------------------------------------
# a kinematic mean with a Gaussian-process correction


@dataclass(frozen=True)
class CorrectedFit:
    """Kinematic models with a Gaussian process on their residual transform.

    ``a_from_b(q) = kinematic(q) · C(q)``, ``C`` the GP mean of the correction ``kinematic(q_i)^-1
    Z_i`` (a transform in frame b; its 12-vector as in `pipeline.gp`). Near the training data the
    correction adds what the joints do not explain (encoder and gear errors, elasticity, a
    detector's pose bias); away from it the GP reverts to its training mean, about the identity,
    so the prediction extrapolates like the kinematic model."""

    kinematic: KinematicFit
    correction: BatchFit

    @property
    def n_models(self) -> int:
        return self.kinematic.n_models


def fit_correction(fit: KinematicFit, X: Any, Z: Any, *, mask: Any = None, grid: GPGrid | None = None
                   ) -> CorrectedFit:
    """The GP correction of ``fit`` from its training data: ``X (n, k)`` commands (shared by the
    models), ``Z (m, n, 4, 4)`` observed ``a_from_b``, ``mask (m, n)`` (`pipeline.gp.fit_batch`
    with ``grid``; a grid whose noise ratios reach 1e-8 lets a dense, precise data set be
    interpolated)."""
    x = np.asarray(X, dtype=np.float64)
    if x.ndim == 1 and fit.n_actions == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[1] != fit.n_actions:
        raise KinematicInputError(f"X must be (n, {fit.n_actions}) commands shared by the models; got shape {x.shape}")
    z = np.asarray(Z, dtype=np.float64)
    if z.shape != (fit.n_models, x.shape[0], 4, 4):
        raise KinematicInputError(f"Z must be ({fit.n_models}, {x.shape[0]}, 4, 4); got shape {z.shape}")
    mk = np.ones(z.shape[:2], dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
    if mk.shape != z.shape[:2]:
        raise KinematicInputError(f"mask must be {z.shape[:2]}; got shape {mk.shape}")
    observed = np.where(mk[..., None, None], z, np.eye(4))
    correction = invert(predict(fit, x)) @ observed
    try:
        gp_fit = fit_batch(x, vector_from_transform(correction), mask=mk, grid=grid)
    except ValueError as exc:
        raise KinematicInputError(f"cannot fit the correction: {exc}") from None
    return CorrectedFit(kinematic=fit, correction=gp_fit)


def predict_corrected(model: CorrectedFit, X_new: Any, *, models: int | Sequence[int] | np.ndarray | None = None
                      ) -> np.ndarray:
    """``(m', q, 4, 4)`` ``kinematic(X_new) · C(X_new)`` at commands ``X_new (q, k)``."""
    idx = _model_indices(model.kinematic, models)
    x = np.asarray(X_new, dtype=np.float64)
    if x.ndim == 1 and model.kinematic.n_actions <= 1:
        x = x.reshape(-1, model.kinematic.n_actions)
    base = predict(model.kinematic, x, models=idx)
    correction = transform_from_vector(predict_mean(model.correction, x, models=idx))
    return base @ correction


# ---------------------------------------------------------------------------------------------
# selection, storage, description


def select(fit: KinematicFit, index: int | Sequence[int] | np.ndarray) -> KinematicFit:
    """The models ``index`` of ``fit`` as a fit of their own (an int gives ``m = 1``)."""
    idx = _model_indices(fit, index)
    arrays = {name: getattr(fit, name)[idx] for name in _PER_MODEL}
    tonly = None if fit.translation_only is None else fit.translation_only[idx]
    return KinematicFit(kinds=fit.kinds, reasons=tuple(fit.reasons[i] for i in idx), n_params=fit.n_params,
                        sigma_t=fit.sigma_t, sigma_r=fit.sigma_r, loss=fit.loss, f_scale=fit.f_scale,
                        translation_only=tonly if tonly is not None and tonly.any() else None, **arrays)


def concatenate(fits: Sequence[KinematicFit]) -> KinematicFit:
    """The models of several fits of one kind tuple, in order, as one fit (the first one's sigmas)."""
    first = fits[0]
    if any(f.kinds != first.kinds for f in fits):
        raise KinematicInputError("only fits of the same kinds can be joined")
    arrays = {name: np.concatenate([getattr(f, name) for f in fits]) for name in _PER_MODEL}
    tonly = np.concatenate([f.position_only for f in fits])
    return KinematicFit(kinds=first.kinds, reasons=tuple(r for f in fits for r in f.reasons), n_params=first.n_params,
                        sigma_t=first.sigma_t, sigma_r=first.sigma_r, loss=first.loss, f_scale=first.f_scale,
                        translation_only=tonly if tonly.any() else None, **arrays)


_PER_MODEL = ("order", "reference", "home", "joint_frames", "scales", "covariance", "usable", "converged",
              "iterations", "n_rows", "cost", "fitted_cost", "chi2", "log_likelihood", "residual_sigma_t",
              "residual_sigma_r")


def to_arrays(fit: KinematicFit) -> dict[str, np.ndarray]:
    """Plain arrays for ``numpy.savez`` (no pickle: strings are unicode arrays)."""
    out = {name: np.asarray(getattr(fit, name)) for name in _PER_MODEL}
    out["kinds"] = np.array([k.value for k in fit.kinds], dtype=np.str_)
    out["reasons"] = np.array(fit.reasons, dtype=np.str_).reshape(fit.n_models)
    out["n_params"] = np.array(fit.n_params)
    out["sigmas"] = np.array([fit.sigma_t, fit.sigma_r, fit.f_scale])
    out["loss"] = np.array(fit.loss.value)
    if fit.translation_only is not None:
        out["translation_only"] = np.asarray(fit.translation_only, dtype=bool)
    return out


def from_arrays(arrays: Mapping[str, np.ndarray]) -> KinematicFit:
    """A fit back from `to_arrays` (e.g. an ``np.load`` of its ``.npz``); checks the shapes."""
    missing = [k for k in (*_PER_MODEL, "kinds", "reasons", "n_params", "sigmas", "loss") if k not in arrays]
    if missing:
        raise KinematicInputError(f"not a kinematic fit: no arrays {', '.join(missing)}; write it with to_arrays")
    kinds = _parse_kinds([str(k) for k in np.asarray(arrays["kinds"]).reshape(-1)])
    values = {name: np.asarray(arrays[name]) for name in _PER_MODEL}
    m, k = values["home"].shape[0], len(kinds)
    p = HOME_SLOTS + JOINT_SLOTS * k
    expected = {"order": (m, k), "reference": (m, k), "home": (m, 4, 4), "joint_frames": (m, k, 4, 4),
                "scales": (m, k), "covariance": (m, p, p)}
    for name, shape in expected.items():
        if values[name].shape != shape:
            raise KinematicInputError(f"not a kinematic fit: {name} has shape {values[name].shape}, expected {shape}")
    for name in _PER_MODEL:
        if name not in expected and values[name].shape != (m,):
            raise KinematicInputError(f"not a kinematic fit: {name} has shape {values[name].shape}, expected ({m},)")
    sigma_t, sigma_r, f_scale = (float(v) for v in np.asarray(arrays["sigmas"]).reshape(3))
    values["order"] = values["order"].astype(np.intp)
    values["usable"] = values["usable"].astype(bool)
    values["converged"] = values["converged"].astype(bool)
    tonly = None
    if "translation_only" in arrays:
        tonly = np.asarray(arrays["translation_only"]).astype(bool)
        if tonly.shape != (m,):
            raise KinematicInputError(f"not a kinematic fit: translation_only has shape {tonly.shape}, expected ({m},)")
    return KinematicFit(kinds=kinds, reasons=tuple(str(r) for r in np.asarray(arrays["reasons"]).reshape(m)),
                        n_params=int(arrays["n_params"]), sigma_t=sigma_t, sigma_r=sigma_r,
                        loss=RobustLoss(str(arrays["loss"])), f_scale=f_scale,
                        translation_only=tonly if tonly is not None and tonly.any() else None, **values)


def describe(fit: KinematicFit, index: int) -> dict[str, Any]:
    """Human-readable model ``index`` at command 0, for reports and URDF export.

    ``joints`` in chain order from ``a``: ``kind``, ``action`` (column), ``axis_in_a`` (unit,
    frame a, at command 0), ``point_in_a`` (revolute: the point of the axis nearest to a's origin;
    prismatic: the joint frame's origin), ``scale`` (>= 0; the axis carries the sign). ``fixed``:
    the transforms ``[A, B_1, ..., B_k]`` of ``a_from_b(q) = A J_1(s_1 q_c1) B_1 ... J_k(s_k q_ck) B_k``
    with ``J`` a rotation about / translation along z (the URDF joint form: joint origins ``A``,
    ``B_1``, ... and axis z)."""
    (i,) = _model_indices(fit, index)
    k = fit.n_actions
    one = select(fit, i)
    revolute = np.array([fit.kinds[int(c)] is JointKind.REVOLUTE for c in one.order[0]], dtype=bool)[None]
    # the joint frames and a_from_b at command 0: the forward pass at chain displacement -reference
    zero = -np.take_along_axis(one.reference, one.order, axis=1)[:, None, :]
    fwd = _forward(_state_of(one), revolute, zero)
    frames = []
    joints = []
    for pos in range(k):
        col = int(fit.order[i, pos])
        kind = fit.kinds[col]
        s = float(fit.scales[i, pos])
        frame = _homogeneous(fwd.frames[pos][0, 0, :, :3], fwd.frames[pos][0, 0, :, 3])
        if s < 0:
            frame = frame @ np.diag([1.0, -1.0, -1.0, 1.0])  # the same joint about the opposite axis
            s = -s
        axis = frame[:3, 2].copy()
        point = frame[:3, 3].copy()
        if kind is JointKind.REVOLUTE:
            along = float(point @ axis)
            point = point - along * axis
            frame = frame @ _joint_motion(JointKind.PRISMATIC, -along)  # slide the origin along the axis
        frames.append(frame)
        joints.append({"kind": kind.value, "action": col, "axis_in_a": axis.tolist(), "point_in_a": point.tolist(),
                       "scale": s})
    home = _homogeneous(fwd.pose[0, 0, :, :3], fwd.pose[0, 0, :, 3])
    if k:
        fixed = [frames[0]] + [np.linalg.solve(frames[j], frames[j + 1]) for j in range(k - 1)] + \
            [np.linalg.solve(frames[-1], home)]
    else:
        fixed = [home]
    return {"usable": bool(fit.usable[i]), "reason": fit.reasons[i], "n_params": fit.n_params if fit.usable[i] else 6,
            "joints": joints, "fixed": [f.tolist() for f in fixed],
            "residual_sigma_t": float(fit.residual_sigma_t[i]), "residual_sigma_r": float(fit.residual_sigma_r[i])}


def _joint_motion(kind: JointKind, alpha: float) -> np.ndarray:
    out = np.eye(4)
    if kind is JointKind.REVOLUTE:
        c, s = math.cos(alpha), math.sin(alpha)
        out[:2, :2] = [[c, -s], [s, c]]
    else:
        out[2, 3] = alpha
    return out
