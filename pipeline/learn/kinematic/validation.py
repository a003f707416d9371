"""Checking a fit's inputs, warm starts, and the robust residual statistics."""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from pipeline.learn.kinematic.forward import _State
from pipeline.learn.kinematic.kinds import _CHI3_MEDIAN, JointKind, KinematicInputError, RobustLoss
from pipeline.learn.kinematic.results import KinematicFit
from pipeline.learn.kinematic.solver import _Objective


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
