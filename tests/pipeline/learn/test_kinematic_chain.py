"""Serial chains of any length from scratch (pipeline.learn.kinematic.chain)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.learn import kinematic as K
from pipeline.learn.kinematic import chain as C


def poe_arm(axes: list[tuple[float, float, float]], points: list[tuple[float, float, float]], home: np.ndarray):
    """Forward kinematics of a product of exponentials (space frame) with unit scales."""
    def fk(q: np.ndarray) -> np.ndarray:
        out = np.tile(np.eye(4), (len(q), 1, 1))
        for i, (u, p) in enumerate(zip(axes, points)):
            u_arr, p_arr = np.asarray(u, dtype=float), np.asarray(p, dtype=float)
            u_arr = u_arr / np.linalg.norm(u_arr)
            rot = Rotation.from_rotvec(u_arr[None] * q[:, i, None]).as_matrix()
            step = np.tile(np.eye(4), (len(q), 1, 1))
            step[:, :3, :3] = rot
            step[:, :3, 3] = p_arr - rot @ p_arr
            out = out @ step
        return out @ home
    return fk


def noisy(poses: np.ndarray, rng: np.random.Generator, sigma_t: float, sigma_r: float) -> np.ndarray:
    out = poses.copy()
    out[:, :3, :3] = out[:, :3, :3] @ Rotation.from_rotvec(rng.normal(0, sigma_r, (len(out), 3))).as_matrix()
    out[:, :3, 3] += rng.normal(0, sigma_t, (len(out), 3))
    return out


HOME = np.eye(4)
HOME[:3, 3] = (0.1, 0.05, 1.3)
# a five-joint arm whose second and third axes are parallel (an elbow and a wrist pitch, as on a UR5)
ARM5 = poe_arm([(0, 0, 1), (0, 1, 0), (0, 1, 0), (1, 0, 0), (0, 0, 1)],
               [(0, 0, 0.1), (0, 0, 0.4), (0.3, 0, 0.4), (0.5, 0, 0.45), (0.55, 0, 0.5)], HOME)


def data(n: int, seed: int = 0, sigma_t: float = 1e-3, sigma_r: float = math.radians(0.1)):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-1.5, 1.5, (n, 5))
    exact = ARM5(q)
    return q, exact, noisy(exact, rng, sigma_t, sigma_r)


@pytest.mark.slow
def test_a_five_joint_chain_with_parallel_axes_is_found_from_scratch() -> None:
    q, exact, obs = data(120)
    fit = C.fit_chain(q, obs[None], kinds=["revolute"] * 5, sigma_t=1e-3, sigma_r=math.radians(0.1)).fit
    assert fit.usable[0] and fit.order[0].tolist() == [0, 1, 2, 3, 4]
    np.testing.assert_allclose(fit.scales[0], 1.0)  # unit scales by default
    q_new, exact_new, _ = data(50, seed=1)
    pred = K.predict(fit, q_new)[0]
    assert np.median(np.linalg.norm(pred[:, :3, 3] - exact_new[:, :3, 3], axis=1)) < 1e-3
    # the parallel axes are parallel, the others are not
    axes = fit.joint_frames[0, :, :3, 2]
    assert abs(axes[1] @ axes[2]) > 0.999 and abs(axes[0] @ axes[1]) < 0.01


@pytest.mark.slow
def test_positions_only_chain() -> None:
    q, exact, obs = data(120)
    fit = C.fit_chain(q, obs[None], kinds=["revolute"] * 5, sigma_t=1e-3, sigma_r=1.0, translation_only=True).fit
    assert fit.usable[0]
    q_new, exact_new, _ = data(50, seed=1)
    pred = K.predict(fit, q_new)[0]
    assert np.median(np.linalg.norm(pred[:, :3, 3] - exact_new[:, :3, 3], axis=1)) < 2e-3
    np.testing.assert_allclose(pred[:, :3, :3], np.broadcast_to(np.eye(3), pred[:, :3, :3].shape))


def test_direct_forward_matches_the_coefficient_forward() -> None:
    rng = np.random.default_rng(2)
    m, n, k = 2, 30, 4
    state = K._State(Rotation.random(m, random_state=1).as_matrix(), rng.normal(0, 0.3, (m, 3)),
                     Rotation.random(m * k, random_state=2).as_matrix().reshape(m, k, 3, 3), rng.normal(0, 0.3, (m, k, 3)),
                     rng.uniform(0.5, 1.5, (m, k)))
    revolute = np.array([[True, False, True, True], [True, True, True, False]])
    theta = rng.uniform(-1, 1, (m, n, k))
    a = K._forward(state, revolute, theta)
    b = K._forward_direct(state, revolute, theta)
    np.testing.assert_allclose(a.pose, b.pose, atol=1e-12)
    for fa, fb in zip(a.frames, b.frames):
        np.testing.assert_allclose(fa, fb, atol=1e-12)


def test_the_analytic_jacobian_matches_finite_differences() -> None:
    # a random chain with a prismatic joint and free scales: every slot
    q, _, obs = data(10)
    p = C._Problem(q - q.mean(0), np.array([True, True, True, False, True]), obs, np.ones(10),
                   K._objective(1e-3, 0.01, "linear", 2.0), False, C._active(np.ones(5, bool), True, False))
    rng = np.random.default_rng(3)
    chain = C._Chain(np.eye(4), K._homogeneous(Rotation.random(5, random_state=1).as_matrix(), rng.normal(0, 0.3, (5, 3))),
                     rng.uniform(0.5, 1.5, 5))
    pose, frames, motions = C.forward(chain, p.revolute, p.theta)
    p.obs = pose  # at zero residual the rotation residual's derivative is exactly the twist's rotation
    jac = C._jacobian(chain, p.revolute, p.theta, pose, frames, motions)
    r0, _, _ = C._residuals(p, pose)
    scale = np.array([1e-3] * 3 + [0.01] * 3)
    for slot in np.flatnonzero(p.active):
        delta = np.zeros(p.active.size)
        delta[slot] = 1e-7
        r1, _, _ = C._residuals(p, C.forward(C._retract(chain, delta), p.revolute, p.theta)[0])
        np.testing.assert_allclose((r1 - r0) * scale / 1e-7, jac[:, :, slot], atol=2e-5)


def test_bad_input_makes_an_unusable_model_naming_the_column() -> None:
    q, _, obs = data(60)
    still = q.copy()
    still[:, 2] = 0.3
    fit = C.fit_chain(still, obs[None], kinds=["revolute"] * 5, sigma_t=1e-3, sigma_r=0.01).fit
    assert not fit.usable[0] and fit.reasons[0] == "action column 2 is constant on the model's rows"
    few = C.fit_chain(q[:4], obs[None, :4], kinds=["revolute"] * 5, sigma_t=1e-3, sigma_r=0.01).fit
    assert not few.usable[0] and "rows, a " in few.reasons[0] and "needs at least" in few.reasons[0]
    with pytest.raises(K.KinematicInputError, match=r"order \[0, 0, 1, 2, 3\] must be a permutation"):
        C.fit_chain(q, obs[None], kinds=["revolute"] * 5, sigma_t=1e-3, sigma_r=0.01, orders=[[0, 0, 1, 2, 3]])


def test_expand_places_the_owners_models() -> None:
    q, _, obs = data(20)
    z = np.stack([obs, obs, obs])
    still = q.copy()
    still[:, 0] = 0.0  # not fitted (a constant column): the layout is what is tested
    fit = C.fit_chain_of(still, z, owners=[1], kinds=["revolute"] * 5, sigma_t=1e-3, sigma_r=math.radians(0.1))
    assert fit.n_models == 3 and fit.usable.tolist() == [False, False, False]
    assert fit.reasons[0].startswith("not a chain of these actions") and "constant" in fit.reasons[1]
    np.testing.assert_allclose(K.predict(fit, q[:3], models=0)[0], np.broadcast_to(np.eye(4), (3, 4, 4)))


def torso(n: int, seed: int = 0):
    """Joint names, configurations and the two hands' noisy positions (1 mm) of the two-arm torso
    in tests/data (12 joints, 7 behind each hand)."""
    from pathlib import Path

    from pipeline.io.urdf import read_urdf

    robot, _ = read_urdf(Path(__file__).resolve().parents[2] / "data" / "torso_two_arms.urdf")
    names = list(robot.movable_joints)
    lo, hi = np.array([robot.joint(j).limits for j in names]).T
    rng = np.random.default_rng(seed)
    q = rng.uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo), (n, len(names)))
    fk = robot.forward({j: q[:, i] for i, j in enumerate(names)}, ["l_hand_marker", "r_hand_marker"])
    hands = {}
    for side, link in (("l", "l_hand_marker"), ("r", "r_hand_marker")):
        z = fk[link].copy()
        z[:, :3, 3] += rng.normal(0.0, 1e-3, (n, 3))
        hands[side] = z
    return names, q, hands


@pytest.mark.slow
def test_growing_a_chain_finds_the_joints_that_move_a_hand_and_none_of_the_other_arm() -> None:
    names, q, hands = torso(300)
    for side, z in hands.items():
        want = [i for i, j in enumerate(names) if j.startswith(("torso_", side + "_"))]
        moves, decided = K.moving_actions(q, z[None], translation_only=True)
        found = [i for i in range(len(names)) if moves[i, 0]]
        assert decided[0] and set(found) < set(want)  # the first-order test misses some
        grown = C.grow_chain(q, z, start=found, translation_only=True, search=False)
        assert list(grown.columns) == want and grown.explained
    # the chain of every joint, the other arm's included, does not explain a hand
    every = C.fit_chain(q, hands["l"][None], kinds=["revolute"] * len(names), sigma_t=1e-3,
                        sigma_r=math.radians(0.1), translation_only=True, search=False, restarts=0).fit
    assert not C.explains(every)


def test_grow_chain_stops_at_max_joints() -> None:
    q, _, obs = data(60)
    grown = C.grow_chain(q, obs, start=[1], max_joints=2, rounds=3, search=False)
    assert len(grown.columns) <= 2 and 1 in grown.columns


def test_the_batched_rotation_jacobian_is_scipys_forward_difference() -> None:
    from scipy.optimize._numdiff import approx_derivative

    from pipeline.learn.kinematic.solver import _Objective

    rng = np.random.default_rng(3)
    theta = rng.uniform(-1.5, 1.5, size=(40, 3))
    obs = np.tile(np.eye(4), (40, 1, 1))
    obs[:, :3, :3] = Rotation.from_rotvec(rng.normal(size=(40, 3))).as_matrix()
    p = C._Problem(theta, np.ones(3, dtype=bool), obs, rng.uniform(0.5, 1.0, 40),
                   _Objective(1e-3, math.radians(0.5), K.RobustLoss.LINEAR, 1.0), False, np.ones(21, dtype=bool))
    x = rng.uniform(-2.0, 2.0, size=6)
    batch = C._rotation_residuals_batch(np.stack([x, x + 0.1]), p)
    assert np.allclose(batch[0], C._rotation_residuals(x, p)) and np.allclose(batch[1], C._rotation_residuals(x + 0.1, p))
    expected = approx_derivative(lambda v: C._rotation_residuals(v, p), x, method="2-point")
    assert np.allclose(C._rotation_jacobian(x, p), expected, rtol=1e-6, atol=1e-6 * np.abs(expected).max())
