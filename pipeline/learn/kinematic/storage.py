"""Storing a fit as arrays and describing a model in URDF joint form."""
from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from pipeline.learn.kinematic.forward import _forward
from pipeline.learn.kinematic.kinds import HOME_SLOTS, JOINT_SLOTS, JointKind, KinematicInputError, RobustLoss
from pipeline.learn.kinematic.results import _PER_MODEL, KinematicFit, _model_indices, select
from pipeline.learn.kinematic.so3 import _homogeneous
from pipeline.learn.kinematic.validation import _parse_kinds, _state_of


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
