"""Starting states from the data: rigid, one joint, two joints in both orders, longer chains
by harmonic regression, and positions-only starts."""
from __future__ import annotations

import numpy as np

from pipeline.learn.kinematic.forward import _State
from pipeline.learn.kinematic.kinds import MAX_CHAIN_JOINTS, JointKind, KinematicInputError
from pipeline.learn.kinematic.so3 import (
    _cross,
    _frame_from_axis,
    _rotation_about,
    _rotation_terms,
    _top_eigenvector,
)
from pipeline.learn.kinematic.solver import _kron, _tensor_basis
from pipeline.transforms import (
    project_to_rotation,
)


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
